"""``drlab fit wrinkles IMAGE [IMAGE ...] --lights LIGHTS.json [--side S] [--method NAME]
[--budget N] --out DIR [--overwrite] [--config FILE.yaml] [KEY=VALUE ...]``: fit the 11
micro-geometry parameters, the depth scale and the albedo to photographs of a flat skin patch.
KEY=VALUE are `drlab run wrinkles` config keys (`quick=true`: the tiny build and 64 px fits,
for tests).

Inputs: one image per point light, of a flat skin patch seen straight from above: linear EXR
(R, G, B or Y, half or float, plain or one layer's) or PNG (sRGB, or the power law its gAMA
chunk names), square, 64 to 4096 px, all the same size, opaque (an alpha channel must be 1
everywhere), in the patch frame of `scenes/skin_patch.py` (patch centred at the origin in
z = 0, side S world units in [1e-6, 1e6] (default 0.6), orthographic camera on +z, row 0 at
+y). Values in any linear unit (the fit is exposure-free; noise below zero down to -0.1 x an
image's mean is kept). LIGHTS.json lists the point lights in that frame, one per image in the
same order: ``[{"position": [x, y, z], "intensity": s}, ...]`` (JSON numbers; z > 0, at most
1e6 world units away; intensity > 0 in W/sr, the patch scene's unit; no other keys). The fit
runs in the frame of the build (side 0.6): a capture in millimetres is the same fit.

The images are resampled to the fit size (`size`, 128 px) and fitted by the chosen method
(default regressor_generator_fit) with the build of `drlab run wrinkles` (cached; built on first
use). Writes, into DIR:
  params.json        the 11 named parameters, the depth scale (world units per simulator depth
                     unit) and multiplier, the albedo (linear and sRGB), the method;
  displacement.exr   the fitted height (world units along +z, the input's size);
  rerender_K.exr/.png the fitted patch re-rendered under light K (linear, the capture's units,
                     the input's size; the PNG as the input PNGs, or EXR captures' 99.9th
                     percentile at white: summary.json's preview_exposure);
  summary.json       texture loss (on the simulation realisation that was fitted and written;
                     texture_loss_heldout: the same parameters on 3 fresh realisations, what a
                     preset drawn with another seed gives), shading MSE, evaluations, seconds
                     (fit; build apart).
DIR must be new or empty; `--overwrite` replaces an earlier fit there (DIR holds its
params.json; the earlier fit's rerender files are removed with it, other files are kept).
Everything is written to a temporary folder beside DIR and moved into place at the end. Bad
input (a missing or unreadable image, sizes that differ, an image without contrast, a bad or
mismatched lights file, an unknown method) exits with code 2 and one line, writing nothing.
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.atomic import check_output_dir, staged_output
from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles import selfcheck

FIT_METHODS = (
    "regressor_generator_fit",
    "generator_fit",
    "regressor",
    "pso",
    "nearest_neighbour",
    "database_pso",
    "cmaes",
)
MIN_SIZE = 64
MAX_SIZE = 4096  # the simulator's largest map (`microgeometry.simulate`)
MAX_BUDGET = 1_000_000  # evaluations (about a day at the default size)
MIN_BUDGET = 3  # the depth search's own evaluations: a budget of 1 or 2 spent 3
SIDE_RANGE = (1e-6, 1e6)  # world units: float32 renders of the patch stay exact enough


# ------------------------------------------------------------------------------------ inputs
OPAQUE = 1.0 - 1e-3  # alpha below this anywhere: the patch does not fill the image


def read_capture(path) -> np.ndarray:
    """A capture image as linear float32 (H, W, 3): EXR as stored (R, G, B, or Y replicated;
    one layer's R, G, B such as ``diffuse.R``), PNG decoded from sRGB, or by its gAMA chunk's
    power law where it names another gamma (8 or 16 bit; palette expanded, grey replicated).
    An alpha channel must be opaque everywhere. One-line error on failure."""
    p = Path(path)
    if p.is_dir():
        raise DrlabInputError(f"{p}: is a directory, not an image")
    if not p.is_file():
        raise DrlabInputError(f"{p}: no such file")
    suffix = p.suffix.lower()
    from drlab.framework.imaging.files import quiet_exr_read

    try:
        if suffix == ".exr":  # (OpenEXR's own lines would come on top of ours)
            a, alpha = quiet_exr_read(p, _read_exr_capture, p)
        elif suffix == ".png":
            a, alpha = _read_png_capture(p)
        else:
            raise DrlabInputError(f"{p}: unsupported image type {p.suffix!r} (use .exr or .png)")
    except DrlabInputError:
        raise
    except Exception as exc:
        raise DrlabInputError(f"{p}: cannot read image ({str(exc).splitlines()[0]})") from None
    if alpha is not None and float(np.min(alpha)) < OPAQUE:
        n = int(np.count_nonzero(alpha < OPAQUE))
        raise DrlabInputError(
            f"{p}: alpha below 1 at {n} pixel(s) (min {float(np.min(alpha)):.3g}); the patch "
            "must fill the whole image (save it without alpha)"
        )
    return a


def exr_capture_channels(names: Sequence[str]) -> tuple[list[str], Optional[str]]:
    """The colour channels of a capture among an EXR's channel names, and its alpha (or None):
    R, G, B (other channels such as Z ignored) or Y alone (grey), plain or in one layer
    ``LAYER.R`` ..., with A of the same layer. Raises DrlabInputError (without the file name)
    for anything else: X, Y, Z, luminance/chroma Y, RY, BY, several layers, unnamed sets."""
    names = list(names)
    layers: dict = {}
    for n in names:
        layer, _, base = n.rpartition(".")
        layers.setdefault(layer, {})[base] = n
    found = []
    for layer, chans in layers.items():
        for want in (("R", "G", "B"), ("Y",)):
            if set(want) <= set(chans) and (want != ("Y",) or set(chans) <= {"Y", "A"}):
                found.append((layer, [chans[c] for c in want], chans.get("A")))
                break
    plain = [f for f in found if f[0] == ""]
    if len(found) == 1 or plain:
        _, colour, alpha = (plain or found)[0]
        return colour, alpha
    if found:
        raise DrlabInputError(
            f"EXR has several colour layers ({', '.join(f[0] for f in found)}); "
            "save the capture's layer alone"
        )
    raise DrlabInputError(f"EXR channels {sorted(names)}: need R, G, B or Y (linear radiance)")


def _read_exr_capture(p: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(linear float32 (H, W, 3), alpha (H, W) or None) of an EXR capture; float or half
    channels only (UINT channels hold ids or counts, not radiance)."""
    import OpenEXR

    chans = OpenEXR.File(str(p), separate_channels=True).channels()
    try:
        colour, alpha = exr_capture_channels(list(chans))
    except DrlabInputError as exc:
        raise DrlabInputError(f"{p}: {exc}") from None

    def plane(name):
        px = np.asarray(chans[name].pixels)
        if px.dtype.kind != "f":
            raise DrlabInputError(f"{p}: EXR channel {name} is {px.dtype} (need float or half)")
        return (px if px.ndim == 2 else px[..., 0]).astype(np.float32)

    a = np.stack([plane(n) for n in colour], -1)
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, -1)
    return a, None if alpha is None else plane(alpha)


