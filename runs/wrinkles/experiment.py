"""Wrinkles: light estimation on a rendered mirror-sphere rig, photometric stereo of a synthetic
scan, and fits of the 11 micro-geometry parameters by re-rendered shading: the PSO baseline
against the seed's learned, gradient-based pipeline (regressor, differentiable generator, Adam
through the patch's differentiable render) at the same evaluation budget.

Stages (one checkpointed step each, so `--resume` skips finished ones):
  0  light: each of `n_lights` true point-light positions is rendered on the rig
     (scenes.light_rig), estimated from the mirror-sphere highlights (lightcal, seed eqs. 1-4)
     and, with `refine=true`, refined by re-rendering the rig (the better of plain and refined
     by an independent re-render is kept);
  1  build: the database, the regressor and the generator (cached on disk by config hash; the
     first build's seconds are reported apart from the fits);
  2  photometric stereo: a simulated scan is rendered under the true lights in each of
     `ps_modes` (bump: shading only; geometry: a displaced mesh with cast shadows) and its
     normals recovered with the ESTIMATED lights, with and without cast-shadow detection;
     the map regressor is applied to the integrated height;
  3+ fits: target i of each family in `families` ("simulator": held-out parameters and seed of
     the simulator; "other": the independent generator `othergen`, never fitted with, though
     the gradient fits' settings were tuned on it; "hatch": cross-hatched furrows, `hatchgen`,
     tuned on nothing) is rendered under the true lights in `target_mode` at `target_size` px,
     resampled to the fit size, and every method fits it with the estimated lights (bump mode,
     `size` px). Every fit is scored on its own simulation realisation (`texture_loss`, the
     objective it minimised: in-sample) and re-scored on `heldout_seeds` fresh ones
     (`texture_loss_heldout`); beside the methods, a constant guess and (simulator targets) the
     true parameters are scored the same way.

summary.json: {"light": {...}, "build": {...}, "photometric_stereo": {MODE: {...}},
"fits": {FAMILY: {METHOD: {"texture_loss", "texture_loss_heldout", "shading_mse",
"param_error", "evaluations", "seconds", ...}}}, "comparison": {FAMILY: {...}},
"references": {FAMILY: {"constant_guess" | "true_params": {...}}}, "targets": [...]} with means
over targets.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Dict, List

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment
from drlab.runs.wrinkles.build import BuildConfig

TRUE_LIGHTS = [[0.8, 0.0, 1.5], [-0.4, 0.7, 1.6], [-0.5, -0.6, 1.7], [0.35, 0.75, 1.9]]
FAMILIES = ("simulator", "other", "hatch")
HELDOUT_SIM_SEED = 70000  # + 1000 * seed + k: the fresh simulation realisations of re-scoring
HELDOUT_RENDER_SEED = 5000  # + k: their Monte Carlo seeds (the fits render with seed 0)


@dataclass
class WrinklesConfig:
    seed: int = 0  # seeds of targets, fits and renders
    quick: bool = False  # smoke run: tiny build, one target per family, small budget
    scene: str = "skin_patch"  # registered scene of the patch renders (get_scene)
    size: int = 128  # fit resolution in px (the database's and the generator's)
    spp: int = 4  # samples per pixel of the fits' patch renders
    n_lights: int = 4  # lights estimated on the rig (photometric stereo uses all)
    rig_spp: int = 8  # samples per pixel of the rig renders
    refine: bool = False  # re-render refinement of the light estimate (keeps the better)
    refine_iters: int = 2  # Gauss-Newton steps of the refinement
    fit_lights: int = 2  # lights of the shading fits (the first n of n_lights)
    ps_modes: List[str] = field(default_factory=lambda: ["bump", "geometry"])
    """skin-patch modes of the photometric-stereo scan (bump: no cast shadows)"""
    families: List[str] = field(default_factory=lambda: ["simulator", "other", "hatch"])
    """target families: simulator (held-out seeds), other (an independent generator that the
    method's settings were tuned on) and hatch (cross-hatched furrows, `hatchgen`: tuned on
    nothing, an unseen family)"""
    n_targets: int = 4  # targets per family
    target_mode: str = "geometry"  # skin-patch mode of the target renders (cast shadows)
    target_size: int = 256  # target render resolution (resampled to `size` for the fits)
    budget: int = 100  # evaluations per fit (the same for every method)
    heldout_seeds: int = 3
    """fresh simulation realisations (and Monte Carlo seeds) on which every reported fit is
    re-scored: a fit's own objective is in-sample (it selected its best point on one
    realisation); `texture_loss_heldout` is the mean over these"""
    reference_budgets: List[int] = field(default_factory=list)
    """extra PSO budgets reported as pso_N (e.g. [400]; the issue's goal reference)"""
    popsize: int = 10  # PSO swarm / CMA-ES population
    methods: List[str] = field(
        default_factory=lambda: [
            "pso",
            "regressor",
            "generator_fit",
            "regressor_generator_fit",
            "nearest_neighbour",
        ]
    )
    """fit methods (runs/wrinkles/fitting.py METHODS); pso is the baseline and required"""
    losses: Dict[str, float] = field(default_factory=lambda: {"texture": 1.0, "shading_mse": 0.01})
    """fit objective: registered loss name -> weight (the seed: style loss + small MSE)"""
    lr: float = 0.04  # Adam learning rate of the gradient fits (unit-cube parameters)
    adam_betas: List[float] = field(default_factory=lambda: [0.5, 0.9])
    """Adam's (beta1, beta2) of the gradient fits. Less momentum than torch's (0.9, 0.999):
    from a poor start (the regressor on a capture it was not trained on) the first steps' large
    gradients carried the parameters past the basin for many steps (tuning seeds 1-2, 16 + 16
    targets, texture loss simulator / other: 0.046 / 0.103 -> 0.047 / 0.069)"""
    prior_weight: float = 0.05  # weight of the regressor prior in regressor_generator_fit
    fit_noise: bool = False  # also optimise G's noise field in the gradient fits
    checks: int = 10  # simulator evaluations along a gradient fit (its answer: the best)
    polish: float = 0.3  # fraction of a gradient fit's budget for the final simulator local search
    depth_evals: int = 8
    """simulator evaluations of the depth search that starts a fit with an unknown depth scale
    (regressor, nearest-neighbour and gradient methods; `fitting.search_depth`)"""
    deterministic: bool = True
    """Renders on one Dr.Jit thread during the run and `drlab fit wrinkles` (with several,
    sample accumulation and gradient scatters add in thread order: the fits then differ run to
    run); false: all threads, faster, not bit-reproducible"""
    nn_entries: int = 1000  # database maps of the nearest-neighbour initialiser
    build: BuildConfig = field(default_factory=BuildConfig)
    """the one-off build (database, regressor, generator), cached by config hash"""

    def __post_init__(self):
        validate(self)


def validate(cfg: WrinklesConfig) -> None:
    """ConfigError("KEY=VALUE: problem") for every unusable value (called when the config is
    built, before anything is written)."""
    from drlab.framework.lab.registry import check_scene_kind, get_loss
    from drlab.runs.wrinkles.fitting import METHODS
    from drlab.scenes.skin_patch import SkinPatch

    def bad(key, value, problem):
        raise ConfigError(f"{key}={value}: {problem}")

    check_scene_kind(cfg.scene, SkinPatch, "wrinkles")

    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        bad("methods", list(cfg.methods), f"unknown {unknown}; available: {', '.join(METHODS)}")
    if "pso" not in cfg.methods:
        bad("methods", list(cfg.methods), "must include pso (the baseline)")
    fams = [f for f in cfg.families if f not in FAMILIES]
    if fams or not cfg.families:
        bad("families", list(cfg.families), f"choose from {', '.join(FAMILIES)}")
    for key in ("target_mode",):
        if getattr(cfg, key) not in ("bump", "geometry"):
            bad(key, getattr(cfg, key), "choose bump or geometry")
    modes = [m for m in cfg.ps_modes if m not in ("bump", "geometry")]
    if modes or not cfg.ps_modes:  # none: the photometric stereo stage would average nothing
        bad("ps_modes", list(cfg.ps_modes), "choose one or more of bump, geometry")
    if not 3 <= cfg.n_lights <= len(TRUE_LIGHTS):
        bad("n_lights", cfg.n_lights, f"must be in [3, {len(TRUE_LIGHTS)}]")
    if not 1 <= cfg.fit_lights <= cfg.n_lights:
        bad("fit_lights", cfg.fit_lights, "must be in [1, n_lights]")
    if cfg.size % 32 or not 32 <= cfg.size <= 512:
        bad("size", cfg.size, "must be a multiple of 32 in [32, 512]")
    if cfg.target_size < 32 or cfg.target_size > 1024:
        bad("target_size", cfg.target_size, "must be in [32, 1024]")
    if cfg.budget < cfg.popsize:
        bad("budget", cfg.budget, f"must be >= popsize ({cfg.popsize})")
    if any(b < cfg.popsize for b in cfg.reference_budgets):
        bad("reference_budgets", list(cfg.reference_budgets), "every budget must be >= popsize")
    for key in (
        "spp",
        "rig_spp",
        "n_targets",
        "popsize",
        "refine_iters",
        "nn_entries",
        "heldout_seeds",
    ):
        if getattr(cfg, key) < 1:
            bad(key, getattr(cfg, key), "must be >= 1")
    if not math.isfinite(cfg.lr) or cfg.lr <= 0:
        bad("lr", cfg.lr, "must be > 0")
    if len(cfg.adam_betas) != 2 or not all(0.0 <= float(b) < 1.0 for b in cfg.adam_betas):
        bad("adam_betas", list(cfg.adam_betas), "need two values in [0, 1)")
    if cfg.prior_weight < 0:
        bad("prior_weight", cfg.prior_weight, "must be >= 0")
    if not 0.0 <= cfg.polish < 1.0:
        bad("polish", cfg.polish, "must be in [0, 1)")
    if cfg.checks < 1:
        bad("checks", cfg.checks, "must be >= 1")
    if cfg.depth_evals < 1:
        bad("depth_evals", cfg.depth_evals, "must be >= 1")
    if not cfg.losses or "texture" not in cfg.losses:
        bad("losses", dict(cfg.losses), "must contain texture (the reported fit loss)")
    for name, w in cfg.losses.items():
        try:
            get_loss(name)
        except Exception as exc:
            bad(f"losses.{name}", w, str(exc).splitlines()[0])
        if not math.isfinite(float(w)) or float(w) < 0:
            bad(f"losses.{name}", w, "weight must be finite and >= 0")
    db = getattr(cfg.build, "database", None)
    if db is not None and not isinstance(db, dict) and db.size != cfg.size:
        bad("build.database.size", db.size, f"must equal size ({cfg.size})")


def effective(cfg: WrinklesConfig) -> WrinklesConfig:
    """The config a run uses: `quick=true` shrinks everything (tiny build included)."""
    if not cfg.quick:
        return cfg
    from drlab.runs.wrinkles.database import DatabaseConfig
    from drlab.runs.wrinkles.generator import GeneratorConfig
    from drlab.runs.wrinkles.regressor import RegressorConfig

    b = cfg.build
    build = BuildConfig(  # the same for every quick run, so one cached build serves them all
        DatabaseConfig(n_maps=40, size=64, seed=b.database.seed, workers=1),
        RegressorConfig(width=4, fc=32, crop=32, steps=30, batch=8, seed=b.regressor.seed),
        GeneratorConfig(
            hidden=16,
            param_samples=6,
            edges_per_level=200,
            steps=100,
            batch=512,
            test_params=2,
            finetune_steps=3,
            finetune_batch=1,
        ),
    )
    return replace(
        cfg,
        size=64,
        n_lights=3,
        rig_spp=4,
        refine_iters=1,
        fit_lights=1,
        ps_modes=list(cfg.ps_modes)[:2],
        n_targets=1,
        target_size=96,
        budget=min(cfg.budget, 20),
        reference_budgets=[],
        popsize=min(cfg.popsize, 5),
        nn_entries=min(cfg.nn_entries, 40),
        build=build,
    )


# ---------------------------------------------------------------------------------- helpers
def resample(img: torch.Tensor, size: int) -> torch.Tensor:
    """(H, W, C) or (H, W) image -> (size, size[, C]), antialiased bilinear (area-like)."""
    x = torch.as_tensor(img, dtype=torch.float32)
    if x.shape[0] == size:
        return x
    chw = x[None, None] if x.ndim == 2 else x.permute(2, 0, 1)[None]
    y = torch.nn.functional.interpolate(
        chw, size=(size, size), mode="bilinear", antialias=True, align_corners=False
    )[0]
    return y[0] if x.ndim == 2 else y.permute(1, 2, 0)


def make_patch(cfg, size: int, mode: str = "bump", spp=None, **kw):
    """The registered patch scene (`get_scene(cfg.scene)`)."""
    from drlab.framework.lab.registry import get_scene

    return get_scene(cfg.scene)(size, mode=mode, spp=cfg.spp if spp is None else spp, **kw)


# ------------------------------------------------------------------------------------ stages
#: the loop step of each stage (the fits: 3 + the target's index)
STAGE_STEP = {"light": 0, "build": 1, "photometric_stereo": 2}


def _stage_light(cfg, run: RunContext) -> dict:
    from drlab.framework.lab.registry import get_scene
    from drlab.runs.wrinkles.lightcal import estimate_point_light, refine_point_light

    size = {"width": 400, "height": 240} if cfg.quick else {}  # quick: a smaller rig image
    rig = get_scene("light_rig")(spp=cfg.rig_spp, **size)
    est, plain, refined, secs, kept, rr = [], [], [], [], [], []
    for k, P in enumerate(TRUE_LIGHTS[: cfg.n_lights]):
        P = np.asarray(P)
        t0 = time.time()
        imgs = rig.render(P, seed=cfg.seed * 101 + 17 * k)
        e = estimate_point_light(imgs, rig.cameras, rig.spheres)
        plain.append(float(np.linalg.norm(e - P) / np.linalg.norm(P)))
        e2 = e
        if cfg.refine and (not cfg.quick or k == 0):
            e2, info = refine_point_light(
                imgs, rig, e, iters=cfg.refine_iters, seed=cfg.seed * 101 + 17 * k + 5
            )
            kept.append(info["kept"])
            rr.append([info["rerender_error_plain"], info["rerender_error_refined"]])
        refined.append(float(np.linalg.norm(e2 - P) / np.linalg.norm(P)))
        est.append(e2.tolist())
        secs.append(time.time() - t0)
        # at the stage's loop step (0), one key per light: a resume truncates the metrics and
        # TensorBoard to the checkpoint's step, so a stage logged at steps of its own (k, 100+,
        # 1000+) lost its records when the run resumed after it
        run.log_scalars(
            STAGE_STEP["light"],
            {
                f"light/relative_error_plain/light{k}": plain[-1],
                f"light/relative_error/light{k}": refined[-1],
            },
        )
        if k == 0:
            run.log_image("light/rig_cameras", np.concatenate(imgs, 1))
    return {
        "relative_error": float(np.mean(refined)),
        "relative_error_max": float(np.max(refined)),
        "relative_error_plain": float(np.mean(plain)),
        "refined": bool(cfg.refine),
        "per_light": refined,
        "per_light_plain": plain,
        "refinement_kept": kept,
        "rerender_error_px_plain_refined": rr,
        "estimated": est,
        "true": [list(map(float, p)) for p in TRUE_LIGHTS[: cfg.n_lights]],
        "seconds": float(np.sum(secs)),
        "definition": "|P_est - P| / |P| (distance of the light from the patch centre); "
        "refinement kept only where an independent re-render confirms a smaller highlight error",
    }


def _stage_build(cfg, run: RunContext, ctx: dict) -> dict:
    from drlab.runs.wrinkles.build import build_all

    b = build_all(cfg.build, log=lambda m: print(f"[wrinkles] {m}", flush=True))
    ctx["build"] = b
    return b.info


def _stage_ps(cfg, run: RunContext, light: dict, ctx: dict) -> dict:
    from drlab.runs.wrinkles.fitting import param_error
    from drlab.runs.wrinkles.microgeometry import SimParams, simulate
    from drlab.runs.wrinkles.photometric_stereo import (
        angular_error_deg,
        integrate_normals,
        photometric_stereo,
    )

    out = {}
    P = SimParams(pore_distance=0.09, orient_u=0.4, orient_v=0.3)
    scan = simulate(P, cfg.size, seed=cfg.seed + 100)
    true_l = np.asarray(light["true"])
    for mode in cfg.ps_modes:
        t0 = time.time()
        sp = make_patch(cfg, cfg.size, mode=mode, spp=max(cfg.spp, 16))
        with torch.no_grad():
            imgs = np.stack(
                [
                    sp.render(scan, light_pos=l, seed=cfg.seed + i).numpy()
                    for i, l in enumerate(true_l)
                ]
            )
        E = [sp.intensity] * len(true_l)
        ref = sp.normals(scan)
        res = {"mode": mode, "n_images": int(len(true_l))}
        for key, cast in (("threshold_only", False), ("cast_shadow_detection", True)):
            n, alb, valid, used = photometric_stereo(
                imgs,
                np.asarray(light["estimated"]),
                sp.pixel_points(),
                E,
                cast_shadows=cast,
                return_mask=True,
            )
            err = angular_error_deg(n, ref, valid)
            res[key] = {
                "mean_angular_error_deg": float(np.nanmean(err)),
                "median_angular_error_deg": float(np.nanmedian(err)),
                "valid_fraction": float(valid.mean()),
                "observations_left_out": float(1.0 - used.mean()),
                "albedo_median": float(np.median(alb)),
            }
        n_true, _, _ = photometric_stereo(imgs, true_l, sp.pixel_points(), E, cast_shadows=True)
        res["mean_angular_error_deg_true_lights"] = float(
            np.nanmean(angular_error_deg(n_true, ref))
        )
        n, _, _ = photometric_stereo(
            imgs, np.asarray(light["estimated"]), sp.pixel_points(), E, cast_shadows=True
        )
        z = integrate_normals(n, sp.side / sp.size)
        zt = scan * sp.height_scale
        zt = zt - zt.mean()
        res["height_correlation"] = float(np.corrcoef(z.ravel(), zt.ravel())[0, 1])
        res["height_scale_ratio"] = float(np.sum(z * zt) / np.sum(zt * zt))
        res["albedo_true"] = float(sp.albedo_linear.mean())
        # the map regressor on the reconstructed height (depth scale does not matter to it)
        zr = ctx["build"].regressor.predict_map(torch.as_tensor(z, dtype=torch.float32))
        res["map_regressor_param_error"] = param_error(zr, P.to_unit())
        res["seconds"] = time.time() - t0
        out[mode] = res
        run.log_image(f"photometric_stereo/{mode}_inputs", np.concatenate(list(imgs), 1))
        run.log_image(
            f"photometric_stereo/{mode}_normals_est_vs_true",
            np.concatenate([n * 0.5 + 0.5, ref * 0.5 + 0.5], 1),
        )
        run.log_scalars(
            STAGE_STEP["photometric_stereo"],
            {
                f"ps/{mode}/mean_angular_error_deg": res["cast_shadow_detection"][
                    "mean_angular_error_deg"
                ]
            },
        )
    out["mean_angular_error_deg"] = float(
        np.mean([out[m]["cast_shadow_detection"]["mean_angular_error_deg"] for m in cfg.ps_modes])
    )
    return out


def _target(cfg, family: str, ti: int, light: dict, ctx: dict) -> dict:
    """Target images (true lights, target_mode, target_size -> size) and what is known."""
    from drlab.runs.wrinkles.hatchgen import hatch_height, random_hatch_params
    from drlab.runs.wrinkles.microgeometry import random_params, simulate
    from drlab.runs.wrinkles.othergen import other_height, random_other_params

    key = ("target_patch", cfg.target_mode, cfg.target_size)
    if key not in ctx:
        ctx[key] = make_patch(cfg, cfg.target_size, mode=cfg.target_mode, spp=max(cfg.spp, 8))
    tp = ctx[key]
    true_l = light["true"][: cfg.fit_lights]
    if family == "simulator":
        rng = np.random.default_rng(cfg.seed * 1000 + 4242 + ti)
        P = random_params(rng)
        h = simulate(P, cfg.target_size, seed=cfg.seed * 1000 + 50000 + ti)
        info = {"params": P.as_dict(), "z": P.to_unit(), "depth_known": True}
    elif family == "other":
        rng = np.random.default_rng(cfg.seed * 1000 + 8484 + ti)
        Q = random_other_params(rng)
        h = other_height(Q, cfg.target_size, seed=cfg.seed * 1000 + 90000 + ti)
        info = {"params": Q.as_dict(), "z": None, "depth_known": False}
    else:
        rng = np.random.default_rng(cfg.seed * 1000 + 12121 + ti)
        Q = random_hatch_params(rng)
        h = hatch_height(Q, cfg.target_size, seed=cfg.seed * 1000 + 130000 + ti)
        info = {"params": Q.as_dict(), "z": None, "depth_known": False}
    with torch.no_grad():
        imgs = [resample(tp.render(h, light_pos=l, seed=cfg.seed + 3), cfg.size) for l in true_l]
    info["images"] = imgs
    return info


def fit_options(cfg, build, nearest=None) -> dict:
    """The keyword arguments of `fitting.fit` taken from a `WrinklesConfig` and its build
    (`build.build_all`): the regressor, G, the nearest-neighbour index and the gradient-fit
    settings (lr, adam_betas, prior_weight, fit_noise, checks, polish, depth_evals)."""
    return dict(
        regressor=build.regressor,
        generator=build.generator,
        nearest=nearest,
        lr=cfg.lr,
        betas=tuple(float(b) for b in cfg.adam_betas),
        prior_weight=cfg.prior_weight,
        fit_noise=cfg.fit_noise,
        checks=cfg.checks,
        polish=cfg.polish,
        depth_evals=cfg.depth_evals,
    )


def _stage_fit(
    cfg, run: RunContext, light: dict, family: str, ti: int, ctx: dict, step: int
) -> dict:
    from drlab.runs.wrinkles.fitting import ShadingObjective, fit, param_error

    if "patch" not in ctx:
        ctx["patch"] = make_patch(cfg, cfg.size, mode="bump")
    sp = ctx["patch"]
    b = ctx["build"]
    est_l = light["estimated"][: cfg.fit_lights]
    if "nn" not in ctx and any(m in ("nearest_neighbour", "database_pso") for m in cfg.methods):
        from drlab.runs.wrinkles.nearest import NearestNeighbour

        n = min(cfg.nn_entries, len(b.database))
        ctx["nn"] = NearestNeighbour.from_maps(
            b.database.maps[:n], b.database.z[:n], est_l, sp.side, sp.height_scale
        )
    tgt = _target(cfg, family, ti, light, ctx)
    out = {"family": family, "index": ti, "target_params": tgt["params"]}
    row = [tgt["images"][0].numpy()]
    runs = [(m, cfg.budget) for m in cfg.methods] + [("pso", B) for B in cfg.reference_budgets]
    for m, budget in runs:
        name = m if budget == cfg.budget else f"{m}_{budget}"
        obj = ShadingObjective(
            sp,
            est_l,
            tgt["images"],
            sim_seed=cfg.seed + 1,
            spp=cfg.spp,
            losses=cfg.losses,
            fit_depth=not tgt["depth_known"],
        )
        r = fit(
            m,
            obj,
            budget,
            seed=cfg.seed * 31 + ti,
            popsize=cfg.popsize,
            **fit_options(cfg, b, ctx.get("nn")),
        )
        c = obj.components(r.params, depth=r.depth)
        out[name] = {
            "texture_loss": c["texture_loss"],
            "texture_loss_heldout": heldout_texture_loss(cfg, obj, r.params, r.depth),
            "shading_mse": c["shading_mse"],
            "param_error": None if tgt["z"] is None else param_error(r.z, tgt["z"]),
            "evaluations": int(r.evaluations),
            "seconds": float(r.seconds),
            "depth_scale": float(r.depth),
            "params": r.params.as_dict(),
        }
        if name in cfg.methods:
            row.append(c["images"][0].numpy())
        run.log_scalars(
            step,  # the loop's step of this target (see `_stage_light`)
            {
                f"fit/{family}/{name}/texture_loss": c["texture_loss"],
                f"fit/{family}/{name}/evaluations": r.evaluations,
            },
        )
    run.log_image(
        f"fits/{family}_target{ti}_" + "_".join(["target"] + list(cfg.methods)),
        np.concatenate(row, 1),
    )
    out["references"] = _references(cfg, obj, tgt)
    return out


def heldout_texture_loss(cfg, obj, params, depth: float) -> float:
    """Mean texture loss of `params` (times `depth`) over `cfg.heldout_seeds` simulation
    realisations and Monte Carlo seeds that no fit saw (a fit's own objective selected its best
    point on one realisation, so its in-sample number is optimistic)."""
    return float(
        np.mean(
            [
                obj.components(
                    params,
                    seed=HELDOUT_SIM_SEED + 1000 * cfg.seed + k,
                    depth=depth,
                    render_seed=HELDOUT_RENDER_SEED + k,
                )["texture_loss"]
                for k in range(cfg.heldout_seeds)
            ]
        )
    )


def _references(cfg, obj, tgt: dict) -> dict:
    """Rows that bound the methods' numbers on one target: `constant_guess` (the unit box's
    centre at the simulator's own depth, no evaluation of the target) and, for simulator
    targets, `true_params` (the target's own parameters: the floor a fit can reach, which is
    not 0 since the target is another realisation, rendered in another mode and size)."""
    from drlab.runs.wrinkles.fitting import param_error
    from drlab.runs.wrinkles.microgeometry import N_PARAMS, SimParams

    rows = {"constant_guess": (np.full(N_PARAMS, 0.5), 1.0)}
    if tgt["z"] is not None:
        rows["true_params"] = (np.asarray(tgt["z"], np.float64), 1.0)
    out = {}
    for name, (z, depth) in rows.items():
        P = SimParams.from_unit(z)
        c = obj.components(P, depth=depth)
        out[name] = {
            "texture_loss": c["texture_loss"],
            "texture_loss_heldout": heldout_texture_loss(cfg, obj, P, depth),
            "shading_mse": c["shading_mse"],
            "param_error": None if tgt["z"] is None else param_error(z, tgt["z"]),
        }
    return out


def _summarise(cfg, targets: list) -> tuple[dict, dict, dict]:
    """Means over each family's targets: (fits: FAMILY -> METHOD -> numbers, comparison:
    FAMILY -> ours against PSO, references: FAMILY -> constant_guess / true_params rows)."""
    fits, comparison, refs = {}, {}, {}
    for fam in cfg.families:
        rows = [t for t in targets if t["family"] == fam]
        if not rows:
            continue
        names = [
            k for k in rows[0] if isinstance(rows[0][k], dict) and "texture_loss" in rows[0][k]
        ]
        fam_fits = {}
        for m in names:
            per = [t[m] for t in rows]
            d = {
                k: float(np.mean([p[k] for p in per]))
                for k in ("texture_loss", "shading_mse", "evaluations", "seconds")
            }
            # None where a record lacks it: a run started before stop 47 and resumed now
            held = [p.get("texture_loss_heldout") for p in per]
            d["texture_loss_heldout"] = None if None in held else float(np.mean(held))
            d["evaluations"] = int(max(p["evaluations"] for p in per))
            pe = [p["param_error"] for p in per if p["param_error"] is not None]
            d["param_error"] = float(np.mean(pe)) if pe else None
            d["per_target_texture_loss"] = [p["texture_loss"] for p in per]
            fam_fits[m] = d
        for m in names:
            if m == "pso":
                continue
            for key, suffix in (("texture_loss", ""), ("texture_loss_heldout", "_heldout")):
                pairs = [(t[m].get(key), t["pso"].get(key)) for t in rows]
                wins = None
                if all(a is not None and b is not None for a, b in pairs):
                    wins = int(sum(a < b for a, b in pairs))
                fam_fits[m]["targets_beating_pso" + suffix] = wins
        fits[fam] = fam_fits
        refs[fam] = {
            name: {
                k: (
                    None
                    if rows[0]["references"][name][k] is None
                    else float(np.mean([t["references"][name][k] for t in rows]))
                )
                for k in rows[0]["references"][name]
            }
            for name in rows[0].get("references", {})
        }
        if "regressor_generator_fit" in fam_fits:
            ours, base = fam_fits["regressor_generator_fit"], fam_fits["pso"]
            c = {
                "budget": cfg.budget,
                "texture_loss_ours_vs_pso": [ours["texture_loss"], base["texture_loss"]],
                "beats_pso_texture_loss": bool(ours["texture_loss"] < base["texture_loss"]),
                "texture_loss_heldout_ours_vs_pso": [
                    ours["texture_loss_heldout"],
                    base["texture_loss_heldout"],
                ],
                "beats_pso_texture_loss_heldout": (
                    None
                    if ours["texture_loss_heldout"] is None or base["texture_loss_heldout"] is None
                    else bool(ours["texture_loss_heldout"] < base["texture_loss_heldout"])
                ),
            }
            if ours["param_error"] is not None:
                c["param_error_ours_vs_pso"] = [ours["param_error"], base["param_error"]]
                c["beats_pso_param_error"] = bool(ours["param_error"] < base["param_error"])
            for B in cfg.reference_budgets:
                ref = fam_fits.get(f"pso_{B}")
                if ref:
                    c[f"reaches_pso_{B}_texture_loss"] = bool(
                        ours["texture_loss"] <= ref["texture_loss"]
                    )
                    c[f"pso_{B}_texture_loss"] = ref["texture_loss"]
            comparison[fam] = c
    return fits, comparison, refs


@experiment(
    "wrinkles",
    config=WrinklesConfig,
    flags={"--budget": "budget", "--mode": "target_mode"},
    quick=effective,
    loss_args=("pred", "target"),
)
def run_wrinkles(cfg: WrinklesConfig, run: RunContext) -> dict:
    """Light estimation, photometric stereo and micro-geometry fits (PSO vs regressor +
    differentiable generator + Adam through the differentiable render)."""
    from drlab.framework.render.backend import init, render_threads
    from drlab.runs.wrinkles.fitting import torch_threads

    init()  # before torch_threads: the backend's init sets torch's thread count
    cfg = effective(cfg)
    run.seed_everything()
    state = run.restore() or {"results": {}}
    res = state["results"]
    jobs = [(f, i) for f in cfg.families for i in range(cfg.n_targets)]
    n_steps = 3 + len(jobs)
    ctx: dict = {}
    t_start = time.time()
    with torch_threads(1), render_threads(1 if cfg.deterministic else None):
        for step in run.steps(run.start_step, n_steps, desc="wrinkles"):
            if step == STAGE_STEP["light"]:
                res["light"] = _stage_light(cfg, run)
            elif step == STAGE_STEP["build"]:
                res["build"] = _stage_build(cfg, run, ctx)
            else:
                if "build" not in ctx:  # resumed: the build comes back from the cache
                    _stage_build(cfg, run, ctx)
                if step == STAGE_STEP["photometric_stereo"]:
                    res["photometric_stereo"] = _stage_ps(cfg, run, res["light"], ctx)
                else:
                    fam, ti = jobs[step - 3]
                    res.setdefault("targets", []).append(
                        _stage_fit(cfg, run, res["light"], fam, ti, ctx, step)
                    )
            run.checkpoint(step, {"results": res})
    targets = res.get("targets", [])
    fits, comparison, references = _summarise(cfg, targets)
    # the fitted presets (seed C): the seed's method where it ran, else the best by texture loss
    from drlab.runs.wrinkles.presets import save_preset

    for t in targets:
        names = [m for m in cfg.methods if m in t]
        best = (
            "regressor_generator_fit"
            if "regressor_generator_fit" in names
            else min(names, key=lambda m: t[m]["texture_loss"])
        )
        save_preset(
            run.out / "presets" / f"{t['family']}_target{t['index']}",
            t[best]["params"],
            meta={"method": best, "texture_loss": t[best]["texture_loss"], "family": t["family"]},
        )
    summary = {
        "light": res["light"],
        "build": res["build"],
        "photometric_stereo": res["photometric_stereo"],
        "fits": fits,
        "comparison": comparison,
        "references": references,
        "targets": targets,
        "config": {
            "size": cfg.size,
            "budget": cfg.budget,
            "n_targets": cfg.n_targets,
            "families": list(cfg.families),
            "heldout_seeds": cfg.heldout_seeds,
            "target_mode": cfg.target_mode,
            "target_size": cfg.target_size,
            "quick": cfg.quick,
        },
        "evaluation_definition": "one render of all fit lights + the loss; a gradient step "
        "counts 2 (forward and backward); gradient fits end with 1 simulator evaluation",
        "seconds_this_session": time.time() - t_start,
    }
    return summary
