"""``drlab wrinkles lights IMAGE [IMAGE ...] --rig RIG.json --out DIR [--intensity S]
[--equal-intensities] [--refine-spheres] [--overwrite]``: the point lights of a skin-patch
capture from photos of mirror spheres (seed "Stylize My Wrinkles", section A), written as the
LIGHTS.json that ``drlab fit wrinkles --lights`` reads.

RIG.json describes the calibrated set-up, in the patch frame of ``drlab fit wrinkles`` (the
patch in the plane z = 0, the lights at z > 0) and in any one length unit::

    {"cameras": [CAMERA, ...], "spheres": [{"center": [x, y, z], "radius": r}, ...]}

A CAMERA is either OpenCV's calibration, ``{"name", "K": 3x3, "R": 3x3, "t": [3], "width",
"height"}`` (x_cam = R x_world + t; undistorted images), or drlab's (``drlab render``'s
manifest views: ``{"name", "to_world": 4x4, "fov_deg", "fov_axis", "width", "height"}``).
At least two (camera, sphere) reflections are needed; the seed's rig has two witness cameras
and two spheres, each camera seeing both.

IMAGEs: linear EXR or PNG (sRGB or its gAMA), as ``drlab fit wrinkles`` reads them, one per
camera per light, grouped by light: light 0 seen by camera 0, 1, ..., then light 1, ... (so
their number is a multiple of the cameras'); each the size of its camera. Each light is the
point closest to the reflected rays of its highlights (one per camera and sphere; at least
two found, a missing one warns). With two lights or more, what does not move between a
camera's photos (a window's reflection, a hot pixel) is removed before the highlights are
searched, so take every light's photos with the same cameras, exposures and room.

Intensities: photos fix the lights' intensity ratios, not their W/sr. A light's highlight
carries (to the camera) its intensity times a factor of the mirror's geometry (Coddington's
astigmatic image of a point in a convex mirror: `lightcal.reflection_gain`) and of the pair's
exposure and reflectance, which cancel between lights seen by the same camera in the same
sphere. The intensities written have a geometric mean of ``--intensity`` (default 1); the
spheres are taken to reflect the same fraction at every angle (a chrome ball does not
exactly: its reflectance grows towards grazing angles). A clipped highlight carries no ratio:
a PNG whose highlight reaches the top code value is refused unless ``--equal-intensities``
(every light then gets ``--intensity``), and EXR values must not be clipped by the camera.

Writes into DIR (new or empty; ``--overwrite`` replaces an earlier calibration there):
  LIGHTS.json       ``[{"position": [x, y, z], "intensity": s}, ...]``, one per light;
  calibration.json  per light: the highlight centroids (camera, sphere, col, row), the largest
                    distance of the light from a reflected ray, how far the light moves per
                    pixel of centroid error and per unit of a sphere's centre error, each
                    (camera, sphere) pair's intensity estimate; with --refine-spheres, each
                    sphere's given and fitted centre.

The spheres' centres matter most: a centre 1 % of its radius off moves the light ~0.5-2 % of its
distance, and the highlights cannot reveal it. ``--refine-spheres`` refits each centre (the
radius kept) to the sphere's outline in the photos (`runs/wrinkles/sphere_fit.py`), where the
rim is darker than the background behind it, as a real mirror's is; where no consistent
outline is found, RIG.json's centre is kept, with a warning.
Bad input (a missing or unreadable file, a wrong key, an image of another size, a camera
inside a sphere or not seeing it, a highlight not found, a light estimated at z <= 0) exits
with code 2 and one line naming the file, writing nothing.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from drlab.framework.atomic import check_output_dir, staged_output
from drlab.framework.errors import DrlabInputError

MAX_RIG_BYTES = 1 << 20
OUTPUTS = ("LIGHTS.json", "calibration.json")
#: a reflected ray that misses the light by more than this many pixels of highlight position
#: (`lightcal.ray_sensitivity`): a warning (traced photos of a consistent rig: up to ~1.5 px)
RAY_MISS_WARN_PX = 3.0
#: a light's (camera, sphere) intensity estimates off its own by more than this median factor:
#: a warning (traced photos: one grazing pair of six off by 2x, the median 1.02)
PAIR_SPREAD_WARN = 1.15
CLIPPED = 1.0 - 1e-6  # a PNG value at its top code decodes to 1.0 (sRGB and power laws alike)


def read_rig(path) -> tuple[list, list]:
    """(cameras, spheres) of RIG.json (module docstring); one-line errors naming the key."""

    p = Path(path)
    if p.is_dir() or not p.is_file():
        raise DrlabInputError(f"--rig {p}: {'is a directory' if p.is_dir() else 'no such file'}")
    if p.stat().st_size > MAX_RIG_BYTES:
        raise DrlabInputError(f"--rig {p}: larger than {MAX_RIG_BYTES} bytes")
    try:
        doc = json.loads(p.read_text(encoding="utf-8-sig"), object_pairs_hook=_no_duplicates)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DrlabInputError(f"--rig {p}: invalid JSON ({str(exc).splitlines()[0]})") from None
    except _DuplicateKey as exc:
        raise DrlabInputError(f"--rig {p}: key {exc.args[0]!r} given twice") from None
    if not isinstance(doc, dict):
        raise DrlabInputError(f"--rig {p}: expected an object with 'cameras' and 'spheres'")
    extra = sorted(set(doc) - {"cameras", "spheres"})
    if extra:
        raise DrlabInputError(f"--rig {p}: unknown key {extra[0]!r} (only cameras, spheres)")
    for key in ("cameras", "spheres"):
        if not isinstance(doc.get(key), list) or not doc[key]:
            raise DrlabInputError(f"--rig {p}: '{key}' must be a non-empty list")
    cameras = [_camera(p, k, d) for k, d in enumerate(doc["cameras"])]
    spheres = [_sphere(p, j, d) for j, d in enumerate(doc["spheres"])]
    _check_distinct(p, cameras, spheres)
    if len(cameras) * len(spheres) < 2:
        raise DrlabInputError(
            f"--rig {p}: {len(cameras)} camera(s) x {len(spheres)} sphere(s); a light needs at "
            "least two reflections"
        )
    _check_visibility(p, cameras, spheres)
    return cameras, spheres


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs):
    keys = [k for k, _ in pairs]
    for k in keys:
        if keys.count(k) > 1:
            raise _DuplicateKey(k)
    return dict(pairs)


#: the keys of a rig's camera: OpenCV's calibration, or drlab's (perspective) view
OPENCV_KEYS = {"name", "K", "R", "t", "width", "height"}
DRLAB_KEYS = {"name", "to_world", "fov_deg", "fov_axis", "width", "height", "projection"}
MAX_COORD = 1e6  # world units: as far as LIGHTS.json's lights may be
MAX_PIXELS = 2e8  # per image: a 24-megapixel photo is 2.4e7


def _camera(p: Path, k: int, d):
    from drlab.framework.render.cameras import camera_from_dict, is_rigid

    if not isinstance(d, dict):
        raise DrlabInputError(f"--rig {p}: camera {k} must be an object")
    if not isinstance(d.get("name", ""), str):
        raise DrlabInputError(f"--rig {p}: camera {k}: name must be a string")
    keys = OPENCV_KEYS if "K" in d else DRLAB_KEYS
    extra = sorted(set(d) - keys, key=str)
    if extra:
        what = "K, R, t" if "K" in d else "to_world, fov_deg, fov_axis"
        raise DrlabInputError(
            f"--rig {p}: camera {k}: unknown key {extra[0]!r} (a camera has name, {what}, "
            "width, height)"
        )
    try:
        cam = camera_from_dict(d)
    except (ValueError, TypeError) as exc:
        raise DrlabInputError(f"--rig {p}: camera {k}: {exc}") from None
    if getattr(cam, "is_orthographic", False):
        raise DrlabInputError(f"--rig {p}: camera {k}: witness cameras must be perspective")
    if "to_world" in d and not is_rigid(cam.to_world):
        raise DrlabInputError(
            f"--rig {p}: camera {k}: to_world must be a rotation and a translation (no scale, "
            "shear or mirror; last row 0, 0, 0, 1)"
        )
    if cam.width * cam.height > MAX_PIXELS:
        raise DrlabInputError(
            f"--rig {p}: camera {k}: {cam.width}x{cam.height} is more than {MAX_PIXELS:.0e} pixels"
        )
    if np.abs(cam.origin).max() > MAX_COORD:
        raise DrlabInputError(
            f"--rig {p}: camera {k}: its centre lies farther than {MAX_COORD:g} world units"
        )
    return cam


def _check_distinct(p: Path, cameras, spheres) -> None:
    """No camera listed twice (the same centre and axis), no two spheres that overlap."""
    for a in range(len(cameras)):
        for b in range(a):
            if np.allclose(cameras[a].origin, cameras[b].origin, rtol=0, atol=1e-9) and np.allclose(
                cameras[a].axis, cameras[b].axis, atol=1e-9
            ):
                raise DrlabInputError(f"--rig {p}: camera {a} is camera {b} again")
    for a in range(len(spheres)):
        for b in range(a):
            gap = np.linalg.norm(np.subtract(spheres[a]["center"], spheres[b]["center"]))
            if gap < spheres[a]["radius"] + spheres[b]["radius"]:
                raise DrlabInputError(f"--rig {p}: spheres {b} and {a} overlap")


def _sphere(p: Path, j: int, d) -> dict:
    if not isinstance(d, dict) or set(d) != {"center", "radius"}:
        raise DrlabInputError(f'--rig {p}: sphere {j} must be {{"center": [x, y, z], "radius": r}}')
    c, r = d["center"], d["radius"]
    if (
        not isinstance(c, list)
        or len(c) != 3
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in [*c, r])
        or not all(math.isfinite(v) and abs(v) <= MAX_COORD for v in [*c, r])
        or r <= 0
    ):
        raise DrlabInputError(
            f"--rig {p}: sphere {j}: center must be 3 finite numbers and radius a number > 0, "
            f"all within {MAX_COORD:g} world units"
        )
    return {"center": [float(v) for v in c], "radius": float(r)}


def _check_visibility(p: Path, cameras, spheres) -> None:
    """Each camera outside each sphere and seeing some of it."""
    from drlab.runs.wrinkles.lightcal import sphere_mask

    for k, cam in enumerate(cameras):
        for j, s in enumerate(spheres):
            if np.linalg.norm(cam.origin - np.asarray(s["center"])) <= s["radius"]:
                raise DrlabInputError(f"--rig {p}: camera {k} is inside sphere {j}")
            ahead = float(np.dot(np.asarray(s["center"]) - cam.origin, cam.axis))
            if ahead <= 0 or not sphere_mask(cam, s).any():
                raise DrlabInputError(
                    f"--rig {p}: sphere {j} is not in the image of camera {k} (check the rig's "
                    "frame and the camera's R, t or to_world)"
                )


def parse(argv: Sequence[str]):
    from drlab.framework.cli.args import ArgumentParser, float_range

    p = ArgumentParser(
        prog="drlab wrinkles lights",
        description="Point lights (positions, intensity ratios) from photos of mirror spheres, "
        "written as the LIGHTS.json of `drlab fit wrinkles`.",
    )
    p.add_argument(
        "images",
        nargs="+",
        help="linear .exr or sRGB .png, one per camera per light, grouped by light",
    )
    p.add_argument("--rig", required=True, help='JSON {"cameras": [...], "spheres": [...]}')
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument(
        "--intensity",
        type=float_range(1e-30, 1e30),
        default=1.0,
        help="geometric mean of the intensities written (W/sr, if you know it)",
    )
    p.add_argument(
        "--equal-intensities",
        action="store_true",
        help="give every light --intensity instead of estimating the ratios",
    )
    p.add_argument(
        "--refine-spheres",
        action="store_true",
        help="refit each sphere's centre to its outline in the photos first (sphere_fit.py)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace an earlier calibration in --out"
    )
    a = p.parse_args(list(argv))
    if not a.out.strip():
        raise DrlabInputError("--out: give a folder")
    out = Path(a.out)
    if check_output_dir(out, "--out", a.overwrite, "add --overwrite to replace it"):
        if not (out / "LIGHTS.json").is_file():
            raise DrlabInputError(
                f"--out {out}: --overwrite replaces a calibration, and LIGHTS.json is missing"
            )
        for name in OUTPUTS:
            if (out / name).exists() and not (out / name).is_file():
                raise DrlabInputError(f"--out {out}: {name} there is not a file")
    return a, out


def group_images(paths: Sequence[str], cameras) -> list:
    """[[image per camera] per light] of linear (H, W, 3) float32 images; one-line errors."""
    from drlab.runs.wrinkles.cli import read_capture

    n = len(cameras)
    if len(paths) % n:
        raise DrlabInputError(
            f"{len(paths)} image(s) for {n} camera(s): give one image per camera per light, "
            "grouped by light"
        )
    images = []
    for i, path in enumerate(paths):
        cam = cameras[i % n]
        a = read_capture(path)
        if a.shape[:2] != (cam.height, cam.width):
            raise DrlabInputError(
                f"{path}: image is {a.shape[1]}x{a.shape[0]}, camera {i % n} ({cam.name}) is "
                f"{cam.width}x{cam.height}"
            )
        if not np.isfinite(a).all():
            raise DrlabInputError(f"{path}: image has non-finite values")
        images.append(a)
    return [images[i : i + n] for i in range(0, len(images), n)]


def check_unclipped(paths, cameras, per_light) -> None:
    """PNG highlights that reach the top code value carry no intensity ratio: refused. The
    highlights are those `lightcal.calibrate_lights` found (its per-light "peaks")."""
    n = len(cameras)
    for li, info in enumerate(per_light):
        for (k, j, _, _), peak in zip(info["detections"], info["peaks"]):
            path = paths[li * n + k]
            if Path(path).suffix.lower() == ".png" and peak >= CLIPPED:
                raise DrlabInputError(
                    f"{path}: the highlight on sphere {j} is clipped (the PNG's top value); "
                    "intensity ratios need unclipped linear images (EXR), or pass "
                    "--equal-intensities"
                )


def refine_spheres(groups, cameras, spheres, rig_path) -> tuple[list, list]:
    """(spheres, report): each sphere's centre refitted to its outlines in the per-camera median
    of the photos (the highlights move between lights, the outline does not); a fit that is not
    trusted (`SphereFit.ok`) keeps RIG.json's centre and warns."""
    from drlab.runs.wrinkles.sphere_fit import fit_sphere

    med = [np.median(np.stack([g[k] for g in groups]), 0) for k in range(len(cameras))]
    out, report = [], []
    for j, s in enumerate(spheres):
        f = fit_sphere(med, cameras, s)
        if not f.ok:
            warnings.warn(
                f"--refine-spheres: sphere {j}'s outline was not found consistently (rms "
                f"{f.rms_px:.2g} px, {f.kept:.0%} of it kept, moved {f.moved:.3g}, its own "
                f"radius {f.radius_ratio:.4g}x the given one); kept {rig_path}'s centre",
                stacklevel=2,
            )
        out.append(dict(s, center=[float(v) for v in f.center]) if f.ok else s)
        report.append(
            {
                "given": s["center"],
                "fitted": [float(v) for v in f.center],
                "moved": f.moved,
                "rms_px": f.rms_px,
                "kept": f.kept,
                "radius_ratio": f.radius_ratio,
                "used": f.ok,
            }
        )
    return out, report


