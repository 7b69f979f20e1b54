"""Wrinkles: light estimation on a rendered mirror-sphere rig, photometric stereo of a synthetic
scan, and fits of the 11 micro-geometry parameters to held-out simulated targets by re-rendered
shading (PSO baseline vs stronger methods at the same evaluation budget).

Stages (one checkpointed step each, so `--resume` skips finished ones):
  0  light: each of `n_lights` true point-light positions is rendered on the rig
     (scenes.light_rig), estimated from the mirror-sphere highlights (framework.lightcal,
     seed eqs. 1-4) and, with `refine=true`, refined by re-rendering the rig;
  1  photometric stereo: a simulated scan is rendered under the true lights and its normals
     recovered with the ESTIMATED lights; angular error against the true normals;
  2+ fits: target i (random held-out parameters and simulation seed) is rendered under the true
     lights (first `fit_lights`), and every method fits it with the estimated lights.

summary.json: {"light": {"relative_error", ...}, "photometric_stereo":
{"mean_angular_error_deg", ...}, "fits": {METHOD: {"texture_loss", "shading_mse",
"param_error", "evaluations", "seconds"}, ...}, ...} with means over the targets.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import List

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment

TRUE_LIGHTS = [[0.8, 0.0, 1.5], [-0.4, 0.7, 1.6], [-0.5, -0.6, 1.7], [0.35, 0.75, 1.9]]


@dataclass
class WrinklesConfig:
    seed: int = 0
    quick: bool = False
    size: int = 128  # patch resolution (fits and photometric stereo), px
    mode: str = "bump"  # skin patch: bump | geometry
    spp: int = 4  # samples per pixel of patch renders
    n_lights: int = 4  # lights estimated on the rig (photometric stereo uses all)
    rig_spp: int = 8
    refine: bool = True  # analysis-by-synthesis refinement of the light estimate
    refine_iters: int = 2
    fit_lights: int = 2  # lights of the shading fits (the first n of n_lights)
    n_targets: int = 5
    budget: int = 100  # evaluations per fit (same for every method)
    popsize: int = 10
    database_size: int = 300  # synthetic database of the database_* methods
    methods: List[str] = field(default_factory=lambda: ["pso", "cmaes", "database_pso"])
    mse_weight: float = 0.01


def _effective(cfg: WrinklesConfig) -> WrinklesConfig:
    from drlab.runs.wrinkles.fitting import METHODS
    from drlab.scenes.skin_patch import MODES

    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        raise ConfigError(f"wrinkles: unknown fit method(s) {bad}; available: {', '.join(METHODS)}")
    if "pso" not in cfg.methods:
        raise ConfigError("wrinkles: methods must include pso (the baseline)")
    if cfg.mode not in MODES:
        raise ConfigError(f"wrinkles: mode {cfg.mode!r}: choose one of {', '.join(MODES)}")
    if not 3 <= cfg.n_lights <= len(TRUE_LIGHTS):
        raise ConfigError(f"wrinkles: n_lights={cfg.n_lights} must be in [3, {len(TRUE_LIGHTS)}]")
    if not 1 <= cfg.fit_lights <= cfg.n_lights:
        raise ConfigError(f"wrinkles: fit_lights={cfg.fit_lights} must be in [1, n_lights]")
    if cfg.budget < cfg.popsize:
        raise ConfigError(f"wrinkles: budget {cfg.budget} < popsize {cfg.popsize}")
    if cfg.quick:
        from dataclasses import replace

        cfg = replace(
            cfg,
            size=min(cfg.size, 64),
            n_lights=3,
            rig_spp=4,
            refine_iters=1,
            fit_lights=1,
            n_targets=1,
            budget=min(cfg.budget, 20),
            popsize=min(cfg.popsize, 5),
            database_size=min(cfg.database_size, 16),
        )
    return cfg


def _stage_light(cfg, run: RunContext) -> dict:
    from drlab.runs.wrinkles.lightcal import estimate_point_light, refine_point_light
    from drlab.scenes.light_rig import LightRig

    rig = LightRig(spp=cfg.rig_spp)
    est, plain, refined, secs = [], [], [], []
    for k, P in enumerate(TRUE_LIGHTS[: cfg.n_lights]):
        P = np.asarray(P)
        t0 = time.time()
        imgs = rig.render(P, seed=cfg.seed * 101 + 17 * k)
        e = estimate_point_light(imgs, rig.cameras, rig.spheres)
        plain.append(float(np.linalg.norm(e - P) / np.linalg.norm(P)))
        if cfg.refine and (not cfg.quick or k == 0):
            e2, _ = refine_point_light(
                imgs, rig, e, iters=cfg.refine_iters, seed=cfg.seed * 101 + 17 * k + 5
            )
        else:
            e2 = e
        refined.append(float(np.linalg.norm(e2 - P) / np.linalg.norm(P)))
        est.append(e2.tolist())
        secs.append(time.time() - t0)
        run.log_scalars(
            k, {"light/relative_error_plain": plain[-1], "light/relative_error": refined[-1]}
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
        "estimated": est,
        "true": [list(map(float, p)) for p in TRUE_LIGHTS[: cfg.n_lights]],
        "seconds": float(np.sum(secs)),
        "definition": "|P_est - P| / |P| (distance of the light from the patch centre)",
    }


def _stage_ps(cfg, run: RunContext, light: dict) -> dict:
    from drlab.runs.wrinkles.microgeometry import SimParams, simulate
    from drlab.runs.wrinkles.photometric_stereo import (
        angular_error_deg,
        integrate_normals,
        photometric_stereo,
    )
    from drlab.scenes.skin_patch import SkinPatch

    t0 = time.time()
    sp = SkinPatch(cfg.size, mode=cfg.mode, spp=max(cfg.spp, 16))
    scan = simulate(
        SimParams(pore_distance=0.09, orient_u=0.4, orient_v=0.3), cfg.size, seed=cfg.seed + 100
    )
    true_l = np.asarray(light["true"])
    with torch.no_grad():
        imgs = np.stack(
            [sp.render(scan, light_pos=l, seed=cfg.seed + i).numpy() for i, l in enumerate(true_l)]
        )
    n, alb, valid = photometric_stereo(
        imgs, np.asarray(light["estimated"]), sp.pixel_points(), [sp.intensity] * len(true_l)
    )
    n_true, _, _ = photometric_stereo(imgs, true_l, sp.pixel_points(), [sp.intensity] * len(true_l))
    ref = sp.normals(scan)
    err = angular_error_deg(n, ref, valid)
    err_true = angular_error_deg(n_true, ref, valid)
    z = integrate_normals(n, sp.side / sp.size)
    zt = scan * sp.height_scale
    corr = float(np.corrcoef(z.ravel(), (zt - zt.mean()).ravel())[0, 1])
    run.log_image("photometric_stereo/inputs", np.concatenate(list(imgs), 1))
    run.log_image(
        "photometric_stereo/normals_est_vs_true",
        np.concatenate([n * 0.5 + 0.5, ref * 0.5 + 0.5], 1),
    )
    zn = lambda a: (a - a.min()) / max(np.ptp(a), 1e-12)
    run.log_image(
        "photometric_stereo/height_est_vs_true",
        np.repeat(np.concatenate([zn(z), zn(zt)], 1)[..., None], 3, -1),
    )
    run.log_scalars(100, {"ps/mean_angular_error_deg": float(np.nanmean(err))})
    return {
        "mean_angular_error_deg": float(np.nanmean(err)),
        "median_angular_error_deg": float(np.nanmedian(err)),
        "mean_angular_error_deg_true_lights": float(np.nanmean(err_true)),
        "valid_fraction": float(valid.mean()),
        "height_correlation": corr,
        "albedo_median": float(np.median(alb)),
        "albedo_true": float(sp.albedo_linear.mean()),
        "n_images": int(len(true_l)),
        "mode": cfg.mode,
        "seconds": time.time() - t0,
    }


def _stage_fit(cfg, run: RunContext, light: dict, ti: int, ctx: dict) -> dict:
    from drlab.runs.wrinkles.fitting import ShadingObjective, SyntheticDatabase, fit, param_error
    from drlab.runs.wrinkles.microgeometry import random_params, simulate
    from drlab.scenes.skin_patch import SkinPatch

    if "patch" not in ctx:
        ctx["patch"] = SkinPatch(cfg.size, mode=cfg.mode, spp=cfg.spp)
    sp = ctx["patch"]
    true_l = light["true"][: cfg.fit_lights]
    est_l = light["estimated"][: cfg.fit_lights]
    if "db" not in ctx and any(m.startswith("database") for m in cfg.methods):
        dummy = ShadingObjective(
            sp,
            est_l,
            [torch.full((cfg.size, cfg.size, 3), 0.1)] * len(est_l),
            sim_seed=cfg.seed + 1,
        )
        ctx["db"] = SyntheticDatabase.build(dummy, cfg.database_size, seed=cfg.seed * 7919 + 100000)
    rng = np.random.default_rng(cfg.seed * 1000 + 4242 + ti)
    P = random_params(rng)
    h = simulate(P, cfg.size, seed=cfg.seed * 1000 + 50000 + ti)
    with torch.no_grad():
        targets = [sp.render(h, light_pos=l, seed=cfg.seed + 3) for l in true_l]
    out = {"target_params": P.as_dict()}
    row = [targets[0].numpy()]
    for m in cfg.methods:
        obj = ShadingObjective(
            sp, est_l, targets, sim_seed=cfg.seed + 1, spp=cfg.spp, mse_weight=cfg.mse_weight
        )
        r = fit(
            m, obj, cfg.budget, seed=cfg.seed * 31 + ti, database=ctx.get("db"), popsize=cfg.popsize
        )
        c = obj.components(r.params)
        out[m] = {
            "texture_loss": c["texture_loss"],
            "shading_mse": c["shading_mse"],
            "param_error": param_error(r.z, P.to_unit()),
            "evaluations": int(r.evaluations),
            "seconds": float(r.seconds),
            "params": r.params.as_dict(),
            "history": [float(v) for v in r.history[:: max(1, len(r.history) // 20)]],
        }
        row.append(c["images"][0].numpy())
        run.log_scalars(
            1000 + 100 * ti + cfg.methods.index(m),
            {
                f"fit/{m}/texture_loss": c["texture_loss"],
                f"fit/{m}/param_error": out[m]["param_error"],
                f"fit/{m}/evaluations": r.evaluations,
            },
        )
    run.log_image(
        f"fits/target{ti}_" + "_".join(["target"] + list(cfg.methods)), np.concatenate(row, 1)
    )
    return out


@experiment("wrinkles", config=WrinklesConfig, flags={"--budget": "budget", "--mode": "mode"})
def run_wrinkles(cfg: WrinklesConfig, run: RunContext) -> dict:
    """Light estimation (mirror spheres), photometric stereo and micro-geometry fits."""
    from drlab.runs.wrinkles.fitting import torch_threads

    cfg = _effective(cfg)
    run.seed_everything()
    state = run.restore() or {"results": {}}
    res = state["results"]
    n_steps = 2 + cfg.n_targets
    ctx: dict = {}
    t_start = time.time()
    with torch_threads(1):
        for step in run.steps(run.start_step, n_steps, desc="wrinkles"):
            if step == 0:
                res["light"] = _stage_light(cfg, run)
            elif step == 1:
                res["photometric_stereo"] = _stage_ps(cfg, run, res["light"])
            else:
                res.setdefault("targets", []).append(
                    _stage_fit(cfg, run, res["light"], step - 2, ctx)
                )
            run.checkpoint(step, {"results": res})
    fits = {}
    targets = res["targets"]
    for m in cfg.methods:
        per = [t[m] for t in targets]
        fits[m] = {
            k: float(np.mean([p[k] for p in per]))
            for k in ("texture_loss", "shading_mse", "param_error", "evaluations", "seconds")
        }
        fits[m]["evaluations"] = int(max(p["evaluations"] for p in per))
        fits[m]["per_target_texture_loss"] = [p["texture_loss"] for p in per]
    for m in cfg.methods:
        if m != "pso":
            wins = sum(t[m]["texture_loss"] < t["pso"]["texture_loss"] for t in targets)
            fits[m]["targets_beating_pso"] = int(wins)
            fits[m]["beats_pso_mean_texture_loss"] = bool(
                fits[m]["texture_loss"] < fits["pso"]["texture_loss"]
            )
    database = None
    if "db" in ctx:
        database = {
            "entries": cfg.database_size,
            "seconds": float(ctx["db"].seconds),
            "note": "offline synthetic renders shared by all targets; "
            "not counted as fit evaluations",
        }
    summary = {
        "light": res["light"],
        "photometric_stereo": res["photometric_stereo"],
        "fits": fits,
        "database": database,
        "targets": targets,
        "config": {
            "size": cfg.size,
            "mode": cfg.mode,
            "budget": cfg.budget,
            "n_targets": cfg.n_targets,
            "quick": cfg.quick,
        },
        "seconds_this_session": time.time() - t_start,
    }
    try:
        from drlab.runs.wrinkles.presets import save_preset

        best = min((m for m in cfg.methods), key=lambda m: fits[m]["texture_loss"])
        for i, t in enumerate(targets):
            save_preset(
                run.out / "presets" / f"fitted_target{i}",
                t[best]["params"],
                meta={"method": best, "texture_loss": t[best]["texture_loss"]},
            )
    except ImportError:
        pass
    return summary
