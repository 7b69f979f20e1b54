"""Point-light calibration from mirror spheres (seed "Stylize My Wrinkles", section A).

Each witness camera sees the light's reflection in each mirror sphere. Per (camera, sphere):
sub-pixel highlight detection (intensity-weighted centroid of the bright blob inside the
sphere's projected disk), back-projection of that pixel onto the sphere (point O, normal N),
view direction V (sphere -> camera) and reflected ray L = 2 (N.V) N - V. The light is the point
closest to all rays in the least-squares sense, eqs. (2)-(4):

    A = sum_i (I - L_i L_i^T),   b = sum_i (I - L_i L_i^T) O_i,   P = A^-1 b.

Cameras are `framework.render.cameras.Camera`s (perspective). Pixel coordinates are continuous:
pixel (col, row) has its centre at (col + 0.5, row + 0.5).

`refine_point_light` goes beyond the seed: it re-renders the rig (scenes.light_rig) at the
current estimate and moves the light until the highlights detected in the renders coincide with
those detected in the captured images (Gauss-Newton, Jacobian by forward differences of
renders). Detector and pixel-quantisation biases are the same in both, so they cancel. It never
returns a point whose (independently re-rendered) highlight error is larger than the plain
estimate's: it keeps the better of the two.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from scipy import ndimage

from drlab.framework.errors import DrlabInputError
from drlab.framework.render.cameras import Camera


# ----------------------------------------------------------------------------------------------
# camera model
def pixel_rays(cam: Camera, cols, rows):
    """World-space origins and unit directions (..., 3) of rays through continuous pixel coords."""
    cols, rows = np.asarray(cols, np.float64), np.asarray(rows, np.float64)
    d = cam.ray_directions(cols.reshape(-1), rows.reshape(-1)).reshape(*cols.shape, 3)
    o = np.broadcast_to(cam.origin, d.shape)
    return o, d


def project(cam: Camera, pts) -> np.ndarray:
    """World points (..., 3) -> continuous pixel coords (..., 2) as (col, row)."""
    p = np.asarray(pts, np.float64)
    return cam.project(p.reshape(-1, 3)).reshape(*p.shape[:-1], 2)


def ray_sphere(o, d, c, r):
    """First hit distance of rays with a sphere (nan where missed)."""
    oc = o - np.asarray(c, np.float64)
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where(disc > 0, t, np.nan)


def sphere_mask(cam: Camera, sphere: dict, shrink_px: float = 1.0) -> np.ndarray:
    """Boolean (H, W): pixel centres whose ray hits the sphere, shrunk by `shrink_px`."""
    w, h = cam.width, cam.height
    rows, cols = np.mgrid[0:h, 0:w] + 0.5
    o, d = pixel_rays(cam, cols, rows)
    hit = np.isfinite(ray_sphere(o, d, sphere["center"], float(sphere["radius"])))
    if shrink_px > 0:
        hit = ndimage.binary_erosion(hit, iterations=int(math.ceil(shrink_px)))
    return hit


# ----------------------------------------------------------------------------------------------
def detect_highlight(
    image, cam: Camera, sphere: dict, rel_threshold: float = 0.25, contrast: float = 4.0
) -> Optional[np.ndarray]:
    """Sub-pixel centroid (col, row) of the light's reflection on `sphere`, or None.

    The brightest pixel inside the sphere's projected disk seeds a connected blob of pixels
    above `rel_threshold` x its value; the centroid is weighted by (value - threshold).
    None when the disk is empty, the peak is not `contrast` times the disk's 90th percentile
    or not positive.
    """
    img = np.asarray(image, dtype=np.float64)
    lum = img.mean(-1) if img.ndim == 3 else img
    mask = sphere_mask(cam, sphere)
    if not mask.any():
        return None
    vals = np.where(mask, lum, -np.inf)
    idx = np.unravel_index(np.argmax(vals), vals.shape)
    peak = vals[idx]
    if not np.isfinite(peak) or peak <= 0 or peak < contrast * np.percentile(lum[mask], 90):
        return None
    thr = rel_threshold * peak
    lab, _ = ndimage.label((lum > thr) & mask)
    blob = lab == lab[idx]
    wgt = np.where(blob, lum - thr, 0.0)
    rows, cols = np.mgrid[0 : lum.shape[0], 0 : lum.shape[1]] + 0.5
    s = wgt.sum()
    return np.array([(wgt * cols).sum() / s, (wgt * rows).sum() / s])


def reflected_ray(cam: Camera, sphere: dict, pix) -> tuple[np.ndarray, np.ndarray]:
    """Back-project pixel `pix` onto the sphere: (O, L) with L = 2 (N.V) N - V."""
    o, d = pixel_rays(cam, pix[0], pix[1])
    t = ray_sphere(o, d, sphere["center"], float(sphere["radius"]))
    if not np.isfinite(t):
        # centroid just outside the silhouette: use the closest point of the sphere
        c = np.asarray(sphere["center"], np.float64)
        t = float(np.dot(c - o, d))
    O = o + t * d
    N = O - np.asarray(sphere["center"], np.float64)
    N /= np.linalg.norm(N)
    V = -d
    L = 2.0 * np.dot(N, V) * N - V
    return O, L / np.linalg.norm(L)


def closest_point_to_rays(origins, dirs) -> np.ndarray:
    """argmin_P sum_i |(I - L_i L_i^T)(P - O_i)|^2 (eqs. 2-4)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for O, L in zip(origins, dirs):
        M = np.eye(3) - np.outer(L, L)
        A += M
        b += M @ O
    return np.linalg.solve(A, b)


