"""Render benchmark: forward+backward seconds per step of the hierarchical rig.

    drlab bench render --json FILE [--res 64,128,256] [--sizes 13,26,52] [--spp 4] [--steps 5]
                       [--no-baseline]

Cases: 10 views (4 part, 3 close-up, 3 full), passes normals+mask, `spp` samples per pixel,
the built-in face at ~1k / ~4k / ~16k vertices. `step_s` is the median of `--steps` warm steps
(after 2 warm-up steps that compile kernels) of render + a scalar loss + backward to the torch
vertices. The `baseline` entry times, in the same run, the naive loop of separate Mitsuba passes
per view (an `aov` render for normals and a `prb_projective` render with `spp` passed, which
overrides sppc/sppp) for the 128 px / ~4k vertex case, and reports the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from drlab.framework.render import backend


def _time_steps(step, steps: int, warmup: int = 2) -> dict:
    fw, bw = [], []
    for i in range(warmup + steps):
        f, b = step(i)
        if i >= warmup:
            fw.append(f)
            bw.append(b)
    tot = [a + b for a, b in zip(fw, bw)]
    return {
        "step_s": statistics.median(tot),
        "forward_s": statistics.median(fw),
        "backward_s": statistics.median(bw),
        "steps": steps,
    }


def bench_bridge(model, res: int, spp: int, sppp: int, steps: int) -> dict:
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import HierarchicalRigConfig, hierarchical_rig
    from drlab.framework.render.settings import RenderSettings

    pivots = {k: v.numpy() for k, v in model.pivots.items()}
    cfg = HierarchicalRigConfig(res, res, res)
    rng = np.random.default_rng(0)
    r = MeshRenderer(
        model.faces.numpy(),
        model.template.shape[0],
        hierarchical_rig(pivots, cfg),
        ["normals", "mask"],
        settings=RenderSettings(spp=spp, sppp=sppp),
    )
    base = model.template.clone()

    def step(i):
        v = base.clone().requires_grad_(True)
        cams = hierarchical_rig(pivots, cfg, rng)
        t0 = time.perf_counter()
        out = r.render(v, seed=i, cameras=cams)
        loss = sum(o["mask"].mean() + (o["normals"] * o["normals"].detach()).mean() for o in out)
        t1 = time.perf_counter()
        loss.backward()
        return t1 - t0, time.perf_counter() - t1

    return _time_steps(step, steps)


def bench_naive(model, res: int, spp: int, steps: int) -> dict:
    """Separate Mitsuba passes per view: aov normals + prb_projective mask (spp passed)."""
    import drjit as dr
    import mitsuba as mi

    from drlab.framework.render.mitsuba_objects import mesh_object, sensor_dict
    from drlab.framework.render.rigs import HierarchicalRigConfig, hierarchical_rig

    pivots = {k: v.numpy() for k, v in model.pivots.items()}
    cams = hierarchical_rig(pivots, HierarchicalRigConfig(res, res, res))
    v0 = model.template.numpy()
    f = model.faces.numpy()
    sensors = {f"cam{i}": sensor_dict(c, spp) for i, c in enumerate(cams)}
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
    s_aov = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "nn:sh_normal"},
            "mesh": mesh_object("mesh", v0, f, None, {"type": "diffuse"}, None),
            **sensors,
        }
    )
    s_mask = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "prb_projective", "max_depth": 1, "sppi": 0},
            "mesh": mesh_object(
                "mesh",
                v0,
                f,
                None,
                black,
                {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            ),
            **sensors,
        }
    )
    pa, pm = mi.traverse(s_aov), mi.traverse(s_mask)

    @dr.wrap(source="torch", target="drjit")
    def render(v):
        pa["mesh.vertex_positions"] = v.array
        pm["mesh.vertex_positions"] = v.array
        pa.update()
        pm.update()
        outs = []
        for i in range(len(cams)):
            outs.append(mi.render(s_aov, pa, sensor=i, spp=spp, seed=i, seed_grad=i + 100).array)
            outs.append(mi.render(s_mask, pm, sensor=i, spp=spp, seed=i, seed_grad=i + 100).array)
        return mi.TensorXf(dr.concat(outs))

    def step(i):
        v = model.template.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = render(v)
        loss = out.mean()
        t1 = time.perf_counter()
        loss.backward()
        return t1 - t0, time.perf_counter() - t1

    return _time_steps(step, steps)


def run(argv) -> dict:
    p = argparse.ArgumentParser(prog="drlab bench render")
    p.add_argument("--res", default="64,128,256")
    p.add_argument(
        "--sizes", default="13,26,52", help="face model subdivisions (~1k, ~4k, ~16k vertices)"
    )
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--sppp", type=int, default=1)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--no-baseline", action="store_true")
    a = p.parse_args(argv)
    info = backend.init()
    from drlab.framework.faces.builtin import builtin_face

    cases = []
    for sub in (int(s) for s in a.sizes.split(",")):
        model = builtin_face(sub)
        for res in (int(r) for r in a.res.split(",")):
            t = bench_bridge(model, res, a.spp, a.sppp, a.steps)
            case = {
                "res": res,
                "views": 10,
                "verts": int(model.template.shape[0]),
                "passes": ["normals", "mask"],
                "spp": a.spp,
                "sppp": a.sppp,
                **t,
            }
            print(
                f"res {res:4d} verts {case['verts']:6d}: {t['step_s']:.3f} s/step "
                f"(forward {t['forward_s']:.3f}, backward {t['backward_s']:.3f})",
                flush=True,
            )
            cases.append(case)
    result = {"variant": info.variant, "threads": info.threads, "cases": cases}
    if not a.no_baseline:
        model = builtin_face(26)
        naive = bench_naive(model, 128, a.spp, a.steps)
        ours = next((c for c in cases if c["res"] == 128 and abs(c["verts"] - 4000) < 1500), None)
        result["baseline"] = {
            "what": "naive loop: aov normals + prb_projective mask per view, spp passed",
            "res": 128,
            "verts": int(model.template.shape[0]),
            **naive,
            "speedup": (naive["step_s"] / ours["step_s"]) if ours else None,
        }
        print(f"naive baseline 128 px: {naive['step_s']:.3f} s/step", flush=True)
    return result
