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
    """Distance along each ray to its first hit of the sphere ahead of its origin (nan where it
    misses or the sphere lies behind; from inside the sphere, the exit)."""
    oc = o - np.asarray(c, np.float64)
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - r * r)
    sq = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(-b - sq > 0, -b - sq, -b + sq)
    return np.where((disc > 0) & (t > 0), t, np.nan)


def tangent_rays(origin, center, radius: float, n: int, widen: float = 1.0) -> np.ndarray:
    """Unit rays (n, 3) from `origin` on the cone tangent to the sphere (`widen` x its half
    angle; > 1 passes just outside it), evenly spaced around the cone's axis."""
    a = np.asarray(center, np.float64) - np.asarray(origin, np.float64)
    dist = float(np.linalg.norm(a))
    a /= dist
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    phi = 2 * np.pi * np.arange(n) / n
    alpha = widen * math.asin(min(radius / dist, 1.0))
    return math.cos(alpha) * a + math.sin(alpha) * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )


def _disk_box(cam, sphere: dict) -> Optional[tuple[int, int, int, int]]:
    """(row0, row1, col0, col1): pixels that can see the sphere, from its tangent cone's
    outline (2 px of margin, clipped to the image), or None when the sphere is not wholly in
    front of the camera (then the whole image is searched)."""
    c = np.asarray(sphere["center"], np.float64)
    r = float(sphere["radius"])
    v = c - cam.origin
    if float(np.linalg.norm(v)) <= r or float(np.dot(v, cam.axis)) <= r * 1.000001:
        return None
    rays = tangent_rays(cam.origin, c, r, 64)
    if np.min(rays @ cam.axis) <= 1e-6:
        return None
    px = cam.project(cam.origin + rays)
    c0, r0 = np.floor(px.min(0)) - 2
    c1, r1 = np.ceil(px.max(0)) + 2
    h, wd = cam.height, cam.width
    box = (int(max(r0, 0)), int(min(r1, h)), int(max(c0, 0)), int(min(c1, wd)))
    return box if box[0] < box[1] and box[2] < box[3] else (0, 0, 0, 0)


def sphere_mask(cam, sphere: dict, shrink_px: float = 1.0, occluders=()) -> np.ndarray:
    """Boolean (H, W): pixel centres whose ray hits the sphere, and no sphere of `occluders`
    first, shrunk by `shrink_px`. Rays are cast only inside the sphere's box (`_disk_box`):
    a 24-megapixel image costs its disk's pixels, not the whole frame's."""
    h, w = cam.height, cam.width
    hit = np.zeros((h, w), bool)
    box = _disk_box(cam, sphere)
    r0, r1, c0, c1 = (0, h, 0, w) if box is None else box
    if r0 >= r1 or c0 >= c1:
        return hit
    rows, cols = np.mgrid[r0:r1, c0:c1] + 0.5
    o, d = pixel_rays(cam, cols, rows)
    t = ray_sphere(o, d, sphere["center"], float(sphere["radius"]))
    seen = np.isfinite(t)
    for other in occluders:
        t2 = ray_sphere(o, d, other["center"], float(other["radius"]))
        seen &= ~(np.isfinite(t2) & (t2 < t))
    if shrink_px > 0:  # the box has 2 px of margin: eroding inside it is eroding the image
        seen = ndimage.binary_erosion(seen, iterations=int(math.ceil(shrink_px)))
    hit[r0:r1, c0:c1] = seen
    return hit


# ----------------------------------------------------------------------------------------------
def highlight_blob(
    image, cam, sphere: dict, rel_threshold: float = 0.25, contrast: float = 4.0, occluders=()
) -> Optional[np.ndarray]:
    """Boolean (H, W): the light's reflection on `sphere`, or None.

    Inside the sphere's projected disk (less the `occluders` in front of it), the connected
    spots above `contrast` x the disk's 90th percentile are candidates; the one of the largest
    flux above that level is the light's (a single hot pixel brighter than the highlight is not
    taken for it), and the blob is the connected region above `rel_threshold` x its peak
    around its peak. None when the disk is empty or no spot stands out. The search runs in the
    disk's bounding box only."""
    mask = sphere_mask(cam, sphere, occluders=occluders)
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return None
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    lum = _luminance(np.asarray(image)[r0:r1, c0:c1])
    m = mask[r0:r1, c0:c1]
    level = contrast * np.percentile(lum[m], 90)
    lab, n = ndimage.label((lum > level) & m & (lum > 0))
    if n == 0:
        return None
    flux = ndimage.sum(lum - level, lab, index=np.arange(1, n + 1))
    vals = np.where(lab == int(np.argmax(flux)) + 1, lum, -np.inf)
    idx = np.unravel_index(np.argmax(vals), vals.shape)
    lab, _ = ndimage.label((lum > rel_threshold * vals[idx]) & m)
    blob = np.zeros(mask.shape, bool)
    blob[r0:r1, c0:c1] = lab == lab[idx]
    return blob


