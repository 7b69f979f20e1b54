"""Render benchmark: forward+backward seconds per step of the hierarchical rig, as ratios.

    drlab bench render --json FILE [--res 64,128,256] [--sizes 13,26,52] [--spp 4] [--steps 5]
                       [--no-baseline] [--no-compile-count] [--noise]

Cases: 10 views (4 part, 3 close-up, 3 full) re-jittered every step (as LeGO's rig), passes
normals+mask, `spp` samples per pixel, the built-in face at ~1k / ~4k / ~16k vertices, the mask's
silhouette gradient by edge sampling (the default). `step_s` is the median of `--steps` warm
steps (after 2 warm-up steps) of render + a scalar loss + backward to the torch vertices.

In-run baselines for the 128 px / ~4k vertex case, their steps interleaved with ours so that both
see the same moments of the machine's load. Load still does not slow them alike: the naive loop
launches ~202 kernels a step against our 16, so each waits more often for a busy core, and its
ratio grows with the load (probe 62, stop 47: 7.5x, 13.8x, 19.1x in three runs at load 4-7,
against 9.3x on a quiet machine); compare ratios measured at similar load:
- `baseline`: the naive loop of separate Mitsuba passes per view (an `aov` render for normals
  and a `prb_projective` render with `spp` passed, which overrides sppc/sppp), fixed rig;
  `speedup` = its step / ours.
- `projective`: drlab with `boundary="projective"` (Mitsuba's projective integrator per view for
  the mask's gradient); `edge_speedup` = its step / ours.

`compile_count`: kernels COMPILED per step (a miss of the process's kernel cache; with an empty
disk cache in a fresh subprocess, so disk hits cannot hide them) for the same 10-view 128 px
render + backward with the rig jittered every step, for both boundary estimators (0 after the
first steps). `--noise`: relative standard deviation over seeds of a few directional derivatives
of a mask loss, edge sampling vs projective (what a speed-up costs in gradient noise).
`machine`: cores, variant, Dr.Jit/torch threads, GPU name, load average.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from drlab.framework.bench import machine_info
from drlab.framework.render import backend


def _time_interleaved(steps_fns: dict, steps: int, warmup: int = 2) -> dict:
    """Median forward/backward/total seconds of each named step function, their steps
    interleaved (a, b, a, b, ...) after `warmup` rounds."""
    rec = {k: ([], []) for k in steps_fns}
    for i in range(warmup + steps):
        for name, step in steps_fns.items():
            f, b = step(i)
            if i >= warmup:
                rec[name][0].append(f)
                rec[name][1].append(b)
    out = {}
    for name, (fw, bw) in rec.items():
        tot = [a + b for a, b in zip(fw, bw)]
        out[name] = {
            "step_s": statistics.median(tot),
            "forward_s": statistics.median(fw),
            "backward_s": statistics.median(bw),
            "steps": steps,
        }
    return out


def bridge_step(model, res: int, spp: int, sppp: int, boundary: str = "edge", seed: int = 0):
    """A step function (i -> (forward s, backward s)) of drlab's renderer, rig jittered."""
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import HierarchicalRigConfig, hierarchical_rig
    from drlab.framework.render.settings import RenderSettings

    pivots = {k: v.numpy() for k, v in model.pivots.items()}
    cfg = HierarchicalRigConfig(res, res, res)
    rng = np.random.default_rng(seed)
    r = MeshRenderer(
        model.faces.numpy(),
        model.template.shape[0],
        hierarchical_rig(pivots, cfg),
        ["normals", "mask"],
        settings=RenderSettings(spp=spp, sppp=sppp, boundary=boundary),
    )
    base = model.template.clone().to(r.device)

    def step(i):
        v = base.clone().requires_grad_(True)
        cams = hierarchical_rig(pivots, cfg, rng)
        t0 = time.perf_counter()
        out = r.render(v, seed=i, cameras=cams)
        loss = sum(o["mask"].mean() + (o["normals"] * o["normals"].detach()).mean() for o in out)
        float(loss.detach())  # the forward is done (a GPU synchronises here)
        t1 = time.perf_counter()
        loss.backward()
        float(v.grad.sum())
        return t1 - t0, time.perf_counter() - t1

    return step