#: a PNG capture with more than this fraction of its colour values at the top code warns: a
#: clipped highlight is not the radiance (15 % at 255 moved the albedo's red by 4.5 % and the
#: wrinkles' orientation by 39 degrees, probe 50)
CLIPPED_WARN = 0.005


def _read_png_capture(p: Path) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(linear float32 (H, W, 3), alpha (H, W) or None) of a PNG capture (`_read_png`)."""
    x, gamma = _read_png(p)
    planes = x.shape[-1]
    alpha = x[..., -1] if planes in (2, 4) else None
    x = np.repeat(x[..., :1], 3, -1) if planes <= 2 else x[..., :3]
    clipped = float((x >= 1.0).mean())
    if clipped > CLIPPED_WARN:
        warnings.warn(
            f"{p}: {100 * clipped:.1f} % of its values are at the PNG's top code (clipped "
            "highlights, not radiance): they bias the albedo and the relief; expose lower or "
            "use a linear EXR",
            stacklevel=2,
        )
    return png_to_linear(np.clip(x, 0, 1), gamma).astype(np.float32), alpha


def png_to_linear(x: np.ndarray, gamma: Optional[float]) -> np.ndarray:
    """Encoded PNG values in [0, 1] -> linear: the sRGB curve, unless the file's gAMA chunk
    names a gamma other than sRGB's 1/2.2 (1.0: linear data; else value ** (1 / gamma))."""
    from drlab.framework.imaging.srgb import srgb_to_linear

    if gamma is None or abs(gamma - 1 / 2.2) < 0.02:
        return srgb_to_linear(x)
    return np.power(x, 1.0 / gamma)


def _read_png(p: Path) -> tuple[np.ndarray, Optional[float]]:
    """A PNG's pixels as float64 (H, W, planes) in [0, 1], at the file's own bit depth (1-16;
    palette expanded), and its gAMA (file gamma, e.g. 0.45455) or None. pypng, not Pillow:
    Pillow opens 16-bit RGB PNGs as 8-bit, keeping only the high byte (a capture's shading
    would be quantised to 1/255)."""
    import png

    w, h, rows, info = png.Reader(filename=str(p)).asDirect()
    planes = int(info["planes"])
    x = np.vstack([np.asarray(r, dtype=np.float64) for r in rows]).reshape(h, w, planes)
    gamma = info.get("gamma")
    return x / float(2 ** int(info["bitdepth"]) - 1), None if gamma is None else float(gamma)


