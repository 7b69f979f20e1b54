"""Wrinkles benchmark: shading render + loss, one objective evaluation, one gradient step
through G and the differentiable render, and whole fits per method at one budget.

    drlab bench wrinkles --json FILE [--res 128,256] [--spp 4] [--steps 10] [--budget 100]
                         [--fit-res 128] [--methods pso,regressor_generator_fit] [--no-fits]
                         [key=value ...]   (drlab run wrinkles config keys, e.g. quick=true)

Per resolution: `render_loss_s`, the median over `--steps` warm steps of one bump-map shading
render (forward only, as in PSO) + the texture+MSE loss; `eval_s`, one full objective
evaluation (simulate + render + loss); `grad_step_s`, one gradient step of the gradient fits
(G forward, differentiable render, loss, backward: 2 evaluations); `simulate_s`, one simulation.
`fits` times one fit per method at `--fit-res` with `--budget` evaluations on one target
(2 lights) with the cached build of the config (its first-build seconds reported apart);
`ratio_vs_pso` = seconds / PSO's seconds in the same run, and `meets_20s_target` for the
issue's "one fit at 128 px <= 20 s". torch runs with 1 thread (see fitting.torch_threads).

In-run baseline (issue 13): one skin-patch render, `render_s` of each case (the render part of
the same timed steps). Each case's `ratios` are its times over it; the top-level `baseline` and
`ratio` (render + loss over the render alone) are those of the first resolution. `machine`: cores,
CPU, variant, threads, GPU.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from drlab.framework.render.backend import sync


def _median_time(fn, steps: int, warmup: int = 2) -> float:
    ts = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        fn(i)
        if i >= warmup:
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _methods(text: str) -> list:
    """``--methods``: comma-separated fit methods, each one `fitting.fit` knows."""
    from drlab.runs.wrinkles.fitting import METHODS

    methods = [m.strip() for m in str(text).split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise argparse.ArgumentTypeError(
            f"unknown fit method {', '.join(bad) or '(none)'}; choose from {', '.join(METHODS)}"
        )
    return methods


def parse_args(argv):
    """(options, config) with every option and KEY=VALUE checked before anything is built (a
    one-line `DrlabInputError` naming it). The leftovers of argparse are the config overrides:
    one that looks like an option is refused as unknown, not passed on as a config key."""
    from drlab.framework.cli.args import ArgumentParser, int_list, int_range
    from drlab.framework.errors import DrlabInputError
    from drlab.runs.wrinkles.cli import load_config

    res, spp, steps = (16, 4096), (1, 4096), (1, 10000)  # 16: the simulation's smallest size
    ap = ArgumentParser(prog="drlab bench wrinkles", description="Wrinkles benchmark (see doc).")
    ap.add_argument("--res", type=int_list(*res), default="128,256", help="patch sizes")
    ap.add_argument("--spp", type=int_range(*spp), default=4, help="samples per pixel")
    ap.add_argument("--steps", type=int_range(*steps), default=10, help="timed steps")
    ap.add_argument("--budget", type=int_range(1), default=100, help="evaluations per fit")
    ap.add_argument("--fit-res", type=int_range(*res), default=128, help="patch size of the fits")
    ap.add_argument("--methods", type=_methods, default="pso,regressor,regressor_generator_fit")
    ap.add_argument("--no-fits", action="store_true")
    a, overrides = ap.parse_known_args(list(argv))  # KEY=VALUE anywhere among the options
    bad = [o for o in overrides if o.startswith("-") or "=" not in o]
    if bad:
        raise DrlabInputError(
            f"unrecognized arguments: {' '.join(bad)} (config keys go as KEY=VALUE)"
        )
    return a, load_config([], overrides)


def run(argv) -> dict:
    a, cfg = parse_args(argv)
    from drlab.framework.render import backend

    info = backend.init()
    from drlab.framework.bench import machine_info
    from drlab.losses.texture import TextureTarget, shading_mse
    from drlab.runs.wrinkles.experiment import fit_options
    from drlab.runs.wrinkles.fitting import ShadingObjective, fit, torch_threads
    from drlab.runs.wrinkles.generator import GeneratorNoise
    from drlab.runs.wrinkles.microgeometry import SimParams, random_params, simulate
    from drlab.scenes.skin_patch import SkinPatch

    out = {"backend": info.variant, "threads": info.threads, "spp": a.spp, "cases": []}
    light = [0.8, 0.0, 1.5]
    lights = [light, [-0.4, 0.7, 1.6]]
    with torch_threads(1):
        from drlab.runs.wrinkles.build import build_all

        t0 = time.time()
        build = build_all(cfg.build, log=lambda m: print(f"[bench] {m}", flush=True))
        out["build"] = {
            "first_build_seconds": build.info["seconds_total_first_build"],
            "load_seconds": time.time() - t0,
            "size": cfg.build.database.size,
        }
        for res in a.res:
            sp = SkinPatch(res, spp=a.spp)
            h = simulate(SimParams(), res, seed=0)
            with torch.no_grad():
                tgt_img = sp.render(
                    simulate(SimParams(orient_u=0.0, orient_v=0.7), res, seed=1), light_pos=light
                )
            tgt = TextureTarget(tgt_img)
            parts = {"render": [], "loss": []}

            def step(i):
                with torch.no_grad():
                    t0 = time.perf_counter()
                    img = sp.render(h, light_pos=light, seed=i)
                    sync()  # (CUDA: the render's queued kernels; a no-op on the CPU)
                    t1 = time.perf_counter()
                    float(tgt.loss(img) + 0.01 * shading_mse(img, tgt_img))
                parts["render"].append(t1 - t0)
                parts["loss"].append(time.perf_counter() - t1)

            tot = _median_time(step, a.steps)
            obj = ShadingObjective(sp, [light], [tgt_img])
            ev = _median_time(lambda i: obj(np.full(11, 0.5)), max(3, a.steps // 2), warmup=1)
            case = {
                "res": res,
                "render_loss_s": tot,
                "render_s": statistics.median(parts["render"][2:]),
                "loss_s": statistics.median(parts["loss"][2:]),
                "eval_s": ev,
                "simulate_s": _median_time(lambda i: simulate(SimParams(), res, seed=i), 3, 1),
            }
            G, noise = build.generator, GeneratorNoise(1)
            obj2 = ShadingObjective(sp, lights, [tgt_img, tgt_img])

            def gstep(i):
                z = torch.tensor(SimParams().to_unit(), dtype=torch.float32, requires_grad=True)
                loss = obj2.loss_of(obj2.render_height(G(z, noise, res), seed=i))
                loss.backward()

            case["grad_step_s_2_lights"] = _median_time(gstep, max(3, a.steps // 2), 1)
            base = max(case["render_s"], 1e-12)
            case["ratios"] = {
                k: case[k] / base
                for k in ("render_loss_s", "eval_s", "simulate_s", "grad_step_s_2_lights")
            }
            out["cases"].append(case)
        first = out["cases"][0]
        out["baseline"] = {
            "what": f"one skin-patch shading render ({first['res']} px, {a.spp} spp, forward)",
            "step_s": first["render_s"],
        }
        out["ratio"] = first["ratios"]["render_loss_s"]
        if not a.no_fits:
            sp = SkinPatch(a.fit_res, spp=a.spp)
            P = random_params(np.random.default_rng(123))
            with torch.no_grad():
                tg = [sp.render(simulate(P, a.fit_res, seed=999), light_pos=l) for l in lights]
            methods = a.methods
            fits = {}
            nearest = None
            if any(m in ("nearest_neighbour", "database_pso") for m in methods):
                from drlab.runs.wrinkles.nearest import NearestNeighbour

                n = min(cfg.nn_entries, len(build.database))
                nearest = NearestNeighbour.from_maps(
                    build.database.maps[:n], build.database.z[:n], lights
                )
                fits["nearest_neighbour_index_s"] = nearest.seconds
            for m in methods:
                obj = ShadingObjective(sp, lights, tg, sim_seed=1)
                r = fit(
                    m,
                    obj,
                    a.budget,
                    **fit_options(cfg, build, nearest),
                )
                fits[m] = {
                    "seconds": r.seconds,
                    "evaluations": r.evaluations,
                    "seconds_per_evaluation": r.seconds / max(1, r.evaluations),
                    "texture_loss": obj.components(r.params)["texture_loss"],
                    "meets_20s_target": bool(r.seconds <= 20.0),
                }
            if "pso" in fits:
                for m in methods:
                    fits[m]["ratio_vs_pso"] = fits[m]["seconds"] / max(fits["pso"]["seconds"], 1e-9)
            out["fits"] = {"res": a.fit_res, "budget": a.budget, **fits}
    out["machine"] = machine_info(info.variant, info.threads)
    return out
