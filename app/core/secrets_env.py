"""The compose deployment's secrets, made on first start: ``python -m app.core.secrets_env
FILE`` writes ``FILE`` (shell ``export`` lines) unless it exists, with random values for the
Redis password, the S3 identities, the server's signing key and the metrics key. A value set
in this process's environment (from ``.env``) is taken instead of a random one. Nothing of it
is in the repository."""

from __future__ import annotations

import os
import secrets
import shlex
import sys
from pathlib import Path

NAMES = ("REDIS_PASSWORD", "S3_ACCESS_KEY", "S3_SECRET_KEY", "S3_ADMIN_ACCESS_KEY",
         "S3_ADMIN_SECRET_KEY", "EDIBLE_CAUSTICS_SECRET_KEY", "EDIBLE_CAUSTICS_METRICS_KEY")


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        sys.stderr.write("usage: python -m app.core.secrets_env FILE\n")
        return 2
    path = Path(argv[0])
    if path.exists():
        return 0
    lines = [f"export {n}={shlex.quote(os.environ.get(n) or secrets.token_urlsafe(32))}"
             for n in NAMES]
    tmp = path.with_name(path.name + ".tmp")
    # readable by the services that mount the volume (they run as different users)
    tmp.write_text("\n".join(lines) + "\n")
    tmp.chmod(0o644)
    tmp.rename(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