NEGATIVE_TOLERANCE = 0.1
"""Negative values down to -0.1 x an image's mean are kept (sensor noise around a subtracted
black level); below that the image is refused (not linear radiance)."""


def check_images(paths: Sequence, images: Sequence[np.ndarray]) -> int:
    """The common size; one-line errors for sizes, non-square or small images, non-finite
    values, values far below zero (`NEGATIVE_TOLERANCE`) and images without contrast. The
    statistics are float64 (a float32 variance of values near 1e-20 underflows to 0)."""
    size = None
    for p, a in zip(paths, images):
        h, w = a.shape[:2]
        if h != w:
            raise DrlabInputError(f"{p}: image is {w}x{h}; the patch images must be square")
        if h < MIN_SIZE:
            raise DrlabInputError(f"{p}: image is {w}x{h}; need at least {MIN_SIZE}x{MIN_SIZE}")
        if h > MAX_SIZE:  # the simulator's largest map: it failed after the whole fit
            raise DrlabInputError(
                f"{p}: image is {w}x{h}; at most {MAX_SIZE}x{MAX_SIZE} (resample it down)"
            )
        if size is None:
            size = h
        elif h != size:
            raise DrlabInputError(
                f"{p}: image is {w}x{h} but {paths[0]} is {size}x{size}; sizes must agree"
            )
        if not np.isfinite(a).all():
            raise DrlabInputError(f"{p}: image has non-finite values")
        g = np.asarray(a, np.float64).mean(-1)
        m, lo = float(g.mean()), float(np.min(a))
        if lo < -NEGATIVE_TOLERANCE * max(m, 0.0):
            raise DrlabInputError(
                f"{p}: image has values down to {lo:.3g}, below -{NEGATIVE_TOLERANCE:g} x its "
                f"mean {m:.3g} (expected linear radiance)"
            )
        if m <= 0 or float(g.std()) / m < 1e-3:
            raise DrlabInputError(
                f"{p}: image has no contrast (std/mean {float(g.std()) / max(m, 1e-300):.2g}); "
                "nothing to fit"
            )
    return int(size)


LIGHT_KEYS = ("position", "intensity")
MAX_LIGHTS_BYTES = 1 << 20  # a lights file is a few hundred bytes a light
MAX_LIGHT_DISTANCE = 1e6  # world units; farther, float32 renders lose the light's direction


def read_lights(path, n_images: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions (K, 3), intensities (K,)) from LIGHTS.json (a list, or {"lights": list});
    one-line errors naming the light and the key."""
    p = Path(path)
    data = _load_lights_json(p)
    if isinstance(data, dict) and "lights" in data:
        extra = sorted(set(data) - {"lights"})
        if extra:
            raise DrlabInputError(f"--lights {p}: unknown key {extra[0]!r} (only 'lights')")
        data = data["lights"]
    if not isinstance(data, list) or not data:
        raise DrlabInputError(f"--lights {p}: expected a list of {{position, intensity}} objects")
    if len(data) != n_images:
        raise DrlabInputError(
            f"--lights {p}: {len(data)} light(s) for {n_images} image(s); need one per image"
        )
    lights = [_light(p, k, d) for k, d in enumerate(data)]
    pos = np.asarray([xyz for xyz, _ in lights], np.float64)
    same = same_positions(pos)
    if same:
        import warnings

        warnings.warn(
            f"--lights {p}: lights {same[0]} and {same[1]} are at the same position: their "
            "images add no new light direction (a copy-paste slip in the file?)",
            stacklevel=2,
        )
    return pos, np.asarray([s for _, s in lights], np.float64)


def same_positions(positions: np.ndarray) -> Optional[tuple[int, int]]:
    """The first pair (i, j), i < j, of light positions (K, 3) that coincide (to 1e-9 of their
    distance from the patch centre), else None."""
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)  # (K, K)
    tol = 1e-9 * np.maximum(np.linalg.norm(positions, axis=-1).max(), 1e-300)
    i, j = np.nonzero(np.triu(d <= tol, k=1))
    return (int(i[0]), int(j[0])) if len(i) else None


def _load_lights_json(p: Path):
    """The parsed JSON of a lights file (UTF-8, a BOM allowed, at most `MAX_LIGHTS_BYTES`)."""
    if p.is_dir():
        raise DrlabInputError(f"--lights {p}: is a directory, not a JSON file")
    if not p.is_file():
        raise DrlabInputError(f"--lights {p}: no such file")
    size = p.stat().st_size
    if size > MAX_LIGHTS_BYTES:
        raise DrlabInputError(
            f"--lights {p}: file is {size} bytes; a lights file is at most {MAX_LIGHTS_BYTES}"
        )
    try:
        return json.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        why = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise DrlabInputError(f"--lights {p}: invalid JSON ({why.splitlines()[0]})") from None


def _number(p: Path, k: int, key: str, v) -> float:
    """A JSON number as a float; one-line errors for strings, booleans and the rest."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        what = "a boolean" if isinstance(v, bool) else f"{type(v).__name__} {v!r}"[:60]
        raise DrlabInputError(f"--lights {p}: light {k} {key} has {what} where a number goes")
    try:
        return float(v)
    except OverflowError:  # a JSON integer past float64
        raise DrlabInputError(f"--lights {p}: light {k} {key} {v} is out of range") from None


