"""8-bit previews of float images: linear radiance and coverage through the sRGB curve
(`imaging.srgb`), normals mapped to colours, depth normalised, segments coloured per label."""

from __future__ import annotations

import numpy as np

from drlab.framework.imaging.files import as_hwc
from drlab.framework.imaging.srgb import to_srgb8


def srgb8_image(array, exposure: float = 1.0) -> np.ndarray:
    """Linear (H, W, C) float -> sRGB-encoded uint8 (H, W, 3); 1 channel is shown as grey."""
    a = as_hwc(array) * exposure
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.shape[2] == 2:
        a = np.concatenate([a, np.zeros_like(a[..., :1])], 2)
    elif a.shape[2] > 3:
        a = a[..., :3]
    return to_srgb8(a)


def preview(array, kind: str = "linear") -> np.ndarray:
    """uint8 RGB preview of a pass: `normals` map [-1, 1] to [0, 1] (no sRGB curve), `depth` is
    normalised to its foreground range (near = bright), `segments` get one colour per label,
    anything else is linear radiance/coverage through the sRGB curve."""
    a = as_hwc(array)
    if kind == "normals":
        return np.round(
            np.clip(
                (a[..., :3] * 0.5 + 0.5) * (np.abs(a[..., :3]).sum(-1, keepdims=True) > 0), 0, 1
            )
            * 255
        ).astype(np.uint8)
    if kind == "depth":
        d = a[..., 0]
        fg = d > 0
        out = np.zeros_like(d)
        if fg.any():
            lo, hi = d[fg].min(), d[fg].max()
            out[fg] = 1.0 - 0.8 * (d[fg] - lo) / max(hi - lo, 1e-8)
        return srgb8_image(out[..., None])
    if kind == "segments":
        colours = segment_palette(a.shape[2])
        rgb = np.einsum("hwl,lc->hwc", np.clip(a, 0, 1), colours)
        return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return srgb8_image(a)


def segment_palette(n: int) -> np.ndarray:
    """(n, 3) distinct colours in [0, 1] (fixed, so previews are comparable across runs)."""
    base = np.array(
        [
            [0.85, 0.75, 0.65],
            [0.35, 0.2, 0.1],
            [0.2, 0.5, 0.95],
            [0.95, 0.55, 0.1],
            [0.85, 0.15, 0.3],
            [0.55, 0.1, 0.55],
            [0.2, 0.75, 0.3],
            [0.95, 0.9, 0.2],
        ]
    )
    if n <= len(base):
        return base[:n]
    extra = np.random.default_rng(0).uniform(0.1, 0.95, (n - len(base), 3))
    return np.concatenate([base, extra])
