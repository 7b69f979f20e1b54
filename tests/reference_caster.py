"""An independent ray caster for render tests: numpy, float64, Moller-Trumbore, no Mitsuba,
no Dr.Jit and no drlab render code. Its own pinhole model reads only a `Camera`'s matrix, fov
and size (Mitsuba's convention: the camera looks along +z, image x along -x_camera, y along
-y_camera, (0, 0) the top-left corner)."""

from __future__ import annotations

import numpy as np


def unit(x: np.ndarray) -> np.ndarray:
    """x (..., 3) scaled to unit length along the last axis."""
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def camera_frame(cam):
    """(origin (3,), camera-to-world rotation (3, 3), focal length in pixels (fov along x))."""
    m = np.asarray(cam.to_world, np.float64)
    assert cam.fov_axis == "x" and cam.projection == "perspective"
    return m[:3, 3], m[:3, :3], 0.5 * cam.width / np.tan(np.radians(cam.fov_deg) / 2)


def reference_hits(v: np.ndarray, f: np.ndarray, cam, k: int = 8) -> dict:
    """The nearest hit of k x k rays per pixel (cell centres), two-sided, beyond the near clip.

    v (N, 3) float, f (F, 3) int. Returns a dict of per-hit arrays (rays that miss are left
    out): `sample` (H, int: pixel index * k * k + sub-sample, pixel index = y * W + x), `pixel`
    (H,), `face` (H,), `bary` (H, 3) barycentric weights of the face's three corners, `t` (H,)
    ray distance, `origin` (3,) the camera centre and `dirs` (H, 3) unit ray directions.
    Candidate (triangle, pixel) pairs come from each triangle's projected bounding box plus a
    pixel, so every vertex must lie in front of the camera."""
    o, R, foc = camera_frame(cam)
    W, H = cam.width, cam.height
    pc = (v - o) @ R
    assert (pc[:, 2] > 1e-6).all(), "the reference needs every vertex in front of the camera"
    xy = np.stack([0.5 * W - foc * pc[:, 0] / pc[:, 2], 0.5 * H - foc * pc[:, 1] / pc[:, 2]], -1)
    t = xy[f]  # (F, 3, 2)
    lo = np.floor(t.min(1)).astype(np.int64) - 1
    hi = np.floor(t.max(1)).astype(np.int64) + 1
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [W - 1, H - 1])
    span = np.maximum(hi - lo + 1, 0)
    count = span[:, 0] * span[:, 1]
    fi = np.repeat(np.arange(len(f)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    px = lo[fi, 0] + local % np.maximum(span[fi, 0], 1)
    py = lo[fi, 1] + local // np.maximum(span[fi, 0], 1)
    sub = (np.arange(k) + 0.5) / k
    sx, sy = np.meshgrid(sub, sub, indexing="xy")
    sx, sy = sx.ravel(), sy.ravel()
    fi = np.repeat(fi, k * k)
    fx = np.repeat(px, k * k) + np.tile(sx, len(px))
    fy = np.repeat(py, k * k) + np.tile(sy, len(py))
    sample = (np.repeat(py * W + px, k * k)) * (k * k) + np.tile(np.arange(k * k), len(px))
    d = np.stack([-(fx - 0.5 * W) / foc, -(fy - 0.5 * H) / foc, np.ones_like(fx)], -1) @ R.T
    d = unit(d)
    p0, p1, p2 = (v[f[fi, j]] for j in range(3))
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(-1)
    ok = det != 0
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    tv = o - p0
    uu = (tv * pv).sum(-1) * inv
    qv = np.cross(tv, e1)
    vv = (d * qv).sum(-1) * inv
    tt = (e2 * qv).sum(-1) * inv
    hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (tt > cam.near_clip)
    s, tt, fh, uu, vv, d = sample[hit], tt[hit], fi[hit], uu[hit], vv[hit], d[hit]
    order = np.lexsort((tt, s))
    s, tt, fh, uu, vv, d = s[order], tt[order], fh[order], uu[order], vv[order], d[order]
    first = np.ones(len(s), bool)
    first[1:] = s[1:] != s[:-1]
    s, tt, fh, uu, vv, d = s[first], tt[first], fh[first], uu[first], vv[first], d[first]
    bary = np.stack([1 - uu - vv, uu, vv], -1)
    return {
        "sample": s,
        "pixel": s // (k * k),
        "face": fh,
        "bary": bary,
        "t": tt,
        "origin": o,
        "dirs": d,
    }
