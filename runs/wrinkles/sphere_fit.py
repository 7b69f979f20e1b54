"""Mirror spheres' centres from their outlines in calibrated photos (beyond the seed).

The light's position depends on the spheres' centres far more than on the highlights
(`lightcal.position_per_sphere_offset`: a sphere 1 mm off moves the light 1-3 cm), and a sphere's
offset leaves its reflected rays consistent with each other, so the highlights cannot reveal it.
Its outline can: a sphere of known radius r seen from a camera at o is bounded by the rays
tangent to it, whose distance from the centre c is exactly r. So, per sphere:

1. predict its outline in each camera from the current centre (`outline`: the tangent cone);
2. search along each outline point's image normal for the strongest edge (`find_edges`:
   bilinear samples, a smoothed derivative, the sub-pixel peak of its magnitude), keeping the
   points whose edge is at least `min_strength` x the median one (another sphere in front, a
   highlight on the rim, the image border);
3. move c so that the edge points' rays lie at distance r from it (`scipy.optimize.
   least_squares`, soft-L1 loss at half a pixel, every camera at once), and repeat with a
   narrower search band;
4. check: the same edges fitted with the radius free must give the given radius to 1 %. An
   edge that is not the outline (a perfect mirror shows no outline, and the strongest edge is
   then the room's reflection compressed just inside the rim) gives a smaller sphere: 1.2-1.6 %
   smaller on traced perfect mirrors and mirrors of reflectance 0.9, against 0.006-0.6 % for
   traced reflectance 0.6 and 0.2 % (chrome) / 0.4 % (silver) for Mitsuba's conductors.

A mirror's outline is visible because a real mirror reflects less than all light (chrome
~0.6): the sphere's rim is darker than the background it shows. A perfect mirror in front of a
uniform background has no outline; the fit then finds no consistent edge and says so
(`SphereFit.ok` False: rms residual above `max_rms_px`, fewer than half the points kept, a
move of more than half the radius, or the free radius off by more than `max_radius_misfit`).

Where the outline is found, a real mirror biases it slightly: its reflectance rises to 1 at
grazing angles (Fresnel), so the contrast fades over the last pixel of the rim and the outline
looks smaller, the sphere farther from the cameras. Measured on Mitsuba's `light_rig` with
chrome and silver spheres (radius 0.2) in front of a uniform environment: centres within
0.0012 (chrome) and 0.0025 (silver) of the truth, each moved away from the cameras, from starts
0.013-0.015 off.
The radius is taken as given (a ball's diameter is known to a few micrometres; the outline's
size and distance trade off against each other in one camera).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize


@dataclass
class SphereFit:
    """A sphere's fitted centre (3,), how far it moved (world units), the rms distance of the
    kept edge rays from the fitted sphere in pixels, the fraction of outline points kept,
    whether the fit is trusted (`ok`), and the radius of the same edges fitted with the radius
    free, over the given one (`radius_ratio`)."""

    center: np.ndarray
    moved: float
    rms_px: float
    kept: float
    ok: bool
    radius_ratio: float


def outline(cam, center, radius: float, n: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """The sphere's outline in `cam`'s image: points (n, 2) in film pixels and their outward
    unit normals (n, 2), from the cone of rays tangent to the sphere (`n` around it)."""
    from drlab.runs.wrinkles.lightcal import tangent_rays

    o = np.asarray(cam.origin, np.float64)
    p = cam.project(o + tangent_rays(o, center, radius, n))
    q = cam.project(o + tangent_rays(o, center, radius, n, widen=1 + 1e-4))
    nrm = q - p
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def find_edges(
    lum: np.ndarray, points: np.ndarray, normals: np.ndarray, half_px: float, step: float = 0.25
) -> tuple[np.ndarray, np.ndarray]:
    """Edge positions (n, 2) and strengths (n,) along each point's normal within +-`half_px`:
    the sub-pixel peak of |d lum / dt| (bilinear samples every `step` px, a Gaussian
    derivative of sigma 0.5 px: wider ones mix in the reflection's own gradient just inside the
    rim, where the mirror compresses the whole room behind it). Strength 0 where the search
    leaves the image."""
    h, w = lum.shape
    t = np.arange(-half_px, half_px + step / 2, step)
    xy = points[:, None, :] + t[None, :, None] * normals[:, None, :]  # (n, T, 2) col, row
    inside = (
        (xy[..., 0] >= 0.5)
        & (xy[..., 0] <= w - 0.5)
        & (xy[..., 1] >= 0.5)
        & (xy[..., 1] <= h - 0.5)
    ).all(1)
    vals = ndimage.map_coordinates(
        lum, [xy[..., 1].ravel() - 0.5, xy[..., 0].ravel() - 0.5], order=1, mode="nearest"
    ).reshape(xy.shape[:2])
    g = np.abs(ndimage.gaussian_filter1d(vals, 0.5 / step, axis=1, order=1))
    k = np.clip(np.argmax(g, 1), 1, len(t) - 2)
    rows = np.arange(len(k))
    gm, g0, gp = g[rows, k - 1], g[rows, k], g[rows, k + 1]
    den = gm - 2 * g0 + gp
    frac = np.where(np.abs(den) > 1e-30, 0.5 * (gm - gp) / np.where(den == 0, 1, den), 0.0)
    tk = t[k] + np.clip(frac, -0.5, 0.5) * step
    return points + tk[:, None] * normals, np.where(inside, g0, 0.0)


def _rays(cam, pix) -> tuple[np.ndarray, np.ndarray]:
    d = cam.ray_directions(pix[:, 0], pix[:, 1])
    return np.broadcast_to(np.asarray(cam.origin, np.float64), d.shape), d


def _px_size(cam, center) -> float:
    """World units per pixel at the sphere's distance (rays of neighbouring pixels)."""
    c = cam.project(np.asarray(center, np.float64)[None])[0]
    d = cam.ray_directions(np.array([c[0], c[0] + 1.0]), np.array([c[1], c[1]]))
    dist = float(np.linalg.norm(np.asarray(center) - cam.origin))
    return dist * float(np.linalg.norm(d[1] - d[0]))


