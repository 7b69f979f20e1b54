"""``drlab fit wrinkles IMAGE [IMAGE ...] --lights LIGHTS.json [--side S] [--method NAME]
[--budget N] --out DIR [--overwrite] [--config FILE.yaml] [KEY=VALUE ...]``: fit the 11
micro-geometry parameters, the depth scale and the albedo to photographs of a flat skin patch.
KEY=VALUE are `drlab run wrinkles` config keys (`quick=true`: the tiny build and 64 px fits,
for tests).

Inputs: one image per point light, of a flat skin patch seen straight from above: linear EXR or
sRGB PNG, square, any size >= 64 px, all the same size, in the patch frame of
`scenes/skin_patch.py` (patch centred at the origin in z = 0, side S world units (default
0.6), orthographic camera on +z, row 0 at +y). LIGHTS.json lists the point lights in that frame,
one per image in the same order: ``[{"position": [x, y, z], "intensity": s}, ...]`` (z > 0,
intensity > 0, in W/sr, the patch scene's unit).

The images are resampled to the fit size (`size`, 128 px) and fitted by the chosen method
(default regressor_generator_fit) with the build of `drlab run wrinkles` (cached; built on first
use). Writes, into DIR:
  params.json        the 11 named parameters, the depth scale (world units per simulator depth
                     unit) and multiplier, the albedo (linear and sRGB), the method;
  displacement.exr   the fitted height (world units along +z, the input's size);
  rerender_K.exr/.png the fitted patch re-rendered under light K (linear, the input's size);
  summary.json       texture loss, shading MSE, evaluations, seconds (fit; build apart).
DIR must be new or empty; `--overwrite` replaces an earlier fit there (DIR holds its
params.json; the earlier fit's rerender files are removed with it, other files are kept).
Everything is written to a temporary folder beside DIR and moved into place at the end. Bad
input (a missing or unreadable image, sizes that differ, an image without contrast, a bad or
mismatched lights file, an unknown method) exits with code 2 and one line, writing nothing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from drlab.framework.atomic import check_output_dir, staging_dir
from drlab.framework.errors import DrlabInputError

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


# ------------------------------------------------------------------------------------ inputs
def read_capture(path) -> np.ndarray:
    """A capture image as linear float32 (H, W, 3): EXR as stored (Y replicated), PNG decoded
    from sRGB (8 or 16 bit; palette expanded, grey replicated, alpha dropped). One-line error
    on failure."""
    p = Path(path)
    if p.is_dir():
        raise DrlabInputError(f"{p}: is a directory, not an image")
    if not p.is_file():
        raise DrlabInputError(f"{p}: no such file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".exr":
            from drlab.framework.imaging.files import read_exr

            a, names = read_exr(p)
            a = np.asarray(a, np.float32)
            if a.shape[-1] == 1:
                a = np.repeat(a, 3, -1)
            elif a.shape[-1] >= 3:
                a = a[..., :3]
            else:
                raise DrlabInputError(f"{p}: EXR channels {names} (need Y or R, G, B)")
        elif suffix == ".png":
            from drlab.framework.imaging.srgb import srgb_to_linear

            x = _read_png(p)
            if x.shape[-1] <= 2:  # grey (+ alpha)
                x = np.repeat(x[..., :1], 3, -1)
            else:
                x = x[..., :3]
            a = srgb_to_linear(np.clip(x, 0, 1)).astype(np.float32)
        else:
            raise DrlabInputError(f"{p}: unsupported image type {p.suffix!r} (use .exr or .png)")
    except DrlabInputError:
        raise
    except Exception as exc:
        raise DrlabInputError(f"{p}: cannot read image ({str(exc).splitlines()[0]})") from None
    return a


def _read_png(p: Path) -> np.ndarray:
    """A PNG's pixels as float64 (H, W, planes) in [0, 1], at the file's own bit depth (1-16;
    palette expanded). pypng, not Pillow: Pillow opens 16-bit RGB PNGs as 8-bit, keeping only
    the high byte (a capture's shading would be quantised to 1/255)."""
    import png

    w, h, rows, info = png.Reader(filename=str(p)).asDirect()
    planes = int(info["planes"])
    x = np.vstack([np.asarray(r, dtype=np.float64) for r in rows]).reshape(h, w, planes)
    return x / float(2 ** int(info["bitdepth"]) - 1)


def check_images(paths: Sequence, images: Sequence[np.ndarray]) -> int:
    """The common size; one-line errors for sizes, non-square or small images, non-finite or
    negative values, and images without contrast."""
    size = None
    for p, a in zip(paths, images):
        h, w = a.shape[:2]
        if h != w:
            raise DrlabInputError(f"{p}: image is {w}x{h}; the patch images must be square")
        if h < MIN_SIZE:
            raise DrlabInputError(f"{p}: image is {w}x{h}; need at least {MIN_SIZE}x{MIN_SIZE}")
        if size is None:
            size = h
        elif h != size:
            raise DrlabInputError(
                f"{p}: image is {w}x{h} but {paths[0]} is {size}x{size}; sizes must agree"
            )
        if not np.isfinite(a).all():
            raise DrlabInputError(f"{p}: image has non-finite values")
        if (a < 0).any():
            raise DrlabInputError(f"{p}: image has negative values (expected linear radiance)")
        g = a.mean(-1)
        m = float(g.mean())
        if m <= 0 or float(g.std()) / m < 1e-3:
            raise DrlabInputError(
                f"{p}: image has no contrast (std/mean {float(g.std()) / max(m, 1e-30):.2g}); "
                "nothing to fit"
            )
    return int(size)


def read_lights(path, n_images: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions (K, 3), intensities (K,)) from LIGHTS.json; one-line errors."""
    p = Path(path)
    if not p.is_file():
        raise DrlabInputError(f"--lights {p}: no such file")
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DrlabInputError(f"--lights {p}: invalid JSON ({str(exc).splitlines()[0]})") from None
    if isinstance(data, dict) and "lights" in data:
        data = data["lights"]
    if not isinstance(data, list) or not data:
        raise DrlabInputError(f"--lights {p}: expected a list of {{position, intensity}} objects")
    if len(data) != n_images:
        raise DrlabInputError(
            f"--lights {p}: {len(data)} light(s) for {n_images} image(s); need one per image"
        )
    pos, inten = [], []
    for k, d in enumerate(data):
        if not isinstance(d, dict) or "position" not in d or "intensity" not in d:
            raise DrlabInputError(f"--lights {p}: light {k} needs 'position' and 'intensity'")
        values = [d["intensity"], *(d["position"] if isinstance(d["position"], list) else [])]
        if any(isinstance(v, bool) for v in values):  # JSON true/false are not numbers here
            raise DrlabInputError(f"--lights {p}: light {k} has a boolean where a number goes")
        try:
            xyz = [float(v) for v in d["position"]]
            s = float(d["intensity"])
        except (TypeError, ValueError):
            raise DrlabInputError(f"--lights {p}: light {k} has non-numeric values") from None
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            raise DrlabInputError(f"--lights {p}: light {k} position must be 3 finite numbers")
        if xyz[2] <= 0:
            raise DrlabInputError(
                f"--lights {p}: light {k} is at z={xyz[2]:g}; must be above the patch (z > 0)"
            )
        if not math.isfinite(s) or s <= 0:
            raise DrlabInputError(f"--lights {p}: light {k} intensity {s:g} must be > 0")
        pos.append(xyz)
        inten.append(s)
    return np.asarray(pos, np.float64), np.asarray(inten, np.float64)


def parse(argv: Sequence[str]):
    from drlab.framework.cli.args import ArgumentParser

    p = ArgumentParser(
        prog="drlab fit wrinkles",
        description="Fit skin micro-geometry parameters, depth scale and albedo to images of a "
        "flat skin patch under known point lights (one image per light).",
    )
    p.add_argument("images", nargs="+", help="square images (.exr linear or .png sRGB), >= 64 px")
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
    images = [a for a in args.images if "=" not in a or Path(a).exists()]
    overrides = [a for a in args.images if a not in images] + rest
    bad = [o for o in overrides if "=" not in o or o.startswith("-")]
    if bad:
        raise DrlabInputError(f"unexpected argument {bad[0]!r}")
    args.images = images
    if not images:
        raise DrlabInputError("give at least one image")
    if args.method not in FIT_METHODS:
        raise DrlabInputError(f"--method {args.method}: choose one of {', '.join(FIT_METHODS)}")
    if not math.isfinite(args.side) or args.side <= 0:
        raise DrlabInputError(f"--side {args.side}: must be > 0")
    if args.budget is not None and args.budget < 1:
        raise DrlabInputError(f"--budget {args.budget}: must be >= 1")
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
def fit_capture(images, lights, intensities, side, method, budget, cfg, log=print) -> dict:
    """Fit and re-render; returns {"params", "height", "rerenders", "summary"} (in memory)."""
    import torch

    from drlab.framework.render.backend import init, render_threads
    from drlab.runs.wrinkles.build import build_all
    from drlab.runs.wrinkles.experiment import fit_options, make_patch, resample
    from drlab.runs.wrinkles.fitting import ShadingObjective, fit, torch_threads
    from drlab.runs.wrinkles.microgeometry import simulate

    init()
    n_in = images[0].shape[0]
    with torch_threads(1), render_threads(1 if cfg.deterministic else None):
        t0 = time.time()
        b = build_all(cfg.build, log=log)
        t_build = time.time() - t0
        sp = make_patch(cfg, cfg.size, mode="bump", side=side)
        targets = [resample(torch.as_tensor(a), cfg.size) for a in images]
        nearest = None
        if method in ("nearest_neighbour", "database_pso"):
            from drlab.runs.wrinkles.nearest import NearestNeighbour

            n = min(cfg.nn_entries, len(b.database))
            nearest = NearestNeighbour.from_maps(
                b.database.maps[:n], b.database.z[:n], lights, side, sp.height_scale
            )
        obj = ShadingObjective(
            sp,
            lights,
            targets,
            sim_seed=cfg.seed + 1,
            spp=cfg.spp,
            losses=cfg.losses,
            intensities=intensities,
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
        c = obj.components(r.params, depth=r.depth)
        k_fit = obj.albedo_factor(obj.render(r.params, depth=r.depth, correct=False))
        # outputs at the input's size: the same geometry (the simulator is resolution-free)
        spn = sp if n_in == cfg.size else make_patch(cfg, n_in, mode="bump", side=side)
        h = simulate(r.params, n_in, seed=obj.sim_seed) * r.depth
        with torch.no_grad():
            ren = [
                spn.render(h, light_pos=l, intensity=float(e), seed=cfg.seed)
                for l, e in zip(lights, intensities)
            ]
        m_in = np.sum([a.reshape(-1, 3).mean(0) for a in images], 0)
        m_r = np.sum([x.reshape(-1, 3).mean(0).numpy() for x in ren], 0)
        k = m_in / np.maximum(m_r, 1e-12)
        ren = [(x * torch.as_tensor(k, dtype=torch.float32)).numpy() for x in ren]
    albedo = np.clip(sp.albedo_linear * k, 0.0, None)
    from drlab.framework.imaging.srgb import linear_to_srgb

    params = {
        "params": r.params.as_dict(),
        "depth_scale": float(sp.height_scale * r.depth),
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
        "texture_loss": c["texture_loss"],
        "shading_mse": c["shading_mse"],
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
        "lights": [
            {"position": l.tolist(), "intensity": float(e)} for l, e in zip(lights, intensities)
        ],
        "evaluation_definition": "one render of all lights + the loss; a gradient step counts 2",
    }
    return {"params": params, "height": h * sp.height_scale, "rerenders": ren, "summary": summary}


def write_outputs(out: Path, result: dict) -> None:
    """All files into a temporary folder beside `out`, then moved into place."""
    from drlab.framework.imaging.files import write_exr, write_image

    out = Path(out)
    tmp = staging_dir(out)
    try:
        (tmp / "params.json").write_text(json.dumps(result["params"], indent=2))
        write_exr(tmp / "displacement.exr", np.asarray(result["height"], np.float32))
        for k, img in enumerate(result["rerenders"]):
            write_image(tmp / f"rerender_{k}", img)
        (tmp / "summary.json").write_text(json.dumps(result["summary"], indent=2))
        if not out.exists():
            os.replace(tmp, out)
            return
        for f in out.glob("rerender_*"):  # an earlier fit's, possibly of more lights
            if f.is_file() and not (tmp / f.name).exists():
                f.unlink()
        for f in sorted(tmp.iterdir()):
            os.replace(f, out / f.name)
        tmp.rmdir()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
    if args.method in ("pso", "database_pso", "cmaes") and budget < 2:
        raise DrlabInputError(f"--budget {budget}: {args.method} needs at least 2 evaluations")

    def log(msg):
        print(f"[drlab fit wrinkles] {msg}", file=sys.stderr, flush=True)

    result = fit_capture(images, lights, intensities, args.side, args.method, budget, cfg, log)
    write_outputs(out, result)
    s = result["summary"]
    print(
        f"drlab fit wrinkles: {s['method']} texture loss {s['texture_loss']:.4g}, "
        f"{s['evaluations']} evaluations, {s['seconds']:.1f} s -> {out}"
    )
    return 0
