"""Finding a libLLVM that Dr.Jit accepts and choosing the Mitsuba variant.

Dr.Jit 1.5's LLVM backend needs libLLVM 16 or newer: with Debian's libLLVM 14 it refuses to
start and with 15 it aborts ('LLVM ERROR: Cannot select ... fminimum'). ``init_mitsuba``
points ``DRJIT_LIBLLVM_PATH`` at a suitable library *before* Dr.Jit is imported, and picks
``cuda_ad_rgb`` when an NVIDIA GPU is usable, else ``llvm_ad_rgb``.

Call it inside the process that renders (an RQ work horse calls it inside the job, never
before the fork: Dr.Jit's thread pool and CUDA do not survive ``fork``).
"""

from __future__ import annotations

import ctypes.util
import glob
import os
import re
import shutil
import subprocess
from types import ModuleType

MIN_LLVM = 16
INSTALL_HINT = (
    "Dr.Jit needs libLLVM 16 or newer. On Debian or Ubuntu run "
    "'sudo apt-get install libllvm19' (or set DRJIT_LIBLLVM_PATH to a libLLVM-16+ .so)."
)

_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)


class BackendError(RuntimeError):
    """No usable Dr.Jit backend; the message says what to install."""


def _llvm_version(path: str) -> int | None:
    m = re.search(r"(?:libLLVM[-.]?|llvm-)(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm() -> str | None:
    """Path of the newest libLLVM >= 16 on this machine, or None."""
    found: list[tuple[int, str]] = []
    for pattern in _SEARCH_GLOBS:
        for path in glob.glob(pattern):
            v = _llvm_version(path)
            if v is not None and v >= MIN_LLVM and os.path.isfile(path):
                found.append((v, path))
    if not found:
        return None
    found.sort(key=lambda t: (t[0], -len(t[1])))
    return found[-1][1]


def configure_llvm() -> str:
    """Set DRJIT_LIBLLVM_PATH to a suitable library; return it or raise BackendError."""
    given = os.environ.get("DRJIT_LIBLLVM_PATH")
    if given:
        v = _llvm_version(os.path.realpath(given)) or _llvm_version(given)
        if not os.path.isfile(given):
            raise BackendError(f"DRJIT_LIBLLVM_PATH={given} does not exist. {INSTALL_HINT}")
        if v is not None and v < MIN_LLVM:
            raise BackendError(f"DRJIT_LIBLLVM_PATH={given} is LLVM {v}. {INSTALL_HINT}")
        return given
    path = find_libllvm()
    if path is None:
        raise BackendError(f"no libLLVM 16 or newer found. {INSTALL_HINT}")
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


def gpu_available() -> bool:
    """True when an NVIDIA driver answers (the CUDA variant is then worth trying)."""
    if ctypes.util.find_library("cuda") is None and not shutil.which("nvidia-smi"):
        return False
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ctypes.util.find_library("cuda") is not None
    return out.returncode == 0 and "GPU" in out.stdout


_VARIANT: str | None = None


def init_mitsuba(variant: str | None = None) -> ModuleType:
    """Import Mitsuba with a usable variant set and return the module.

    ``variant`` None: ``EDIBLE_CAUSTICS_VARIANT`` if set, else cuda_ad_rgb when a GPU is
    present, else llvm_ad_rgb.
    """
    global _VARIANT
    want = variant or os.environ.get("EDIBLE_CAUSTICS_VARIANT") or (
        "cuda_ad_rgb" if gpu_available() else "llvm_ad_rgb"
    )
    if want.startswith("llvm"):
        configure_llvm()
    else:
        try:  # the LLVM backend is still used for a few host-side kernels
            configure_llvm()
        except BackendError:
            pass
    import mitsuba as mi

    if _VARIANT != want:
        try:
            mi.set_variant(want)
        except Exception as exc:  # noqa: BLE001 - the message is what a user needs
            if want.startswith("cuda"):
                configure_llvm()
                mi.set_variant("llvm_ad_rgb")
                want = "llvm_ad_rgb"
            else:
                raise BackendError(f"Mitsuba variant {want} failed to start: {exc}. "
                                   f"{INSTALL_HINT}") from exc
        _VARIANT = want
    return mi
