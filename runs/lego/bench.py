"""LeGO fine-tuning step benchmark: seconds per D_T step (10 views, 128 px per level by default).

    drlab bench lego --json FILE [--res 128] [--steps 3] [--width 256] [--finetune modulation]

One step = what `runs/lego/experiment.py` does on a render step: D_T on the exemplar code and on a
sampled
code, the no-grad renders of M_T, M_I and D_S(z_s), the two differentiable renders, the
embeddings and all five loss terms (`forward_s`), then backward + Adam (`backward_s`).
Reported: median over `--steps` timed steps after one warm-up step (kernel compilation).
Target: <= 0.6 s per step on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import time


def run(argv) -> dict:
    ap = argparse.ArgumentParser(prog="drlab bench lego")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--finetune", default="modulation", choices=("modulation", "last_head"))
    ap.add_argument("--json", default=None)
    a = ap.parse_args(list(argv))
    import torch

    from drlab.framework.render import backend

    binfo = backend.init()
    from drlab.framework.faces.builtin import builtin_face
    from drlab.runs.lego import losses as L
    from drlab.runs.lego.deformation import (
        DeformConfig,
        HyperSiren,
        fine_tune_copy,
        init_modulation,
        least_squares_init,
    )
    from drlab.runs.lego.styles import get_style
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face()
    ds = HyperSiren(fm.n_shape, fm.n_expr, DeformConfig(width=a.width))
    least_squares_init(ds, fm, n_samples=2000)
    for p in ds.parameters():
        p.requires_grad_(False)
    dt = fine_tune_copy(ds)
    for p in dt.parameters():
        p.requires_grad_(False)
    beta = torch.randn(fm.n_shape)
    MI = fm.vertices(beta)
    MT = get_style("nose_chin").apply(fm, beta)
    z0, e0 = beta, torch.zeros(fm.n_expr)
    if a.finetune == "modulation":  # the run's default: code-independent style modulation
        init_modulation(dt, fm, z0, e0, MT)
        params = [dt.mod_w]
    else:
        params = list(dt.heads[-1].parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=3e-5)
    scene = HierarchicalFaceScene(
        fm.faces, fm.n_vertices, fm.pivots, HierarchicalFaceConfig(a.res, a.res, a.res)
    )
    fw, bw = [], []
    for step in range(a.steps + 1):
        t0 = time.perf_counter()
        zs, ze = torch.randn(fm.n_shape) * 0.8, torch.randn(fm.n_expr) * 0.5
        cams = scene.jittered(step)
        out_ex = dt(fm.template, z0, e0)[0]
        with torch.no_grad():
            eT = L.geometric_embedding(scene.render(MT, seed=step, cameras=cams))
            eI = L.geometric_embedding(scene.render(MI, seed=step, cameras=cams))
            eS = L.geometric_embedding(
                scene.render(ds(fm.template, zs, ze)[0], seed=step, cameras=cams)
            )
        out_s = dt(fm.template, zs, ze)[0]
        e_ex = L.geometric_embedding(scene.render(out_ex, seed=step, cameras=cams))
        e_s = L.geometric_embedding(scene.render(out_s, seed=step, cameras=cams))
        total = (
            80 * L.vertex_loss(out_ex, MT)
            + 2e-3 * L.embedding_loss(e_ex, eT)
            + 6e-3 * L.in_loss(eT, eI, e_s, eS)
            + 6e-3 * L.across_loss(eT, eI, e_s, eS)
            + 4e-3 * L.style_loss(dt(fm.template, zs, e0)[0], MT, fm.faces)
        )
        t1 = time.perf_counter()
        opt.zero_grad()
        total.backward()
        opt.step()
        t2 = time.perf_counter()
        if step > 0:
            fw.append(t1 - t0)
            bw.append(t2 - t1)
    f, b = statistics.median(fw), statistics.median(bw)
    return {
        "benchmark": "lego",
        "views": scene.n_views,
        "res": a.res,
        "width": a.width,
        "finetune": a.finetune,
        "steps": a.steps,
        "forward_s": f,
        "backward_s": b,
        "step_s": f + b,
        "target_step_s": 0.6,
        "meets_target": (f + b) <= 0.6,
        "threads": binfo.threads,
        "variant": binfo.variant,
    }


if __name__ == "__main__":
    import json
    import sys

    res = run(sys.argv[1:])
    print(json.dumps(res, indent=2))