def _luminance(image) -> np.ndarray:
    """(H, W) float64 of an (H, W) or (H, W, C) image (the channels' mean)."""
    img = np.asarray(image, dtype=np.float64)
    return img.mean(-1) if img.ndim == 3 else img


def _luminance_at(image, rows, cols) -> np.ndarray:
    """The luminance (N,) of an (H, W[, C]) image at the pixels (rows, cols)."""
    img = np.asarray(image)
    v = img[rows, cols].astype(np.float64)
    return v.mean(-1) if img.ndim == 3 else v


def detect_highlight(
    image, cam, sphere: dict, rel_threshold: float = 0.25, contrast: float = 4.0, occluders=()
) -> Optional[np.ndarray]:
    """Sub-pixel centroid (col, row) of the light's reflection on `sphere`, or None
    (`highlight_blob`): the blob's pixels weighted by (value - threshold)."""
    blob = highlight_blob(image, cam, sphere, rel_threshold, contrast, occluders)
    return None if blob is None else blob_centroid(image, blob, rel_threshold)


def blob_centroid(image, blob: np.ndarray, rel_threshold: float = 0.25) -> np.ndarray:
    """(col, row) of a highlight blob (H, W): its pixels weighted by (value - `rel_threshold` x
    its peak)."""
    rows, cols = np.nonzero(blob)
    lum = _luminance_at(image, rows, cols)
    wgt = lum - rel_threshold * lum.max()
    s = wgt.sum()
    return np.array([(wgt * (cols + 0.5)).sum() / s, (wgt * (rows + 0.5)).sum() / s])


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


