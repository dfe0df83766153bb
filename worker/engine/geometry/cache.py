"""A small on-disk cache of arrays that depend only on the geometry, not on the picture.

An RQ work horse is a fresh process for every job, so anything kept in memory is built again
for each design; a few geometric tables (the printed grid's map onto the exported mesh) cost
seconds to build and are the same for every design of a shape, size and printer. They are
kept here as ``.npz`` files, keyed by their inputs and by the source of the modules that
build them (a change of that code builds them anew).

The folder is ``EDIBLE_CAUSTICS_CACHE_DIR`` (``off`` switches the cache off), else
``$XDG_CACHE_HOME/edible-caustics``, else ``~/.cache/edible-caustics``. At most
``MAX_ENTRIES`` files are kept, the least recently used removed first. A cache that cannot be
read or written is skipped: the arrays are built as if it were empty.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import io
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..files import atomic_write

MAX_ENTRIES = 16


def cache_dir() -> Path | None:
    """The cache's folder, or None when it is switched off."""
    given = os.environ.get("EDIBLE_CAUSTICS_CACHE_DIR", "").strip()
    if given.lower() == "off":
        return None
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "edible-caustics"


@functools.cache
def _code_version(modules: tuple[str, ...]) -> str:
    """A digest of the source of the engine's modules named (by their path under
    ``worker.engine``: ``render.printed``, ``geometry.mesh`` ...) and of the versions of
    Mitsuba, Dr.Jit and numpy."""
    engine = Path(__file__).resolve().parent.parent  # worker/engine
    h = hashlib.sha256()
    for dist in ("mitsuba", "drjit", "numpy"):  # the casts and the float rounding are theirs
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)};".encode())
        except importlib.metadata.PackageNotFoundError:
            pass
    for name in modules:
        h.update((engine / f"{name.replace('.', '/')}.py").read_bytes())
    return h.hexdigest()[:16]


def cached_arrays(name: str, key: Iterable[object], modules: tuple[str, ...],
                  build: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """``build()``'s arrays, from the cache when an entry for ``name``, ``key`` (whose
    ``repr``s identify the inputs) and the source of ``modules`` is there; built and stored
    otherwise."""
    folder = cache_dir()
    if folder is None:
        return build()
    digest = hashlib.sha256(repr((tuple(key), _code_version(modules))).encode()).hexdigest()
    path = folder / f"{name}-{digest[:24]}.npz"
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        os.utime(path)  # recently used
        return arrays
    except (OSError, ValueError, KeyError, EOFError):
        pass
    arrays = build()
    try:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(path, buf.getvalue())
        _trim(folder)
    except OSError:
        pass
    return arrays


def _trim(folder: Path) -> None:
    """Keep the ``MAX_ENTRIES`` most recently used entries."""
    entries = sorted(folder.glob("*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[MAX_ENTRIES:]:
        old.unlink(missing_ok=True)