def _check_inputs(images, cameras, spheres):
    if len(images) != len(cameras):
        raise DrlabInputError(f"{len(images)} images for {len(cameras)} cameras")
    if len(spheres) < 1 or len(cameras) * len(spheres) < 2:
        raise DrlabInputError("need at least two (camera, sphere) reflections")
    for k, (img, cam) in enumerate(zip(images, cameras)):
        w, h = cam.width, cam.height
        a = np.asarray(img)
        if a.ndim not in (2, 3) or a.shape[:2] != (h, w):
            raise DrlabInputError(f"camera {k}: image shape {a.shape} does not match {h}x{w}")
    for j, s in enumerate(spheres):
        if "center" not in s or "radius" not in s or float(s["radius"]) <= 0:
            raise DrlabInputError(f"sphere {j}: needs center [x, y, z] and radius > 0")


def detect_all(images, cameras, spheres) -> list:
    """Highlight centroids [(cam, sphere, (col, row))]; ValueError naming the first miss."""
    out = []
    for k, (img, cam) in enumerate(zip(images, cameras)):
        for j, s in enumerate(spheres):
            c = detect_highlight(img, cam, s)
            if c is None:
                raise ValueError(f"no light highlight found for camera {k} on sphere {j}")
            out.append((k, j, c))
    return out


def triangulate(detections, cameras, spheres) -> np.ndarray:
    rays = [reflected_ray(cameras[k], spheres[j], c) for k, j, c in detections]
    return closest_point_to_rays([r[0] for r in rays], [r[1] for r in rays])


def estimate_point_light(images, cameras, spheres) -> np.ndarray:
    """Light position (3,) from mirror-sphere images (see module docstring).

    images: list (one per camera) of float (H, W, 3) linear images showing every sphere.
    Raises ValueError naming the camera and sphere when a highlight is missing.
    """
    _check_inputs(images, cameras, spheres)
    return triangulate(detect_all(images, cameras, spheres), cameras, spheres)


def refine_point_light(
    images,
    rig,
    p0,
    iters: int = 4,
    step: float = 0.03,
    spp: int = None,
    seed: int = 1,
    verify_spp: int = None,
    verify_seeds: int = 2,
    margin: float = 0.2,
) -> tuple[np.ndarray, dict]:
    """Analysis-by-synthesis refinement: render `rig` (scenes.light_rig.LightRig with the same
    cameras and spheres) at the estimate, detect its highlights the same way and solve
    min_P sum |c_render(P) - c_image|^2 by Gauss-Newton. The Jacobian comes from forward
    differences of renders at `p0` (3 renders) and is reused (the map is smooth and nearly
    linear over the few mm of correction).

    Keep-the-better: the Gauss-Newton iterates are chosen on the renders of one seed, so the
    choice can follow Monte Carlo noise; the plain estimate `p0` and the chosen iterate are
    therefore re-rendered with `verify_seeds` fresh seeds at `verify_spp` (default 2 x the
    rig's spp) and the refined point is returned only if its mean re-render error (rms pixel
    distance of the highlights) is smaller than p0's by more than `margin` (relative: smaller
    differences are within the renders' noise). Cost: 4 + iters + 2 verify_seeds renders.

    Returns (P, info) with info = {"history": rms before each step and after the last,
    "rerender_error_plain", "rerender_error_refined" (verified, px), "kept": "refined" or
    "plain"}."""
    cams, sph = rig.cameras, rig.spheres
    obs = np.concatenate([c for _, _, c in detect_all(images, cams, sph)])

    def centroids(p, spp=spp, seed=seed):
        imgs = rig.render(p, spp=spp, seed=seed)
        return np.concatenate([c for _, _, c in detect_all(imgs, cams, sph)])

    p0 = np.asarray(p0, np.float64).copy()
    p = p0.copy()
    c0 = centroids(p)
    J = np.zeros((len(c0), 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = step
        J[:, a] = (centroids(p + e) - c0) / step
    Jp = np.linalg.pinv(J)
    hist = []
    best = (np.inf, p.copy())
    for it in range(iters + 1):
        r = c0 - obs
        rms = float(np.sqrt(np.mean(r**2)))
        hist.append(rms)
        if rms < best[0]:
            best = (rms, p.copy())
        if it == iters:
            break
        p = p - Jp @ r
        c0 = centroids(p)
    vspp = verify_spp or 2 * (spp or getattr(rig, "spp", 8))

    def verified(q):
        errs = [
            np.sqrt(np.mean((centroids(q, vspp, seed + 1000 + 17 * k) - obs) ** 2))
            for k in range(verify_seeds)
        ]
        return float(np.mean(errs))

    e_plain = verified(p0)
    e_ref = verified(best[1]) if not np.allclose(best[1], p0) else e_plain
    keep = e_ref < (1.0 - margin) * e_plain
    info = {
        "history": hist,
        "rerender_error_plain": e_plain,
        "rerender_error_refined": e_ref,
        "kept": "refined" if keep else "plain",
    }
    return (best[1] if keep else p0), info