#: a light that one pixel of highlight error moves by more than this fraction of its distance
#: from the spheres: a warning (far or low lights, small spheres; `position_per_px`)
POORLY_PLACED = 0.02


def calibrate(paths, groups, cameras, spheres, intensity: float, equal: bool, rig) -> dict:
    """`lightcal.calibrate_lights` with the CLI's checks: errors name the image or the rig,
    lights at z <= 0 are refused; highlights not found, lights the rig places poorly, rays that
    miss the light and pair estimates that disagree warn."""
    from drlab.runs.wrinkles.lightcal import MissingHighlight, calibrate_lights

    n = len(cameras)
    try:
        with np.errstate(all="ignore"):  # a degenerate rig is refused below, in one line
            res = calibrate_lights(groups, cameras, spheres, intensities=not equal)
    except MissingHighlight as exc:
        raise DrlabInputError(
            f"{paths[exc.light * n + exc.camera]}: no highlight of the light found on sphere "
            f"{exc.sphere}, and fewer than two in all of light {exc.light}'s images (a spot 4x "
            "brighter than the sphere's 90th percentile, away from its rim)"
        ) from None
    except ValueError as exc:
        raise DrlabInputError(f"--rig {rig}: {exc}") from None
    if not equal:
        check_unclipped(paths, cameras, res["per_light"])
    pos = res["positions"]
    for li, (P, info) in enumerate(zip(pos, res["per_light"])):
        names = ", ".join(Path(q).name for q in paths[li * n : (li + 1) * n])
        dist = float(np.mean([np.linalg.norm(P - s["center"]) for s in spheres]))
        poor = info["position_per_px"] > POORLY_PLACED * dist
        if not (P[2] > 0 and np.isfinite(P).all() and np.abs(P).max() <= MAX_COORD):
            raise DrlabInputError(
                f"{names}: light {li} estimated at ({P[0]:.4g}, {P[1]:.4g}, {P[2]:.4g}): "
                + (
                    "its reflected rays are nearly parallel (a light far away for this rig)"
                    if poor
                    else "RIG.json must be in the patch frame (patch in z = 0, lights at z > 0)"
                )
            )
        for k, j in info["missing"]:
            warnings.warn(
                f"{paths[li * n + k]}: no highlight found on sphere {j}; light {li} is placed "
                f"by its {len(info['detections'])} other reflections",
                stacklevel=2,
            )
        if poor:
            warnings.warn(
                f"light {li} ({names}): one pixel of highlight error moves it by "
                f"{info['position_per_px']:.3g} world units ({info['position_per_px'] / dist:.1%} "
                "of its distance): spheres farther apart, larger or seen larger would place it "
                "better",
                stacklevel=2,
            )
        if info["ray_residual_px_max"] > RAY_MISS_WARN_PX:
            warnings.warn(
                f"light {li} ({names}): a reflected ray misses the light by "
                f"{info['ray_residual_max']:.3g} world units, {info['ray_residual_px_max']:.1f} "
                "px of highlight position: check the spheres' centres and radii and the "
                "cameras' calibration",
                stacklevel=2,
            )
        pair = [v for v in info["intensity_per_pair"] or [] if v is not None]
        if pair and res["intensities"] is not None:
            dev = np.abs(np.log(pair) - np.log(res["intensities"][li]))
            spread = float(np.exp(np.median(dev)))
            if spread > PAIR_SPREAD_WARN:
                warnings.warn(
                    f"light {li} ({names}): its (camera, sphere) intensity estimates differ from "
                    f"the light's by a median factor of {spread:.2f} (highlights partly hidden "
                    "or clipped?)",
                    stacklevel=2,
                )
    scale = np.ones(len(pos)) if res["intensities"] is None else res["intensities"]
    lights = [
        {"position": [float(v) for v in P], "intensity": float(intensity * s)}
        for P, s in zip(pos, scale)
    ]
    return {
        "lights": lights,
        "calibration": {
            "images_per_light": [paths[i : i + n] for i in range(0, len(paths), n)],
            "intensities": "equal" if equal else "ratios from the highlights",
            "intensity_geometric_mean": float(intensity),
            "cameras": [c.as_dict() for c in cameras],
            "spheres": spheres,
            "lights": [{**lt, **info} for lt, info in zip(lights, res["per_light"])],
        },
    }


