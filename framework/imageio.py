"""Image files: float32 OpenEXR for data, sRGB-encoded 8-bit PNG previews (colour-science).

Channel conventions (also used by `drlab render`): single-channel images are written as `Y`,
3-channel ones as `R, G, B`, other channel counts need explicit `channels` names.
Writes go to a temporary file first and are renamed into place, so a crash never leaves a
half-written image.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Optional, Sequence

import numpy as np


def _colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns about optional matplotlib on import
        import colour
    return colour


def _as_hwc(array) -> np.ndarray:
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


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")


def write_exr(path, array, channels: Optional[Sequence[str]] = None) -> Path:
    """Write an (H, W[, C]) float image as a float32 EXR (ZIP compression). Returns the path."""
    import OpenEXR
    a = _as_hwc(array)
    names = list(channels) if channels is not None else default_channels(a.shape[2])
    if len(names) != a.shape[2]:
        raise ValueError(f"{len(names)} channel names for a {a.shape[2]}-channel image")
    path = Path(path)
    data = {n: np.ascontiguousarray(a[..., i]) for i, n in enumerate(names)}
    tmp = _tmp(path)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, data).write(str(tmp))
    os.replace(tmp, path)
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


def to_srgb8(array, exposure: float = 1.0) -> np.ndarray:
    """Linear (H, W, C) float -> sRGB-encoded uint8 (H, W, 3); 1 channel is shown as grey."""
    colour = _colour()
    a = _as_hwc(array) * exposure
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.shape[2] == 2:
        a = np.concatenate([a, np.zeros_like(a[..., :1])], 2)
    elif a.shape[2] > 3:
        a = a[..., :3]
    enc = colour.cctf_encoding(np.clip(np.nan_to_num(a), 0.0, 1.0), function="sRGB")
    return np.round(np.clip(enc, 0, 1) * 255).astype(np.uint8)


def preview(array, kind: str = "linear") -> np.ndarray:
    """uint8 RGB preview of a pass: `normals` map [-1, 1] to [0, 1] (no sRGB curve), `depth` is
    normalised to its foreground range (near = bright), `segments` get one colour per label,
    anything else is linear radiance/coverage through the sRGB curve."""
    a = _as_hwc(array)
    if kind == "normals":
        return np.round(np.clip((a[..., :3] * 0.5 + 0.5) * (np.abs(a[..., :3]).sum(-1, keepdims=True) > 0), 0, 1) * 255).astype(np.uint8)
    if kind == "depth":
        d = a[..., 0]
        fg = d > 0
        out = np.zeros_like(d)
        if fg.any():
            lo, hi = d[fg].min(), d[fg].max()
            out[fg] = 1.0 - 0.8 * (d[fg] - lo) / max(hi - lo, 1e-8)
        return to_srgb8(out[..., None])
    if kind == "segments":
        colours = segment_palette(a.shape[2])
        rgb = np.einsum("hwl,lc->hwc", np.clip(a, 0, 1), colours)
        return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return to_srgb8(a)


def segment_palette(n: int) -> np.ndarray:
    """(n, 3) distinct colours in [0, 1] (fixed, so previews are comparable across runs)."""
    base = np.array([[0.85, 0.75, 0.65], [0.35, 0.2, 0.1], [0.2, 0.5, 0.95], [0.95, 0.55, 0.1],
                     [0.85, 0.15, 0.3], [0.55, 0.1, 0.55], [0.2, 0.75, 0.3], [0.95, 0.9, 0.2]])
    if n <= len(base):
        return base[:n]
    extra = np.random.default_rng(0).uniform(0.1, 0.95, (n - len(base), 3))
    return np.concatenate([base, extra])


def write_png(path, rgb8: np.ndarray) -> Path:
    """Write a uint8 (H, W, 3|4) array as PNG (atomically)."""
    from PIL import Image
    path = Path(path)
    tmp = _tmp(path)
    Image.fromarray(np.asarray(rgb8, np.uint8)).save(tmp, format="PNG")
    os.replace(tmp, path)
    return path


def write_png_preview(path, array, kind: str = "linear") -> Path:
    """sRGB PNG preview of a float image (see `preview` for the pass kinds)."""
    return write_png(path, preview(array, kind))