def _light(p: Path, k: int, d) -> tuple[list, float]:
    """(position [x, y, z], intensity) of light `k`, checked: only the keys `LIGHT_KEYS`,
    3 finite numbers with z > 0 within `MAX_LIGHT_DISTANCE`, a finite intensity > 0."""
    if not isinstance(d, dict) or any(key not in d for key in LIGHT_KEYS):
        raise DrlabInputError(f"--lights {p}: light {k} needs 'position' and 'intensity'")
    extra = sorted(set(d) - set(LIGHT_KEYS))
    if extra:
        raise DrlabInputError(
            f"--lights {p}: light {k} has unknown key {extra[0]!r} (only position, intensity)"
        )
    if not isinstance(d["position"], list) or len(d["position"]) != 3:
        raise DrlabInputError(f"--lights {p}: light {k} position must be 3 finite numbers")
    xyz = [_number(p, k, "position", v) for v in d["position"]]
    s = _number(p, k, "intensity", d["intensity"])
    if not all(math.isfinite(v) for v in xyz):
        raise DrlabInputError(f"--lights {p}: light {k} position must be 3 finite numbers")
    if xyz[2] <= 0:
        raise DrlabInputError(
            f"--lights {p}: light {k} is at z={xyz[2]:g}; must be above the patch (z > 0)"
        )
    dist = math.hypot(*xyz)
    if dist > MAX_LIGHT_DISTANCE:
        raise DrlabInputError(
            f"--lights {p}: light {k} is {dist:.3g} world units away; at most "
            f"{MAX_LIGHT_DISTANCE:g} (move it nearer, intensity scaled by distance squared)"
        )
    if not math.isfinite(s) or s <= 0:
        raise DrlabInputError(f"--lights {p}: light {k} intensity {s:g} must be > 0")
    return xyz, s


#: a config override on the command line, KEY=VALUE with a dotted KEY
OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*=")


def parse(argv: Sequence[str]):
    from drlab.framework.cli.args import ArgumentParser

    p = ArgumentParser(
        prog="drlab fit wrinkles",
        description="Fit skin micro-geometry parameters, depth scale and albedo to images of a "
        "flat skin patch under known point lights (one image per light).",
    )
    p.add_argument(
        "images", nargs="+", help="square images (.exr linear or .png sRGB), 64 to 4096 px"
    )
    p.add_argument(
        "--lights", required=True, help='JSON [{"position": [x,y,z], "intensity": s}, ...]'
    )
    p.add_argument("--side", type=float, default=0.6, help="patch side in world units")
    p.add_argument(
        "--method", default="regressor_generator_fit", help="one of " + ", ".join(FIT_METHODS)
    )
    p.add_argument(
        "--budget", type=int, default=None, help="evaluations (default: the config's budget)"
    )
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier fit in --out (its params.json, summary.json, displacement.exr, "
        "rerender_*)",
    )
    p.add_argument(
        "--config", action="append", default=[], help="extra YAML over runs/wrinkles/config.yaml"
    )
    args, rest = p.parse_known_args(list(argv))
    # KEY=VALUE overrides have a dotted key; "shots/a=1.exr" is a file name, missing or not
    images = [a for a in args.images if not OVERRIDE.match(a) or Path(a).exists()]
    overrides = [a for a in args.images if a not in images] + rest
    bad = [o for o in overrides if "=" not in o or o.startswith("-")]
    if bad:
        raise DrlabInputError(f"unexpected argument {bad[0]!r}")
    args.images = images
    if not images:
        raise DrlabInputError("give at least one image")
    if args.method not in FIT_METHODS:
        raise DrlabInputError(f"--method {args.method}: choose one of {', '.join(FIT_METHODS)}")
    if not math.isfinite(args.side) or not SIDE_RANGE[0] <= args.side <= SIDE_RANGE[1]:
        raise DrlabInputError(
            f"--side {args.side:g}: must be in [{SIDE_RANGE[0]:g}, {SIDE_RANGE[1]:g}] world units"
        )
    if args.budget is not None and not MIN_BUDGET <= args.budget <= MAX_BUDGET:
        raise DrlabInputError(
            f"--budget {args.budget}: must be in [{MIN_BUDGET}, {MAX_BUDGET}] (the depth "
            f"search alone takes {MIN_BUDGET} evaluations)"
        )
    out = Path(args.out)
    hint = "add --overwrite to replace an earlier fit there"
    if check_output_dir(out, "--out", args.overwrite, hint):
        if not (out / "params.json").is_file():
            raise DrlabInputError(
                f"--out {out}: --overwrite replaces a drlab fit, and params.json is missing"
            )
    return args, overrides, out


