"""Wrinkles benchmark: shading re-render + texture loss, simulation, and full fits per method.

    drlab bench wrinkles --json FILE [--res 128,256] [--spp 4] [--steps 10] [--budget 60]
                         [--fit-res 128] [--methods pso,cmaes,database_pso] [--database 100]
                         [--no-fits]

`render_loss_s` (per resolution): median over `--steps` warm steps of one bump-map shading render
of a fixed simulated patch (forward only, as in the fits) + the texture+MSE loss against a
cached target; `render_s` and `loss_s` are its parts, `simulate_s` the simulation of one
256 px map (all 11 parameters at their defaults, 2 levels), `eval_s` one full objective
evaluation (simulate + render + loss). `fits` times one fit per method at `--fit-res` with
`--budget` evaluations (the database build of the database_* methods is timed separately).
torch runs with 1 thread inside the timed region (see framework.fitting.torch_threads).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def _median_time(fn, steps: int, warmup: int = 2) -> float:
    ts = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        fn(i)
        if i >= warmup:
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def run(argv) -> dict:
    ap = argparse.ArgumentParser(prog="drlab bench wrinkles")
    ap.add_argument("--res", default="128,256")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--budget", type=int, default=60)
    ap.add_argument("--fit-res", type=int, default=128)
    ap.add_argument("--methods", default="pso,cmaes,database_pso")
    ap.add_argument("--database", type=int, default=100)
    ap.add_argument("--no-fits", action="store_true")
    a = ap.parse_args(argv)
    from drlab.framework.render import backend

    info = backend.init()
    from drlab.losses.texture import TextureTarget, shading_mse
    from drlab.runs.wrinkles.fitting import ShadingObjective, SyntheticDatabase, fit, torch_threads
    from drlab.runs.wrinkles.microgeometry import SimParams, random_params, simulate
    from drlab.scenes.skin_patch import SkinPatch

    out = {"backend": info.variant, "threads": info.threads, "spp": a.spp, "cases": []}
    light = [0.8, 0.0, 1.5]
    with torch_threads(1), torch.no_grad():
        for res in [int(r) for r in a.res.split(",") if r]:
            sp = SkinPatch(res, spp=a.spp)
            h = simulate(SimParams(), res, seed=0)
            tgt_img = sp.render(
                simulate(SimParams(orient_u=0.0, orient_v=0.7), res, seed=1), light_pos=light
            )
            tgt = TextureTarget(tgt_img)
            parts = {"render": [], "loss": []}

            def step(i):
                t0 = time.perf_counter()
                img = sp.render(h, light_pos=light, seed=i)
                t1 = time.perf_counter()
                float(tgt.loss(img) + 0.01 * shading_mse(img, tgt_img))
                parts["render"].append(t1 - t0)
                parts["loss"].append(time.perf_counter() - t1)

            tot = _median_time(step, a.steps)
            obj = ShadingObjective(sp, [light], [tgt_img])
            ev = _median_time(lambda i: obj(np.full(11, 0.5)), max(3, a.steps // 2), warmup=1)
            out["cases"].append(
                {
                    "res": res,
                    "render_loss_s": tot,
                    "render_s": statistics.median(parts["render"][2:]),
                    "loss_s": statistics.median(parts["loss"][2:]),
                    "eval_s": ev,
                    "target_render_loss_s": 0.05,
                    "meets_target": bool(tot <= 0.05),
                }
            )
        out["simulate_256_s"] = _median_time(lambda i: simulate(SimParams(), 256, seed=i), a.steps)
        if not a.no_fits:
            sp = SkinPatch(a.fit_res, spp=a.spp)
            lights = [light, [-0.4, 0.7, 1.6]]
            P = random_params(np.random.default_rng(123))
            tg = [sp.render(simulate(P, a.fit_res, seed=999), light_pos=l) for l in lights]
            methods = [m for m in a.methods.split(",") if m]
            db = None
            fits = {}
            if any(m.startswith("database") for m in methods):
                db = SyntheticDatabase.build(ShadingObjective(sp, lights, tg), a.database, seed=77)
                fits["database_build"] = {"entries": a.database, "seconds": db.seconds}
            for m in methods:
                obj = ShadingObjective(sp, lights, tg, sim_seed=1)
                r = fit(m, obj, a.budget, database=db)
                fits[m] = {
                    "seconds": r.seconds,
                    "evaluations": r.evaluations,
                    "seconds_per_evaluation": r.seconds / max(1, r.evaluations),
                    "loss": r.loss,
                }
            out["fits"] = {"res": a.fit_res, "budget": a.budget, **fits}
    return out
