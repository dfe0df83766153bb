#!/usr/bin/env bash
# Sets up everything on a fresh Debian/Ubuntu machine: a libLLVM that Dr.Jit accepts,
# (with --test) Chromium for the browser tests, PrusaSlicer for the slicing tests, a compose client
# for the compose file's check, and the Python virtual environment.
set -euo pipefail
cd "$(dirname "$0")/.."
want_test=0; [ "${1:-}" = "--test" ] && want_test=1

apt_install() {
  local sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  if command -v apt-get >/dev/null; then
    $sudo apt-get update -qq || true
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@"
  else
    echo "setup: please install: $*" >&2; return 1
  fi
}

need=()
if ! ls /usr/lib/*/libLLVM-1[6-9].so* /usr/lib/*/libLLVM-2[0-9].so* /usr/lib/llvm-1[6-9]/lib/libLLVM*.so* >/dev/null 2>&1 \
   && [ -z "${DRJIT_LIBLLVM_PATH:-}" ]; then
  need+=(libllvm19)
fi
if [ $want_test = 1 ]; then
  command -v chromium >/dev/null || need+=(chromium)
  command -v redis-server >/dev/null || need+=(redis-server)
  command -v prusa-slicer >/dev/null || need+=(prusa-slicer)
  # a compose client to validate docker-compose.yml (tests/api/test_deploy.py): Debian's
  # docker-compose (v1; `config` needs no daemon) where the v2 plugin is absent
  command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 \
    || need+=(docker-compose)
fi
PY=${PYTHON:-python3}
if ! "$PY" -c "import venv, ensurepip" >/dev/null 2>&1; then need+=(python3-venv); fi
if [ ${#need[@]} -gt 0 ]; then apt_install "${need[@]}"; fi

if [ ! -x .venv/bin/python ]; then "$PY" -m venv .venv; fi
stamp=.venv/.installed-$(cat pyproject.toml | sha1sum | cut -c1-12)$want_test
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  if [ $want_test = 1 ]; then .venv/bin/pip install -q -e ".[test]"; else .venv/bin/pip install -q -e .; fi
  rm -f .venv/.installed-*; touch "$stamp"
fi