def naive_step(model, res: int, spp: int):
    """Separate Mitsuba passes per view: aov normals + prb_projective mask (spp passed)."""
    import drjit as dr
    import mitsuba as mi
    import torch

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

    base = model.template.to(backend.torch_device(), torch.float32)

    def step(i):
        v = base.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = render(v)
        loss = out.mean()
        float(loss.detach())
        t1 = time.perf_counter()
        loss.backward()
        float(v.grad.sum())
        return t1 - t0, time.perf_counter() - t1

    return step


_COUNT_SCRIPT = """
import json, sys
from drlab.framework.bench import machine_info
from drlab.framework.render import backend
backend.init()
import drjit as dr
from drlab.framework.bench.render import bridge_step
from drlab.framework.faces.builtin import builtin_face
res, spp, sppp, steps = (int(x) for x in sys.argv[1:5])
out = {}
for boundary in ("edge", "projective"):
    step = bridge_step(builtin_face(26), res, spp, sppp, boundary)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    counts = []
    for i in range(steps):
        dr.kernel_history_clear()
        step(i)
        jit = [h for h in dr.kernel_history() if h["type"] == dr.KernelType.JIT]
        counts.append({"launched": len(jit), "compiled": sum(not h["cache_hit"] for h in jit),
                       "disk_hits": sum(bool(h.get("cache_disk")) for h in jit)})
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    out[boundary] = counts
print(json.dumps(out))
"""


def compile_count(res: int, spp: int, sppp: int, steps: int = 6) -> dict:
    """Kernels compiled per step with an empty Dr.Jit kernel cache (fresh subprocess)."""
    with tempfile.TemporaryDirectory(prefix="drlab-drjit-cache-") as cache:
        env = {**os.environ, "DRJIT_CACHE_DIR": cache}
        cmd = [sys.executable, "-c", _COUNT_SCRIPT, str(res), str(spp), str(sppp), str(steps)]
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["failed"])[-1]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    return {
        "what": "kernels compiled per step (cache misses; empty disk cache), rig jittered",
        "res": res,
        **{
            b: {
                "compiled_per_step": [c["compiled"] for c in counts],
                "launched_per_step": [c["launched"] for c in counts],
                "disk_hits": sum(c["disk_hits"] for c in counts),
                "compiled_after_warmup": sum(c["compiled"] for c in counts[2:]),
            }
            for b, counts in out.items()
        },
    }


def gradient_noise(model, res: int, spp: int, seeds: int = 6) -> dict:
    """Relative std over seeds of 4 random directional derivatives of a weighted mask loss."""
    import torch

    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import HierarchicalRigConfig, hierarchical_rig
    from drlab.framework.render.settings import RenderSettings

    pivots = {k: v.numpy() for k, v in model.pivots.items()}
    cams = hierarchical_rig(pivots, HierarchicalRigConfig(res, res, res), np.random.default_rng(1))
    g = torch.Generator().manual_seed(0)
    w = [
        torch.nn.functional.interpolate(
            torch.rand(1, 1, 4, 4, generator=g), size=(res, res), mode="bilinear"
        )[0].permute(1, 2, 0)
        for _ in cams
    ]
    dirs = torch.randn(4, *model.template.shape, generator=g)
    out = {}
    for name, st in (
        ("edge", RenderSettings(spp=spp)),
        ("projective_sppp1", RenderSettings(spp=spp, boundary="projective", sppp=1)),
    ):
        r = MeshRenderer(model.faces.numpy(), len(model.template), cams, ["mask"], settings=st)
        ds = []
        for s in range(seeds):
            v = model.template.clone().to(r.device).requires_grad_(True)
            out_ = r.render(v, seed=s)
            sum((wi.to(r.device) * o["mask"]).sum() for wi, o in zip(w, out_)).backward()
            ds.append((dirs * v.grad.cpu()).sum((1, 2)).numpy())
        ds = np.array(ds)
        out[name] = {
            "mean": ds.mean(0).tolist(),
            "rel_std": (ds.std(0) / np.abs(ds.mean(0))).tolist(),
        }
    return out


#: the ranges every option is checked against before the bench starts: `drlab render`'s for
#: pixels and samples, builtin_face's minimum subdivisions (8; 256 is ~400k vertices)
RES_RANGE, SPP_RANGE, SIZE_RANGE, STEPS_RANGE = (4, 4096), (1, 4096), (8, 256), (1, 10000)


