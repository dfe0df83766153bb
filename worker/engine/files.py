"""The files a design writes into its folder: the one list, with their media types.

The engine writes them (``design.FILES`` is this), and the API serves exactly these from a
job's folder and nothing else. Mitsuba-free, so the API may import it. ``atomic_write``
is the one way every job file is written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

# key -> (file name, media type)
_FILES: dict[str, tuple[str, str]] = {
    "jelly": ("jelly.stl", "model/stl"),
    "mold": ("mold.stl", "model/stl"),
    "master": ("master.stl", "model/stl"),
    "pour_box": ("pour_box.stl", "model/stl"),
    "printer_config": ("prusaslicer.ini", "text/plain"),
    "heightmap_png": ("heightmap.png", "image/png"),
    "heightmap_npy": ("heightmap.npy", "application/octet-stream"),
    "caustic": ("caustic.png", "image/png"),
    "caustic_npy": ("caustic.npy", "application/octet-stream"),
    "plate": ("plate.png", "image/png"),
    "caustic_raw": ("caustic_raw.png", "image/png"),
    "caustic_finished": ("caustic_finished.png", "image/png"),
    "dessert": ("dessert.png", "image/png"),
    "target": ("target.png", "image/png"),
    "preview": ("preview.png", "image/png"),
    "loss_csv": ("loss.csv", "text/csv"),
    "loss_png": ("loss.png", "image/png"),
    "recipe": ("recipe.md", "text/markdown"),
    "result": ("result.json", "application/json"),
}

FILES: dict[str, str] = {k: name for k, (name, _) in _FILES.items()}
MEDIA_TYPES: dict[str, str] = {name: media for name, media in _FILES.values()}


def atomic_write(path: str | os.PathLike[str], data: bytes | str) -> Path:
    """Write ``data`` (str as UTF-8) to ``path`` through a temporary file in the same folder
    and a rename, so a reader never sees half a file. Creates the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