def fit_sphere(
    images,
    cameras,
    sphere: dict,
    sweeps=(0.25, 0.1, 0.05),
    n: int = 256,
    min_strength: float = 0.3,
    max_rms_px: float = 1.0,
    max_radius_misfit: float = 0.01,
) -> SphereFit:
    """Refit a sphere's centre to its outlines (module docstring). `images`: one (H, W[, 3])
    linear image per camera; `sweeps`: the search band of each pass, as a fraction of the
    outline's radius in pixels (at least 2 px)."""
    c0 = np.asarray(sphere["center"], np.float64)
    r = float(sphere["radius"])
    lums = [
        np.asarray(im, np.float64).mean(-1) if np.ndim(im) == 3 else np.asarray(im) for im in images
    ]
    c = c0.copy()
    rms, kept = np.inf, 0.0
    for band in sweeps:
        O, D, S, scale = [], [], [], []
        for cam, lum in zip(cameras, lums):
            pts, nrm = outline(cam, c, r, n)
            rad_px = float(np.median(np.linalg.norm(pts - pts.mean(0), axis=1)))
            edges, strength = find_edges(lum, pts, nrm, max(2.0, band * rad_px))
            good = strength > 0
            if good.any():
                good &= strength >= min_strength * np.median(strength[good])
            o, d = _rays(cam, edges[good])
            O.append(o)
            D.append(d)
            S.append(np.full(int(good.sum()), _px_size(cam, c)))
            scale.append(good.mean())
        O, D, S = np.concatenate(O), np.concatenate(D), np.concatenate(S)
        kept = float(np.mean(scale))
        if len(O) < 6:
            return SphereFit(c0, 0.0, np.inf, kept, False, np.nan)

        def resid(x):
            v = x - O
            perp = v - np.sum(v * D, 1, keepdims=True) * D
            return (np.linalg.norm(perp, axis=1) - r) / S  # in pixels

        sol = optimize.least_squares(resid, c, loss="soft_l1", f_scale=0.5, x_scale=r)
        c = sol.x
        rms = float(np.sqrt(np.mean(np.square(resid(c)))))

    def resid_free(x):  # centre and radius both free: the outline's own radius
        v = x[:3] - O
        perp = v - np.sum(v * D, 1, keepdims=True) * D
        return (np.linalg.norm(perp, axis=1) - x[3]) / S

    free = optimize.least_squares(resid_free, np.r_[c, r], loss="soft_l1", f_scale=0.5, x_scale=r).x
    ratio = float(free[3] / r)
    moved = float(np.linalg.norm(c - c0))
    ok = bool(
        rms <= max_rms_px
        and kept >= 0.5
        and moved <= 0.5 * r
        and abs(ratio - 1) <= max_radius_misfit
    )
    return SphereFit(c, moved, rms, kept, ok, ratio)