def parse_args(argv):
    """The bench's options, each checked (a one-line `DrlabInputError` naming it, before any
    work): an unknown option is refused rather than ignored, so a typo never times the
    default case under the user's name for it."""
    from drlab.framework.cli.args import ArgumentParser, int_list, int_range

    p = ArgumentParser(prog="drlab bench render", description="Render benchmark (see its doc).")
    p.add_argument("--res", type=int_list(*RES_RANGE), default="64,128,256", help="pixels per side")
    p.add_argument(
        "--sizes",
        type=int_list(*SIZE_RANGE),
        default="13,26,52",
        help="face model subdivisions (~1k, ~4k, ~16k vertices)",
    )
    p.add_argument("--spp", type=int_range(*SPP_RANGE), default=4, help="samples per pixel")
    # sppp 0 would give the projective estimator no silhouette samples: nothing to time
    p.add_argument(
        "--sppp", type=int_range(*SPP_RANGE), default=1, help="projective baselines' sppp"
    )
    p.add_argument("--steps", type=int_range(*STEPS_RANGE), default=5, help="timed steps")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--no-compile-count", action="store_true")
    p.add_argument("--noise", action="store_true", help="also measure gradient noise")
    return p.parse_args(list(argv))


def run(argv) -> dict:
    a = parse_args(argv)
    info = backend.init()
    from drlab.framework.faces.builtin import builtin_face

    result = {
        "bench": "render",
        "machine": machine_info(info.variant, info.threads),
        "variant": info.variant,  # (also in machine; kept for older readers)
        "threads": info.threads,
        "cases": [],
    }
    ref = None
    for sub in a.sizes:
        model = builtin_face(sub)
        for res in a.res:
            fns = {"ours": bridge_step(model, res, a.spp, a.sppp)}
            is_ref = res == 128 and abs(model.template.shape[0] - 4000) < 1500
            if is_ref and not a.no_baseline:
                fns["naive"] = naive_step(model, res, a.spp)
                fns["projective"] = bridge_step(model, res, a.spp, a.sppp, "projective")
            t = _time_interleaved(fns, a.steps)
            ours = t["ours"]
            case = {
                "res": res,
                "views": 10,
                "verts": int(model.template.shape[0]),
                "passes": ["normals", "mask"],
                "boundary": "edge",
                "spp": a.spp,
                **ours,
            }
            print(
                f"res {res:4d} verts {case['verts']:6d}: {ours['step_s']:.3f} s/step "
                f"(forward {ours['forward_s']:.3f}, backward {ours['backward_s']:.3f})",
                flush=True,
            )
            result["cases"].append(case)
            if "naive" in t:
                ref = case
                result["baseline"] = {
                    "what": "naive loop: aov normals + prb_projective mask per view, spp passed",
                    "res": res,
                    "verts": case["verts"],
                    **t["naive"],
                    "speedup": t["naive"]["step_s"] / ours["step_s"],
                }
                result["projective"] = {
                    "what": "drlab, boundary='projective' (sppp as given), same jittered rig",
                    "sppp": a.sppp,
                    **t["projective"],
                    "edge_speedup": t["projective"]["step_s"] / ours["step_s"],
                }
                print(
                    f"  in-run: naive loop {t['naive']['step_s']:.3f} s/step "
                    f"({result['baseline']['speedup']:.2f}x), projective "
                    f"{t['projective']['step_s']:.3f} s/step "
                    f"({result['projective']['edge_speedup']:.2f}x)",
                    flush=True,
                )
    if ref is None and not a.no_baseline:
        result["baseline"] = {"what": "no 128 px / ~4k vertex case in --res/--sizes"}
    if not a.no_compile_count:
        result["compile_count"] = compile_count(128, a.spp, a.sppp)
        cc = result["compile_count"]
        print(f"  compiled kernels per step (empty cache): {json.dumps(cc)}", flush=True)
    if a.noise:
        result["gradient_noise"] = gradient_noise(builtin_face(26), 128, a.spp)
    result["machine"]["loadavg_1min_end"] = os.getloadavg()[0]
    return result