def write_outputs(out: Path, result: dict) -> None:
    """LIGHTS.json and calibration.json into a folder beside `out`, then moved into place."""
    from drlab.runs.wrinkles.cli import json_text

    with staged_output(out) as tmp:
        (tmp / "LIGHTS.json").write_text(json_text(result["lights"]) + "\n")
        (tmp / "calibration.json").write_text(json_text(result["calibration"]) + "\n")


def cmd_lights(argv: Sequence[str]) -> int:
    """Entry of `drlab wrinkles lights` (module docstring)."""
    a, out = parse(argv)
    cameras, spheres = read_rig(a.rig)
    groups = group_images(a.images, cameras)
    fits = None
    if a.refine_spheres:
        spheres, fits = refine_spheres(groups, cameras, spheres, a.rig)
    result = calibrate(a.images, groups, cameras, spheres, a.intensity, a.equal_intensities, a.rig)
    result["calibration"]["sphere_fits"] = fits
    write_outputs(out, result)
    for k, lt in enumerate(result["lights"]):
        x, y, z = lt["position"]
        print(
            f"drlab wrinkles lights: light {k} at ({x:.4g}, {y:.4g}, {z:.4g}), "
            f"intensity {lt['intensity']:.4g}",
            file=sys.stdout,
        )
    print(f"drlab wrinkles lights: {len(result['lights'])} light(s) -> {out / 'LIGHTS.json'}")
    return 0


def cmd_wrinkles(argv: Sequence[str]) -> int:
    """``drlab wrinkles lights ...`` (module docstring)."""
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        if not argv:  # bad input: its one line on stderr too (the usage above is for reading)
            print("drlab wrinkles: missing ACTION (actions: lights)", file=sys.stderr)
        return 0 if argv else 2
    if argv[0] != "lights":
        raise DrlabInputError(f"unknown action {argv[0]!r} (actions: lights)")
    if len(argv) > 1 and argv[1] in ("-h", "--help"):
        print(__doc__)
        return 0
    return cmd_lights(argv[1:])
