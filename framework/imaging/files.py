"""Image files: float32 OpenEXR for data, 8-bit PNG for previews (`imaging.previews`).

Channel conventions (also used by `drlab render`): single-channel images are written as `Y`,
3-channel ones as `R, G, B`, other channel counts need explicit `channels` names.
Writes are atomic (`framework.atomic`), so a crash never leaves a half-written image.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.atomic import atomic_path


def as_hwc(array) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {a.shape}")
    return a


def default_channels(c: int) -> list[str]:
    if c == 1:
        return ["Y"]
    if c == 3:
        return ["R", "G", "B"]
    if c == 4:
        return ["R", "G", "B", "A"]
    raise ValueError(f"{c}-channel image needs explicit channel names")


def write_exr(path, array, channels: Optional[Sequence[str]] = None) -> Path:
    """Write an (H, W[, C]) float image as a float32 EXR (ZIP compression). Returns the path."""
    import OpenEXR

    a = as_hwc(array)
    names = list(channels) if channels is not None else default_channels(a.shape[2])
    if len(names) != a.shape[2]:
        raise ValueError(f"{len(names)} channel names for a {a.shape[2]}-channel image")
    path = Path(path)
    data = {n: np.ascontiguousarray(a[..., i]) for i, n in enumerate(names)}
    with atomic_path(path) as tmp:
        OpenEXR.File(
            {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, data
        ).write(str(tmp))
    return path


def read_exr(path, channels: Optional[Sequence[str]] = None) -> tuple[np.ndarray, list[str]]:
    """Read an EXR: (H, W, C) float32 array and its channel names.

    Without `channels`, the order is Y, or R,G,B(,A) when present, else the file's order.
    """
    import OpenEXR

    f = OpenEXR.File(str(path), separate_channels=True)  # else R,G,B come back merged as "RGB"
    chans = f.channels()
    if channels is None:
        names = list(chans)
        for pref in (["R", "G", "B", "A"], ["R", "G", "B"], ["Y"]):
            if set(pref) == set(names):
                names = pref
                break
    else:
        names = list(channels)
    planes = []
    for n in names:
        px = np.asarray(chans[n].pixels, dtype=np.float32)
        planes.append(px if px.ndim == 2 else px[..., 0])
    return np.stack(planes, -1), names


def write_png(path, rgb8: np.ndarray) -> Path:
    """Write a uint8 (H, W, 3|4) array as PNG (atomically)."""
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(rgb8, np.uint8)).save(tmp, format="PNG")
    return path


def write_png_preview(path, array, kind: str = "linear") -> Path:
    """sRGB PNG preview of a float image (see `imaging.previews.preview` for the pass kinds)."""
    from drlab.framework.imaging.previews import preview

    return write_png(path, preview(array, kind))


def write_image(stem, image, kind: str = "linear") -> tuple[Path, Path]:
    """``stem.exr`` (float32 linear data) and ``stem.png`` (sRGB preview); returns both paths."""
    stem = Path(stem)
    exr, png = stem.with_name(stem.name + ".exr"), stem.with_name(stem.name + ".png")
    write_exr(exr, image)
    write_png_preview(png, image, kind)
    return exr, png