def load_config(config_files, overrides):
    """WrinklesConfig from runs/wrinkles/config.yaml < --config files < KEY=VALUE (validated)."""
    from omegaconf import OmegaConf

    from drlab.framework.lab.config import build_config
    from drlab.runs.wrinkles.experiment import WrinklesConfig, effective

    base = Path(__file__).with_name("config.yaml")
    cfg = build_config(WrinklesConfig, [base, *map(Path, config_files)], overrides)
    return effective(OmegaConf.to_object(cfg))


# ------------------------------------------------------------------------------------- fit
REF_SIDE = 0.6  # the fits run in the frame of the build: side 0.6 world units ...
REF_INTENSITY = 4.0  # ... and the brightest light at the patch scene's default intensity


def canonical_lights(lights, intensities, side: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The capture's lights in the fit's frame, where the patch side is `REF_SIDE` (a capture
    in millimetres or micrometres is the same fit): (positions (K, 3), intensities (K,), q).
    Lengths scale by c = REF_SIDE / side, intensities by c^2 (the same radiance) and then by
    q = REF_INTENSITY / max (so the renders stay in float32's range); a render under the
    fit's lights with albedo rho is the capture's radiance with albedo rho * q."""
    c = REF_SIDE / float(side)
    e = np.asarray(intensities, np.float64) * c * c
    q = REF_INTENSITY / float(np.max(e))
    return np.asarray(lights, np.float64) * c, e * q, q


def flat_means(lights, intensities, size: int) -> np.ndarray:
    """(K,) mean radiance of a flat white patch (`size` px, side `REF_SIDE`) under each of the
    fit's lights (K, 3) with its intensity (K,)."""
    from drlab.scenes.skin_patch import analytic_shading

    flat = np.zeros((size, size))
    return np.array(
        [
            float(analytic_shading(flat, l, REF_SIDE, intensity=float(e)).mean())
            for l, e in zip(lights, intensities)
        ]
    )


def target_scale(images, lights, intensities, albedo, size: int) -> float:
    """One factor for all images (capture units -> fit units): their mean radiance over that of
    the flat patch (albedo `albedo` (3,) linear) under the fit's `lights` (K, 3) and
    `intensities` (K,) at `size` px. The fit sees images / factor, whatever the capture's
    exposure or units (the losses clamp tiny means; float32 squares overflow past 1e19)."""
    flat = flat_means(lights, intensities, size)
    mean_in = np.mean([np.asarray(a, np.float64).mean() for a in images])
    return float(mean_in / (np.mean(flat) * float(np.mean(albedo))))


#: the most the images' brightness, each over a flat patch's under its own light, may differ:
#: a rough patch changes it by a few times at grazing light; 1e3 means exposures or the
#: lights file's intensities disagree (measured: one image 1e30 brighter fitted to an infinite loss)
EXPOSURE_SPREAD = 1e3


def brightness_spread(ratio: np.ndarray, names=None):
    """(spread, brightest image's name, darkest image's name) of `ratio` (K,), each image's
    brightness over what it should be; None for a non-finite or non-positive ratio (a dark or
    unlit image: the image checks say so). names: the images' files (else "image k")."""
    if not np.all(np.isfinite(ratio)) or ratio.min() <= 0:
        return None
    hi, lo = int(np.argmax(ratio)), int(np.argmin(ratio))
    name = (lambda k: str(names[k])) if names else (lambda k: f"image {k + 1}")  # noqa: E731
    return float(ratio[hi] / ratio[lo]), name(hi), name(lo)


def refuse_spread(ratio: np.ndarray, limit: float, names, against: str, allowed: str) -> None:
    """`DrlabInputError` naming the brightest and the darkest image when `ratio` (K,) spreads
    by more than `limit` (`brightness_spread`). against / allowed: the message's "brighter
    than X <against>" and "(at most ...x is <allowed>)"."""
    from drlab.framework.errors import DrlabInputError

    got = brightness_spread(ratio, names)
    if got is not None and got[0] > limit:
        spread, hi, lo = got
        raise DrlabInputError(
            f"{hi} is {spread:.3g}x brighter than {lo} {against} "
            f"(at most {limit:g}x is {allowed}): their exposures or the lights file's "
            "intensities disagree (one exposure for all images, or give each light's intensity)"
        )


def check_exposures(images, lights, intensities, names=None) -> None:
    """`DrlabInputError` when the images (K, each (H, W, 3)) disagree with their lights (K, 3)
    and intensities (K,) (the fit's frame, `canonical_lights`) by more than `EXPOSURE_SPREAD`:
    each image's mean radiance over that of a flat white patch under its own light should be
    about the albedo for all of them. names: the images' files, for the message."""
    means = np.array([np.asarray(a, np.float64).mean() for a in images])
    ratio = means / flat_means(lights, intensities, 16)
    refuse_spread(ratio, EXPOSURE_SPREAD, names, "for its light", "shading")


#: after the fit, each image's mean over its re-render's should be the same for all images (one
#: exposure). One image of 4 at 2x exposure passed the coarse check above and moved the albedo
#: from 0.573 to 0.724 (texture loss 0.46 -> 2.12). A consistent capture's spread is the fit's
#: residual: 1.003 / 1.03 with the light at 45 degrees (relief 0.006 / 0.02), 1.27 at 10 degrees,
#: 1.41 / 1.72 at 5 degrees (relief 0.02 / 0.04; cast shadows the fit's bump model lacks). So a
#: spread above GAIN_WARN warns, naming the images, and only one above GAIN_REFUSE, beyond what
#: shadows gave, is refused.
GAIN_WARN = 1.25
GAIN_REFUSE = 3.0


def check_rerender_gains(images, renders, names=None) -> np.ndarray:
    """Per-image gains (K,) = mean(image) / mean(its re-render) after the fit (images and
    renders (H, W, 3) each, the same lights); a warning naming the brightest and the darkest
    image when they differ by more than `GAIN_WARN`, `DrlabInputError` above `GAIN_REFUSE`
    (their exposures disagree)."""
    g = np.array(
        [
            np.asarray(a, np.float64).mean() / max(np.asarray(x, np.float64).mean(), 1e-300)
            for a, x in zip(images, renders)
        ]
    )
    refuse_spread(g, GAIN_REFUSE, names, "against the fitted surface", "shading and shadows")
    got = brightness_spread(g, names)
    if got is not None and got[0] > GAIN_WARN:
        import warnings

        spread, hi, lo = got
        warnings.warn(
            f"{hi} is {spread:.3g}x brighter than {lo} against the fitted "
            "surface: their exposures or the lights file's intensities may disagree (a 2x "
            "exposure biased the albedo by 26 %), or cast shadows at a grazing light the fit "
            "does not model (up to 1.7x measured); summary.json lists every image's gain",
            stacklevel=2,
        )
    return g


def fit_capture(
    images, lights, intensities, side, method, budget, cfg, log=print, names=None
) -> dict:
    """Fit and re-render; returns {"params", "height", "rerenders", "summary"} (in memory);
    names: the images' files (for the messages).
    The fit runs in the canonical frame (`canonical_lights`, `target_scale`); the outputs are
    in the capture's units (world lengths, radiance)."""
    import torch

    from drlab.framework.render.backend import init, render_threads
    from drlab.runs.wrinkles.build import build_all
    from drlab.runs.wrinkles.experiment import (
        fit_options,
        heldout_texture_loss,
        make_patch,
        resample,
    )
    from drlab.runs.wrinkles.fitting import DEPTH_RANGE, ShadingObjective, fit, torch_threads
    from drlab.runs.wrinkles.microgeometry import simulate
    from drlab.scenes.skin_patch import height_normals

    init()
    n_in = images[0].shape[0]
    lights_c, e_fit, q = canonical_lights(lights, intensities, side)
    check_exposures(images, lights_c, e_fit, names)
    ps, amap = selfcheck.photometric_check(images, lights_c, e_fit, REF_SIDE, q)
    removed = selfcheck.remove_albedo_map(ps)
    if removed:
        warnings.warn(
            f"the albedo varies across the patch by +-{100 * ps['albedo_spread']:.0f} % "
            "(photometric stereo): the images are divided by that albedo map (albedo_map.exr) "
            "before the fit, whose patch has one albedo (it read such a variation as relief)",
            stacklevel=2,
        )
        images = selfcheck.divide_albedo_map(images, amap)
    c = REF_SIDE / float(side)
    with torch_threads(1), render_threads(1 if cfg.deterministic else None):
        t0 = time.time()
        b = build_all(cfg.build, log=log)
        t_build = time.time() - t0
        sp = make_patch(cfg, cfg.size, mode="bump", side=REF_SIDE)
        scale = target_scale(images, lights_c, e_fit, sp.albedo_linear, cfg.size)
        targets = [
            resample(
                torch.as_tensor((np.asarray(a, np.float64) / scale).astype(np.float32)), cfg.size
            )
            for a in images
        ]
        nearest = None
        if method in ("nearest_neighbour", "database_pso"):
            from drlab.runs.wrinkles.nearest import NearestNeighbour

            n = min(cfg.nn_entries, len(b.database))
            nearest = NearestNeighbour.from_maps(
                b.database.maps[:n], b.database.z[:n], lights_c, REF_SIDE, sp.height_scale
            )
        obj = ShadingObjective(
            sp,
            lights_c,
            targets,
            sim_seed=cfg.seed + 1,
            spp=cfg.spp,
            losses=cfg.losses,
            intensities=e_fit,
            fit_depth=True,
            fit_albedo=True,
        )
        r = fit(
            method,
            obj,
            budget,
            seed=cfg.seed,
            popsize=min(cfg.popsize, budget),
            **fit_options(cfg, b, nearest),
        )
        comp = obj.components(r.params, depth=r.depth)
        if not all(math.isfinite(float(comp[k])) for k in ("texture_loss", "shading_mse")):
            raise FloatingPointError(
                f"the fit ended with a non-finite loss (texture {comp['texture_loss']}, shading "
                f"MSE {comp['shading_mse']}): nothing written"
            )
        heldout = heldout_texture_loss(cfg, obj, r.params, r.depth)
        k_fit = obj.albedo_factor(obj.render(r.params, depth=r.depth, correct=False))
        # outputs at the input's size: the same geometry (the simulator is resolution-free)
        spn = sp if n_in == cfg.size else make_patch(cfg, n_in, mode="bump", side=REF_SIDE)
        h_sim = np.asarray(simulate(r.params, n_in, seed=obj.sim_seed), np.float64)
        with torch.no_grad():
            ren = [
                spn.render(h_sim * r.depth, light_pos=l, intensity=float(e), seed=cfg.seed)
                for l, e in zip(lights_c, e_fit)
            ]
        k = rerender_factor(images, ren)
        ren = [(x.numpy().astype(np.float64) * k).astype(np.float32) for x in ren]
        gains = check_rerender_gains(images, ren, names)
        if removed:  # the re-renders with the capture's albedo map, to compare with the captures
            ren = selfcheck.divide_albedo_map(ren, amap, undo=True)
        n_ps = n_in if ps is None else ps["size"]
        h_ps = h_sim if n_ps == n_in else simulate(r.params, n_ps, seed=obj.sim_seed)
        fit_slope, _ = selfcheck.mean_slope_deg(
            height_normals(np.asarray(h_ps, np.float64) * r.depth * sp.height_scale, REF_SIDE)
        )
    albedo = np.clip(sp.albedo_linear * k * q, 0.0, None)
    bound = selfcheck.depth_at_bound(r.depth, DEPTH_RANGE)
    for msg in selfcheck.fit_warnings(ps, albedo, fit_slope, bound, comp["texture_loss"]):
        warnings.warn(msg, stacklevel=2)
    depth_scale = float(sp.height_scale * r.depth / c)  # world units per simulator unit
    if float(np.max(albedo)) > 1.0:
        warnings.warn(
            f"fitted albedo {np.round(albedo, 3).tolist()} is above 1 (more light than a white "
            "patch reflects): check LIGHTS.json's intensities and the images' exposure/units"
        )
    from drlab.framework.imaging.srgb import linear_to_srgb

    params = {
        "params": r.params.as_dict(),
        "depth_scale": depth_scale,
        "depth_multiplier": float(r.depth),
        "albedo_linear": albedo.tolist(),
        "albedo_srgb": linear_to_srgb(np.clip(albedo, 0, 1)).tolist(),
        "albedo_factor_fit": k_fit.tolist(),
        "method": method,
        "side": float(side),
        "simulation_seed": int(obj.sim_seed),
        "definition": "height = depth_scale * simulate(params, size, seed=simulation_seed)"
        " (world units along +z, patch frame); albedo of a Lambertian patch",
    }
    summary = {
        "method": method,
        "texture_loss": comp["texture_loss"],
        "texture_loss_heldout": heldout,
        "shading_mse": comp["shading_mse"],
        "evaluations": int(r.evaluations),
        "budget": int(budget),
        "seconds": float(r.seconds),
        "build_seconds_this_call": float(t_build),
        "build_first_seconds": b.info["seconds_total_first_build"],
        "build_cached": bool(
            all(b.info[k].get("cached") for k in ("database", "regressor", "generator"))
        ),
        "input_size": int(n_in),
        "fit_size": int(cfg.size),
        "n_images": len(images),
        "rerender_gain_per_image": gains.tolist(),
        "depth_at_bound": bound,
        "relief_slope_deg": fit_slope,
        "photometric_stereo": ps,
        "albedo_map_removed": bool(removed),
        "lights": [
            {"position": l.tolist(), "intensity": float(e)} for l, e in zip(lights, intensities)
        ],
        "evaluation_definition": "one render of all lights + the loss; a gradient step counts 2",
    }
    return {
        "params": params,
        "height": (h_sim * depth_scale).astype(np.float32),
        "rerenders": ren,
        "summary": summary,
        "albedo_map": amap if removed else None,
    }


def rerender_factor(images, renders) -> np.ndarray:
    """Per-channel factor (3,) float64 that gives the re-renders (fit units, default albedo)
    the captures' mean colour, summed over the lights (the fit's own albedo correction)."""
    m_in = np.sum([np.asarray(a, np.float64).reshape(-1, 3).mean(0) for a in images], 0)
    m_r = np.sum([np.asarray(x, np.float64).reshape(-1, 3).mean(0) for x in renders], 0)
    return m_in / np.maximum(m_r, 1e-300)


def json_text(obj) -> str:
    """Strict JSON of `obj` (indented): a non-finite float becomes null (Python's NaN and
    Infinity are not JSON; other readers reject the file)."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(obj), indent=2, allow_nan=False)


def preview_exposure(paths: Sequence, images: Sequence[np.ndarray]) -> float:
    """The factor of the re-renders' PNG previews: 1 when an input is a PNG (the previews then
    match it); for EXR captures, whose units are anyone's (raw counts, 1e-7 exposures), the
    one that maps the captures' 99.9th percentile to white."""
    if any(Path(p).suffix.lower() == ".png" for p in paths):
        return 1.0
    top = float(np.percentile(np.concatenate([np.ravel(a) for a in images]), 99.9))
    return 1.0 / top if top > 0 else 1.0


def write_outputs(out: Path, result: dict, exposure: float = 1.0) -> None:
    """All files into a temporary folder beside `out`, then moved into place; the re-renders'
    PNG previews are scaled by `exposure` (`preview_exposure`), their EXRs are as fitted."""
    from drlab.framework.imaging.files import write_exr, write_png
    from drlab.framework.imaging.previews import srgb8_image

    stale = ["rerender_*", "albedo_map.exr"]  # an earlier fit's (more lights, a varied albedo)
    with staged_output(out, stale=stale) as tmp:
        (tmp / "params.json").write_text(json_text(result["params"]))
        write_exr(tmp / "displacement.exr", np.asarray(result["height"], np.float32))
        if result.get("albedo_map") is not None:  # (H, W) mean 1: the capture's over its mean
            write_exr(tmp / "albedo_map.exr", np.asarray(result["albedo_map"], np.float32))
        for k, img in enumerate(result["rerenders"]):
            write_exr(tmp / f"rerender_{k}.exr", img)
            write_png(tmp / f"rerender_{k}.png", srgb8_image(img, exposure))
        (tmp / "summary.json").write_text(json_text(result["summary"]))


def cmd_fit(argv: Sequence[str]) -> int:
    """Entry of `drlab fit wrinkles` (module docstring)."""
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    args, overrides, out = parse(argv)
    images = [read_capture(p) for p in args.images]
    check_images(args.images, images)
    lights, intensities = read_lights(args.lights, len(images))
    cfg = load_config(args.config, overrides)
    budget = int(args.budget if args.budget is not None else cfg.budget)
    if not MIN_BUDGET <= budget <= MAX_BUDGET:
        raise DrlabInputError(f"budget={budget}: must be in [{MIN_BUDGET}, {MAX_BUDGET}]")
    if args.method in ("pso", "database_pso", "cmaes") and budget < 2:
        raise DrlabInputError(f"--budget {budget}: {args.method} needs at least 2 evaluations")

    def log(msg):
        print(f"[drlab fit wrinkles] {msg}", file=sys.stderr, flush=True)

    result = fit_capture(
        images, lights, intensities, args.side, args.method, budget, cfg, log, args.images
    )
    exposure = preview_exposure(args.images, images)
    result["summary"]["preview_exposure"] = exposure
    write_outputs(out, result, exposure)
    s = result["summary"]
    print(
        f"drlab fit wrinkles: {s['method']} texture loss {s['texture_loss']:.4g}, "
        f"{s['evaluations']} evaluations, {s['seconds']:.1f} s -> {out}"
    )
    return 0
