"""Simulation preset library (seed section C) and face-wide interpolation over a UV map.

A preset is a directory with `preset.json` ({"params": {11 simulation parameters}, "meta": {...}})
and `preview.png` (displacement map | Lambert-shaded render with a light from the upper left).

`face_displacement(anchors, size)` places presets at UV points of a face's texture map and
interpolates their parameters smoothly (normalised Gaussian radial-basis weights in UV); the map
is synthesised tile by tile (each tile simulated with the parameters at its centre, periodic, so
it can be placed anywhere) and the overlapping tiles are blended with raised-cosine windows
that form a partition of unity. The orientation is interpolated in the doubled-angle
representation (u, v) -> r (cos 2a, sin 2a), because a and a + pi describe the same wrinkles.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import PARAM_NAMES, SimParams, simulate


def _as_params(p) -> SimParams:
    if isinstance(p, SimParams):
        return SimParams(**p.as_dict()).validate()
    if isinstance(p, dict):
        unknown = set(p) - set(PARAM_NAMES)
        if unknown:
            raise DrlabInputError(f"preset: unknown parameter(s) {sorted(unknown)}")
        return SimParams(**p).validate()
    raise DrlabInputError(f"preset parameters must be SimParams or dict, got {type(p).__name__}")


def preview_image(params: SimParams, size: int = 128, seed: int = 0) -> np.ndarray:
    """(size, 2 size, 3) uint8: displacement (grey) | Lambert shading (upper-left light)."""
    h = simulate(params, size, seed=seed).astype(np.float64)
    d = (h - h.min()) / max(np.ptp(h), 1e-12)
    gx = (np.roll(h, -1, 1) - np.roll(h, 1, 1)) * size * 0.004
    gy = (np.roll(h, 1, 0) - np.roll(h, -1, 0)) * size * 0.004
    n = np.stack([-gx, -gy, np.ones_like(h)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    l = np.array([-0.5, 0.5, 0.7])
    l /= np.linalg.norm(l)
    s = np.clip(n @ l, 0, 1)
    img = np.concatenate([d, s / max(s.max(), 1e-12)], 1)
    return (np.repeat(img[..., None], 3, -1) * 255 + 0.5).astype(np.uint8)


def save_preset(path, params, meta: Optional[dict] = None, preview_size: int = 128) -> Path:
    """Write `path/preset.json` and `path/preview.png`; returns the directory."""
    from drlab.framework.atomic import atomic_write_text
    from drlab.framework.imaging.files import write_png

    p = _as_params(params)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        path / "preset.json", json.dumps({"params": p.as_dict(), "meta": meta or {}}, indent=2)
    )
    write_png(path / "preview.png", preview_image(p, preview_size))
    return path


def load_preset(path) -> tuple[SimParams, dict]:
    f = Path(path) / "preset.json"
    if not f.is_file():
        raise DrlabInputError(f"preset {path}: no preset.json")
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as exc:
        raise DrlabInputError(f"preset {f}: invalid JSON ({exc})") from None
    return _as_params(d.get("params", {})), d.get("meta", {})


def load_library(root) -> dict:
    """{name: SimParams} of every preset directory under `root`."""
    root = Path(root)
    return {p.parent.name: load_preset(p.parent)[0] for p in sorted(root.glob("*/preset.json"))}


# ----------------------------------------------------------------------------------------------
def _encode(p: SimParams) -> np.ndarray:
    z = p.to_unit()
    r, a = math.hypot(p.orient_u, p.orient_v), p.angle
    z[1], z[2] = r * math.cos(2 * a), r * math.sin(2 * a)  # doubled angle (in [-1, 1])
    return z


def _decode(z: np.ndarray) -> SimParams:
    z = np.asarray(z, np.float64).copy()
    c, s = z[1], z[2]
    r = min(math.hypot(c, s), 1.0)
    a = 0.5 * math.atan2(s, c)
    u, v = r * math.cos(a), r * math.sin(a)
    z[1], z[2] = (u + 1) / 2, (v + 1) / 2
    return SimParams.from_unit(z)


def interpolate_params(anchors: Sequence, uv, radius: float = 0.15) -> list:
    """Parameters at UV points `uv` (M, 2) from anchors [(uv (2,), params), ...]: normalised
    Gaussian RBF weights exp(-|uv - uv_k|^2 / (2 radius^2)) (smooth, exact-ish at anchors)."""
    if not anchors:
        raise DrlabInputError("face presets: need at least one anchor")
    if radius <= 0:
        raise DrlabInputError(f"face presets: radius {radius} must be > 0")
    A = np.array([np.asarray(a[0], np.float64) for a in anchors])
    Z = np.stack([_encode(_as_params(a[1])) for a in anchors])
    q = np.atleast_2d(np.asarray(uv, np.float64))
    d2 = ((q[:, None, :] - A[None]) ** 2).sum(-1)
    logw = -d2 / (2 * radius**2)
    w = np.exp(logw - logw.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    return [_decode(z) for z in w @ Z]


def face_displacement(
    anchors: Sequence,
    size: int = 512,
    tile: int = 128,
    radius: float = 0.15,
    seed: int = 0,
    levels: int = 2,
) -> np.ndarray:
    """Face-wide displacement map (size, size) float32 over the UV square (row 0 = v = 1)."""
    if size % (tile // 2):
        raise DrlabInputError(f"face map size {size} must be a multiple of tile/2 = {tile // 2}")
    stride = tile // 2
    n = size // stride
    out = np.zeros((size, size))
    wsum = np.zeros((size, size))
    win1 = np.sin(np.pi * (np.arange(tile) + 0.5) / tile) ** 2  # sums to 1 at 50% overlap
    win = np.outer(win1, win1)
    centres = []
    for i in range(n):
        for j in range(n):
            r0, c0 = i * stride - stride // 2, j * stride - stride // 2
            rc, cc = r0 + tile / 2, c0 + tile / 2
            centres.append((r0, c0, ((cc % size) / size, 1 - (rc % size) / size)))
    params = interpolate_params(anchors, [c[2] for c in centres], radius)
    for k, ((r0, c0, _), p) in enumerate(zip(centres, params)):
        h = simulate(p, tile, seed=seed * 100003 + k, levels=levels).astype(np.float64)
        rows = (np.arange(tile) + r0) % size
        cols = (np.arange(tile) + c0) % size
        out[np.ix_(rows, cols)] += win * h
        wsum[np.ix_(rows, cols)] += win
    return (out / np.maximum(wsum, 1e-12)).astype(np.float32)
