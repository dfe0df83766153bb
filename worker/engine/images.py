"""Target images in and caustic images out (Pillow and numpy only: safe for the API)."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .files import atomic_write

MIN_PX = 32
MAX_PX = 4096
MAX_PIXELS = MAX_PX * MAX_PX


class TargetImageError(ValueError):
    """The target image cannot be used; the message says why and what to do."""


def load_target(source: bytes | str | Path, min_px: int = MIN_PX, max_px: int = MAX_PX
                ) -> np.ndarray:
    """Read a target image as (H, W) float32 grayscale in [0, 1], brighter = more light.

    Colour and palette images are converted to luminance; transparency is composited on
    black (no light). Raises TargetImageError for anything that is not a usable image.
    """
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise TargetImageError(f"target image {path} does not exist")
        data = path.read_bytes()
    else:
        data = bytes(source)
    if len(data) == 0:
        raise TargetImageError("the target image file is empty")
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            img = Image.open(io.BytesIO(data))
            w, h = img.size
            if w * h > max_px * max_px:
                raise TargetImageError(
                    f"the image is {w} x {h} pixels, more than {max_px} x {max_px}; "
                    "please scale it down"
                )
            img.load()
        except TargetImageError:
            raise
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
            raise TargetImageError(
                f"the image declares too many pixels to decode safely ({exc}); "
                "please upload a smaller image"
            ) from exc
        except UnidentifiedImageError as exc:
            raise TargetImageError(
                "the file is not an image Pillow can read (use PNG, JPEG, BMP, GIF, TIFF or "
                "WebP)"
            ) from exc
        except (OSError, SyntaxError, ValueError, EOFError) as exc:
            raise TargetImageError(f"the image is truncated or corrupt: {exc}") from exc
    if min(w, h) < min_px:
        raise TargetImageError(
            f"the image is {w} x {h} pixels; it needs at least {min_px} pixels on each side"
        )
    if max(w, h) > max_px:
        raise TargetImageError(
            f"the image is {w} x {h} pixels; at most {max_px} pixels on a side are accepted"
        )
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        black = Image.new("RGBA", rgba.size, (0, 0, 0, 255))
        img = Image.alpha_composite(black, rgba)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img, dtype=np.float64)
        top = 65535.0 if arr.max() > 255 else 255.0
        gray = np.clip(arr / top, 0.0, 1.0).astype(np.float32)
    elif img.mode == "F":
        arr = np.asarray(img, dtype=np.float64)
        rng = float(arr.max() - arr.min())
        gray = ((arr - arr.min()) / rng if rng > 0 else np.zeros_like(arr)).astype(np.float32)
    else:
        gray = np.asarray(img.convert("L"), dtype=np.float32) / 255.0
    if not np.isfinite(gray).all():
        raise TargetImageError("the image has invalid pixel values")
    if float(gray.max()) <= 1.0 / 255.0:
        raise TargetImageError("the image is completely black: there is no picture to form")
    return gray


def resize_to(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``img`` resampled to exactly (H, W) = hw: area-averaged when it shrinks in width,
    bicubic when it grows; never negative."""
    arr = np.asarray(img, np.float32)
    size = (int(hw[1]), int(hw[0]))
    shrink = size[0] < arr.shape[1]
    out = Image.fromarray(arr).resize(
        size, Image.Resampling.BOX if shrink else Image.Resampling.BICUBIC)
    return np.clip(np.asarray(out, np.float64), 0.0, None)


def crop_to_aspect(img: np.ndarray, aspect: float) -> np.ndarray:
    """The middle of ``img`` (H, W) with width / height ``aspect``: its sides or its top and
    bottom cut evenly, at least one pixel kept; ``img`` itself when it has that aspect to
    within a pixel."""
    a = np.asarray(img)
    h, w = a.shape[:2]
    if w > aspect * h + 1:
        keep = max(1, round(aspect * h))
        c0 = (w - keep) // 2
        return a[:, c0:c0 + keep]
    if h > w / aspect + 1:
        keep = max(1, round(w / aspect))
        r0 = (h - keep) // 2
        return a[r0:r0 + keep]
    return a


def resize_target(target: np.ndarray, long_side: int) -> np.ndarray:
    """The target resampled to ``long_side`` pixels on its longer side (aspect kept)."""
    h, w = target.shape
    if w >= h:
        return resize_to(target, (max(1, round(long_side * h / w)), long_side))
    return resize_to(target, (long_side, max(1, round(long_side * w / h))))


def _atomic_save(img: Image.Image, path: Path) -> None:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    atomic_write(path, buf.getvalue())


def save_caustic_png(image: np.ndarray, path: Path, percentile: float = 99.5,
                     gamma: float = 2.2) -> None:
    """Tone-map a linear caustic image to an 8-bit sRGB-like PNG, written atomically.

    The white point is the given percentile, so a few hot pixels do not darken the picture.
    """
    img = np.nan_to_num(np.asarray(image, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    white = float(np.percentile(img, percentile)) if img.size else 0.0
    if white <= 0:
        white = float(img.max()) or 1.0
    v = np.clip(img / white, 0.0, 1.0) ** (1.0 / gamma)
    _atomic_save(Image.fromarray((v * 255 + 0.5).astype(np.uint8)), path)


def save_gray_png(image: np.ndarray, path: Path) -> None:
    """A [0, 1] image as 8-bit PNG (for the target as the engine saw it)."""
    v = np.clip(np.asarray(image, np.float64), 0.0, 1.0)
    _atomic_save(Image.fromarray((v * 255 + 0.5).astype(np.uint8)), path)


def save_heightmap_png(h: np.ndarray, path: Path) -> tuple[float, float]:
    """A heightmap as a 16-bit grayscale PNG (0 = lowest, 65535 = highest); returns (lo, hi) mm."""
    h = np.asarray(h, np.float64)
    lo, hi = float(h.min()), float(h.max())
    span = hi - lo if hi > lo else 1.0
    q = np.round((h - lo) / span * 65535.0).astype(np.uint16)
    _atomic_save(Image.fromarray(q), path)
    return lo, hi