def closest_point_to_rays(origins, dirs, weights=None) -> np.ndarray:
    """argmin_P sum_i w_i |(I - L_i L_i^T)(P - O_i)|^2 (eqs. 2-4; w_i = 1 by default)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    weights = np.ones(len(origins)) if weights is None else weights
    for O, L, w in zip(origins, dirs, weights):
        M = w * (np.eye(3) - np.outer(L, L))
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


class MissingHighlight(ValueError):
    """No highlight of the light in the image of `camera` on `sphere` (indices)."""

    def __init__(self, camera: int, sphere: int):
        super().__init__(f"no light highlight found for camera {camera} on sphere {sphere}")
        self.camera, self.sphere = camera, sphere


def detect_all(images, cameras, spheres) -> list:
    """Highlight centroids [(cam, sphere, (col, row))]; `MissingHighlight` for the first miss."""
    out = []
    for k, (img, cam) in enumerate(zip(images, cameras)):
        for j, s in enumerate(spheres):
            c = detect_highlight(img, cam, s)
            if c is None:
                raise MissingHighlight(k, j)
            out.append((k, j, c))
    return out


def triangulate(detections, cameras, spheres, weighted: bool = False) -> np.ndarray:
    """The point closest to the detections' reflected rays (the seed's eqs. 2-4).

    `weighted`: each ray weighted by 1 / sigma_i^2, sigma_i the distance by which one pixel of
    centroid error (along the row or the column, rms) moves the ray at the unweighted point:
    near the sphere's silhouette a pixel turns the normal, and the ray, far more than at its
    centre, so grazing reflections count less (least squares under equal pixel noise)."""
    rays = [reflected_ray(cameras[k], spheres[j], c) for k, j, c in detections]
    P = closest_point_to_rays([r[0] for r in rays], [r[1] for r in rays])
    if not weighted:
        return P
    sigma = np.array([ray_sensitivity(cameras[k], spheres[j], c, P) for k, j, c in detections])
    w = 1.0 / np.maximum(sigma, 1e-12 * max(sigma.max(), 1e-300)) ** 2
    return closest_point_to_rays([r[0] for r in rays], [r[1] for r in rays], w)


def ray_sensitivity(cam, sphere: dict, pix, P) -> float:
    """How far (world units, rms over a one-pixel step along the row and the column) the
    reflected ray of centroid `pix` moves at the point `P`."""
    moves = []
    for step in ((1.0, 0.0), (0.0, 1.0)):
        O, L = reflected_ray(cam, sphere, np.asarray(pix, np.float64) + step)
        v = np.asarray(P, np.float64) - O
        moves.append(np.linalg.norm(v - np.dot(v, L) * L))
    return float(np.sqrt(np.mean(np.square(moves))))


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


# ----------------------------------------------------------------------------------------------
# relative light intensities (beyond the seed, which estimates positions only)
def highlight_flux(
    image, cam, sphere: dict, grow_px: int = 3, ring_px: int = 4, occluders=(), blob=None
) -> float:
    """Irradiance at the camera from the light's reflection on `sphere` (image units x sr).

    Sum over the highlight blob grown by `grow_px` (its anti-aliased rim) of (value - the
    median of a `ring_px` ring around it: the sphere's reflection of the rest of the scene)
    x each pixel's solid angle (`cam.pixel_solid_angle`). `blob`: the highlight when already
    found (`highlight_blob`). Raises ValueError without a blob."""
    if blob is None:
        blob = highlight_blob(image, cam, sphere, occluders=occluders)
    if blob is None:
        raise ValueError("no highlight")
    disk = sphere_mask(cam, sphere, shrink_px=0, occluders=occluders)
    rows, cols = np.nonzero(disk)
    pad = grow_px + ring_px + 1  # the dilations below run in the disk's box
    r0, c0 = max(rows.min() - pad, 0), max(cols.min() - pad, 0)
    r1, c1 = rows.max() + 1 + pad, cols.max() + 1 + pad
    disk, blob = disk[r0:r1, c0:c1], blob[r0:r1, c0:c1]
    core = ndimage.binary_dilation(blob, iterations=grow_px) & disk
    ring = ndimage.binary_dilation(core, iterations=ring_px) & disk & ~core
    img = np.asarray(image)[r0:r1, c0:c1]
    bg = float(np.median(_luminance_at(img, *np.nonzero(ring)))) if ring.any() else 0.0
    rows, cols = np.nonzero(core)
    omega = cam.pixel_solid_angle(cols + c0 + 0.5, rows + r0 + 0.5)
    return float(np.sum((_luminance_at(img, rows, cols) - bg) * omega))


def reflection_gain(cam, sphere: dict, pix, light) -> float:
    """Intensity over camera irradiance of a point light's reflection in a mirror sphere.

    A convex mirror of radius r images a point at distance s from the reflection point O, seen
    at incidence angle theta, as an astigmatic virtual image (Coddington's equations):
    1 / s_t = 1 / s + 2 / (r cos theta), 1 / s_s = 1 / s + 2 cos theta / r. The reflected pencil's
    cross-section grows as (1 + x / s_t)(1 + x / s_s) with the distance x from O, so a camera at
    distance D receives E = rho I / (s^2 (1 + D / s_t)(1 + D / s_s)): the gain returned is
    s^2 (1 + D / s_t)(1 + D / s_s) (rho, the mirror's reflectance, taken equal at every angle).
    A plane mirror (r -> inf) gives (s + D)^2; a far light and camera D^2 4 / r^2 (a sphere
    reflects parallel light equally in every direction)."""
    O, _ = reflected_ray(cam, sphere, pix)
    r = float(sphere["radius"])
    N = (O - np.asarray(sphere["center"], np.float64)) / r
    V = cam.origin - O
    D = float(np.linalg.norm(V))
    cos = max(float(np.dot(N, V)) / D, 1e-6)
    s = float(np.linalg.norm(np.asarray(light, np.float64) - O))
    inv_t = 1.0 / s + 2.0 / (r * cos)
    inv_s = 1.0 / s + 2.0 * cos / r
    return s * s * (1.0 + D * inv_t) * (1.0 + D * inv_s)


def ray_residuals(detections, cameras, spheres, P) -> np.ndarray:
    """Distance (world units) of the point `P` from each detection's reflected ray (K,)."""
    out = []
    for k, j, c in detections:
        O, L = reflected_ray(cameras[k], spheres[j], c)
        v = np.asarray(P, np.float64) - O
        out.append(float(np.linalg.norm(v - np.dot(v, L) * L)))
    return np.asarray(out)


def position_per_pixel(detections, cameras, spheres, weighted: bool = False) -> float:
    """How far (world units, rms over 2 x detections) the triangulated light moves when one
    highlight centroid moves by one pixel along its row or column: the geometry's sensitivity
    to detection error (small baselines and far lights make it large)."""
    P = triangulate(detections, cameras, spheres, weighted)
    moves = []
    for i in range(len(detections)):
        for axis in range(2):
            d = [(k, j, np.array(c, np.float64)) for k, j, c in detections]
            d[i][2][axis] += 1.0
            moves.append(np.linalg.norm(triangulate(d, cameras, spheres, weighted) - P))
    return float(np.sqrt(np.mean(np.square(moves))))


def position_per_sphere_offset(detections, cameras, spheres) -> float:
    """How far the triangulated light moves per unit error of a sphere's centre (world units
    per world unit; rms over the spheres and the three axes, the centroids held): a sphere's
    normal turns by the error over its radius and its reflected rays by twice that, so the
    spheres' positions must be known far better than the light is wanted."""
    P = triangulate(detections, cameras, spheres, weighted=True)
    eps = 1e-4 * float(np.mean([s["radius"] for s in spheres]))
    moves = []
    for j in range(len(spheres)):
        for axis in range(3):
            moved = [dict(s, center=list(map(float, s["center"]))) for s in spheres]
            moved[j]["center"][axis] += eps
            Q = triangulate(detections, cameras, moved, weighted=True)
            moves.append(np.linalg.norm(Q - P) / eps)
    return float(np.sqrt(np.mean(np.square(moves))))


def median_polish(f: np.ndarray, sweeps: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tukey's median polish of a table f (R, C): f = row (R,) + col (C,) + residual (R, C),
    each row's and column's residuals of median zero. Robust to a few outlying cells (a
    highlight cut by the sphere's silhouette), unlike the means' fit; NaN cells (a highlight
    not found) are left out and stay NaN."""
    res = np.array(f, np.float64)
    row, col = np.zeros(res.shape[0]), np.zeros(res.shape[1])
    for _ in range(sweeps):
        m = np.nan_to_num(np.nanmedian(res, 1))
        row += m
        res -= m[:, None]
        m = np.nan_to_num(np.nanmedian(res, 0))
        col += m
        res -= m[None, :]
    return row, col, res


def static_part(images_per_light) -> list:
    """Per camera, the per-pixel minimum over the lights' images (H, W[, 3]): what does not move
    with the light (a window's or a lamp's reflection in the spheres, a hot pixel), None for a
    single light. Only a pixel inside every light's highlight would lose some of it."""
    if len(images_per_light) < 2:
        return [None] * len(images_per_light[0])
    out = []
    for k in range(len(images_per_light[0])):  # one running minimum: no stack of K photos
        m = np.array(images_per_light[0][k], np.float32)
        for g in images_per_light[1:]:
            np.minimum(m, np.asarray(g[k], np.float32), out=m)
        out.append(m)
    return out


def calibrate_lights(
    images_per_light, cameras, spheres, intensities: bool = True, remove_static: bool = True
) -> dict:
    """Positions and relative intensities of K point lights from mirror-sphere images.

    images_per_light: K lists, each one (H, W[, 3]) linear image per camera (`cameras`: drlab
    `Camera`s or `PinholeCamera`s). With `remove_static` and K >= 2, each image less its
    camera's `static_part` is searched, so that a bright window reflected in a sphere is not
    taken for a light. Per light, every (camera, sphere) highlight is searched (the other
    spheres masked where they are in front) and the light triangulated from those found (at
    least two) with each ray weighted by its pixel sensitivity (`triangulate`).
    Intensities (when asked, K >= 2): per (camera, sphere) pair, the light's `highlight_flux`
    x `reflection_gain` is proportional to its intensity with a factor of the pair's own (the
    camera's exposure, the sphere's reflectance), so the table of their logarithms (lights x
    pairs) is split into a light's and a pair's term by `median_polish`; the intensities are
    the exponentials of the lights' terms, of geometric mean 1. "intensity_per_pair" is each
    pair's own estimate of the light (its term plus that pair's residual; null where missing).

    Returns {"positions" (K, 3), "intensities" (K,) or None, "per_light": [{"detections"
    [[camera, sphere, col, row]], "missing" [[camera, sphere]], "peaks" (each detection's
    largest value in the input image, any channel: a clipped highlight reaches the clip level),
    "ray_residual_max" (world
    units), "ray_residual_px_max" (the same in pixels of centroid error, `ray_sensitivity`),
    "position_per_px", "position_per_sphere_offset", "intensity_per_pair" (or None)}]}.
    Raises `MissingHighlight` (its `light` set) when fewer than two highlights of a light are
    found, ValueError when its rays are parallel."""
    statics = static_part(images_per_light) if remove_static else [None] * len(cameras)
    pairs = [(k, j) for k in range(len(cameras)) for j in range(len(spheres))]
    positions, dets, missing, fluxes, peaks = [], [], [], [], []
    for li, raw in enumerate(images_per_light):
        _check_inputs(raw, cameras, spheres)
        images = [
            np.asarray(im, np.float32) - (0 if st is None else st) for im, st in zip(raw, statics)
        ]
        found = {}  # (camera, sphere) -> (centroid, flux)
        for k, j in pairs:
            others = [s for i, s in enumerate(spheres) if i != j]
            blob = highlight_blob(images[k], cameras[k], spheres[j], occluders=others)
            if blob is not None:
                found[k, j] = (
                    blob_centroid(images[k], blob),
                    highlight_flux(images[k], cameras[k], spheres[j], occluders=others, blob=blob)
                    if intensities
                    else np.nan,
                    float(np.asarray(raw[k])[blob].max()),  # as captured: clipped or not
                )
        det = [(k, j, c) for (k, j), (c, _, _) in found.items()]
        miss = [p for p in pairs if p not in found]
        if len(det) < 2:
            exc = MissingHighlight(*miss[0])
            exc.light = li
            raise exc
        try:
            P = triangulate(det, cameras, spheres, weighted=True)
        except np.linalg.LinAlgError:
            raise ValueError(
                f"light {li}: its reflected rays are parallel (the same camera or sphere twice?)"
            ) from None
        row = []
        for k, j in pairs:
            c, f, _ = found.get((k, j), (None, np.nan, None))
            ok = np.isfinite(f) and f > 0  # no ratio from a pair not found or not brighter
            row.append(f * reflection_gain(cameras[k], spheres[j], c, P) if ok else np.nan)
        positions.append(P)
        dets.append(det)
        peaks.append([pk for _, _, pk in found.values()])
        missing.append(miss)
        fluxes.append(row)
    rel = None
    if intensities:
        f = np.log(np.asarray(fluxes, np.float64))  # (lights, pairs), NaN where missing
        if len(positions) >= 2 and np.isfinite(f).all(0).any():
            light, _, resid = median_polish(f)
            light -= light.mean()
            rel = np.exp(light)
            per_pair = np.exp(light[:, None] + resid)
        else:  # one light, or no pair that sees every light: no ratio to take
            rel = np.ones(len(positions))
            per_pair = np.where(np.isfinite(f), 1.0, np.nan)
    per_light = []
    for li, (P, det) in enumerate(zip(positions, dets)):
        resid_w = ray_residuals(det, cameras, spheres, P)
        resid_px = [
            d / ray_sensitivity(cameras[k], spheres[j], c, P) for d, (k, j, c) in zip(resid_w, det)
        ]
        per_light.append(
            {
                "detections": [[int(k), int(j), float(c[0]), float(c[1])] for k, j, c in det],
                "missing": [[int(k), int(j)] for k, j in missing[li]],
                "peaks": peaks[li],
                "ray_residual_max": float(resid_w.max()),
                "ray_residual_px_max": float(max(resid_px)),
                "position_per_px": position_per_pixel(det, cameras, spheres, weighted=True),
                "position_per_sphere_offset": position_per_sphere_offset(det, cameras, spheres),
                "intensity_per_pair": None
                if rel is None
                else [None if not np.isfinite(v) else float(v) for v in per_pair[li]],
            }
        )
    return {"positions": np.asarray(positions), "intensities": rel, "per_light": per_light}
