"""LeGO fine-tuning step benchmark: seconds per D_T step (10 views, 128 px per level by default).

    drlab bench lego --json FILE [--res 128] [--steps 3] [--width 256] [--no-baseline]
                     [--sections N] [--memory-steps 2000] [--support-mask 0.05]
                     [--shared-space vertex] [--shared-lr-scale 4]

One step = what `runs/lego/experiment.py` does on a render step (`train.make_terms`): D_T on
the exemplar code, on `style_codes` sampled identities and on a sampled code (one batched call;
the output layer's RBF part a sparse product), D_S likewise without grad; the five renders
(M_T, M_I and D_S(z_s) forward only, D_T(z_ex) and D_T(z_s) differentiable) through one rig with
their rays cast once (`HierarchicalFaceScene.render_many`); the embeddings of the fixed three
and of the two as one batch each; all five loss terms, the three render terms reading one set of
per-block dot products (`losses.render_term_dots`) (`forward_s`); then
backward + Adam on the fine-tuned subset (`--finetune`, the run's default output_head, or
hyper), its steps confined to the exemplar's support as the run's are (`--support-mask`,
default 0.05) and its shared bias trained as a per-vertex displacement as the run's is
(`--shared-space vertex`, `--shared-lr-scale 4`; `backward_s`). D_S is the
closed-form initialisation (no training: the bench times a step, not a network). Reported: the
median over `--steps` timed steps after one warm-up step (kernel compilation).

In-run baseline: one `drlab bench render` step (10 views, normals + mask, 4 spp, the built-in
face, forward + backward) at the same resolution, timed in the same process, interleaved with
ours; `ratio` = step_s / baseline step_s. Target (issue 13): ratio <= 2 (`meets_target`; null
with `--no-baseline`). Absolute times differ by machine; the ratio is what compares.
`--sections N`: N more steps (after the timed ones) with the step's parts timed (`sections`:
median seconds of the hidden features, D_T and D_S, the renders, the embedding, the rest of
`make_terms`, the losses, the backward and the optimiser step).
`renders_only` (interleaved too): the step's five renders and the two differentiable ones'
backward without the networks, embedding and losses, as a ratio to the same baseline and as
a share of the step: the floor of `ratio` that no change outside the renderer can lower.
"""

from __future__ import annotations

import os
import time

from drlab.framework.render.backend import sync

TARGET_RATIO = 2.0  # issue 13: one D_T step <= 2x one render-bench step


def _rss_mb() -> float:
    """Current resident set size (VmRSS) of this process in MB (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def renders_only_step(fm, ds, scene_cfg, MI, MT):
    """A step function (i -> (forward s, backward s)) of what a LeGO step renders and nothing
    else: the five meshes through the step's jittered rig and seed (`train.make_terms`), the
    two differentiable ones (leaf tensors near M_I) with a loss on their normals and masks and
    its backward. It measures the renders' share of a step: the part of the issue-13 ratio that
    no change to the networks, embedding or losses can remove."""
    import torch

    from drlab.scenes.hierarchical_face import HierarchicalFaceScene

    scene = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, scene_cfg)
    gen = torch.Generator().manual_seed(11)
    with torch.no_grad():
        zs, ze = torch.randn(1, fm.n_shape, generator=gen), torch.zeros(1, fm.n_expr)
        MS0 = ds(fm.template, zs, ze)[0]

    def step(i):
        # D_S(z_s) and the two differentiable meshes move at every step, as in a LeGO step, so
        # their BVHs are rebuilt (the renderer skips the rebuild for unchanged vertices)
        MS = MS0 + 1e-3 * torch.randn(MS0.shape, generator=gen)
        moving = [
            (MI + 1e-3 * torch.randn(MI.shape, generator=gen)).requires_grad_(True)
            for _ in range(2)
        ]
        t0 = time.perf_counter()
        meshes = [(MT.detach(), "M_T"), (MI.detach(), "M_I"), (MS, 0)]
        meshes += [(moving[0], "D_T(z_ex)"), (moving[1], "D_T(z_s)")]
        renders = scene.render_many(meshes, seed=2 * int(i) + 1, cameras=scene.jittered(i))
        loss = sum(v["normals"].square().mean() + v["mask"].mean() for r in renders[3:] for v in r)
        sync()
        t1 = time.perf_counter()
        loss.backward()
        sync()
        return t1 - t0, time.perf_counter() - t1

    return step


class _SectionTimer:
    """Wall seconds per named part of a LeGO step, by wrapping the objects the step calls
    (instance attributes and forward hooks: `train.make_terms` itself is untouched). Parts:
    hidden (D_T's hidden SIREN features), dt / ds (their forward passes, hidden features
    excluded where they were passed in), renders (`scene.render_many`), embedding
    (`embed.many`); the caller times losses, backward and the optimiser step."""

    PARTS = ("hidden", "dt", "ds", "renders", "embedding")

    def __init__(self, dt, ds, scene, embed):
        self.t = dict.fromkeys(self.PARTS, 0.0)
        self._undo = []
        for obj, attr, part in (
            (dt, "hidden_features", "hidden"),
            (scene, "render_many", "renders"),
            (embed, "many", "embedding"),
        ):
            if hasattr(obj, attr):
                self._wrap(obj, attr, part)
        for net, part in ((dt, "dt"), (ds, "ds")):
            start = {}

            def pre(mod, args, start=start):
                start["t"] = time.perf_counter()

            def post(mod, args, out, start=start, part=part):
                self.t[part] += time.perf_counter() - start["t"]

            h1, h2 = net.register_forward_pre_hook(pre), net.register_forward_hook(post)
            self._undo += [h1.remove, h2.remove]

    def _wrap(self, obj, attr, part):
        fn = getattr(obj, attr)

        def timed(*args, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self.t[part] += time.perf_counter() - t0

        setattr(obj, attr, timed)
        self._undo.append(lambda: delattr(obj, attr))

    def take(self) -> dict:
        """The parts' seconds since the last call, and reset them."""
        out, self.t = self.t, dict.fromkeys(self.PARTS, 0.0)
        return out

    def close(self) -> None:
        for undo in self._undo:
            undo()


def parse_args(argv):
    """The bench's options, each checked before anything is built (a one-line
    `DrlabInputError` naming it); an unknown option is refused rather than ignored."""
    from drlab.framework.bench.render import RES_RANGE, STEPS_RANGE
    from drlab.framework.cli.args import ArgumentParser, float_range, int_range

    ap = ArgumentParser(prog="drlab bench lego", description="LeGO step benchmark (see its doc).")
    ap.add_argument("--res", type=int_range(*RES_RANGE), default=128, help="pixels per level")
    ap.add_argument("--steps", type=int_range(*STEPS_RANGE), default=3, help="timed steps")
    ap.add_argument("--width", type=int_range(1, 65536), default=256, help="network width")
    ap.add_argument("--style-codes", type=int_range(1, 1024), default=2)
    ap.add_argument("--finetune", default="output_head", choices=("output_head", "hyper"))
    ap.add_argument(
        "--support-mask",
        type=float_range(0.0),
        default=0.05,
        help="the run's support_mask (0: plain Adam steps; needs --finetune output_head)",
    )
    ap.add_argument(
        "--shared-space",
        default="vertex",
        choices=("rbf", "vertex"),
        help="the run's shared_space (vertex: the shared bias as a per-vertex displacement)",
    )
    ap.add_argument(
        "--shared-lr-scale",
        type=float_range(0.0, lo_open=True),
        default=4.0,
        help="the run's shared_lr_scale",
    )
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument(
        "--sections",
        type=int_range(0),
        default=0,
        help="also run this many steps with each part of the step timed (`sections` in the JSON)",
    )
    ap.add_argument(
        "--memory-steps",
        type=int_range(0),
        default=0,
        help="also run this many steps and report the RSS growth (issue 13: 2000 steps)",
    )
    return ap.parse_args(list(argv))


def run(argv) -> dict:
    a = parse_args(argv)
    import torch

    from drlab.framework.bench import machine_info
    from drlab.framework.bench.render import _time_interleaved, bridge_step
    from drlab.framework.render import backend

    binfo = backend.init()
    from types import SimpleNamespace

    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.lab.registry import resolve_losses
    from drlab.runs.lego.deformation import (
        DeformConfig,
        fine_tune_copy,
        least_squares_init,
        make_network,
        parameter_digest,
    )
    from drlab.runs.lego.experiment import DEFAULT_LOSSES
    from drlab.runs.lego.losses import GeometricEmbedding, style_weights
    from drlab.runs.lego.styles import get_style
    from drlab.runs.lego.train import (
        at_centres,
        make_optimizer,
        make_terms,
        masked_step,
        support_step_masks,
        support_weights,
        weighted_terms,
    )
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face()
    torch.manual_seed(0)  # the network's initialisation: the same D_T step in every run
    ds = make_network(fm, DeformConfig(width=a.width))
    # Householder QR: this un-pretrained D_S only has to be a fixed one (the same bits on every
    # run; SVD took 30 s of 2 cores, pivoted QR gave other bits run to run)
    least_squares_init(ds, fm, n_samples=2000, driver="qr")
    for p in ds.parameters():
        p.requires_grad_(False)
    dt = fine_tune_copy(ds, a.finetune)
    # the run's optimiser and parametrisation (experiment.finetune)
    opt, params, delta = make_optimizer(dt, 0.01, a.shared_space, a.shared_lr_scale, 1e-3, 1e-8)
    beta = torch.randn(fm.n_shape, generator=torch.Generator().manual_seed(5))
    MI = fm.vertices(beta)
    MT = get_style("caricature").apply(fm, beta)
    z_ex = (beta, torch.zeros(fm.n_expr))
    style_w = style_weights(MT, MI, fm.faces, 0.035)  # the run's 2-degree mask
    masks = {}
    if a.support_mask > 0 and a.finetune == "output_head":  # the run's support-confined steps
        sup = at_centres(support_weights(MT, MI, a.support_mask), fm.template, dt.centres)
        masks = support_step_masks(dt, sup, delta)

    scene = HierarchicalFaceScene(
        fm.faces, fm.n_vertices, fm.pivots, HierarchicalFaceConfig(a.res, a.res, a.res)
    )
    embed = GeometricEmbedding(3, 8)
    terms_cfg = resolve_losses(DEFAULT_LOSSES)
    cfg = SimpleNamespace(
        style_codes=a.style_codes, zs_scale=0.8, ze_scale=0.5, style_variant="ours"
    )
    gen = torch.Generator().manual_seed(0)

    def timed_step(i) -> list:
        """One run step (`make_terms`, the weighted terms, backward, the masked Adam step);
        returns the clock before each of the four parts and after the last."""
        t = [time.perf_counter()]
        terms = make_terms(cfg, fm, ds, dt, scene, embed, MI, MT, z_ex, i, gen, True, style_w)
        sync()  # (CUDA: the queued kernels belong to this part; a no-op on the CPU)
        t.append(time.perf_counter())
        total = sum(weighted_terms(terms, terms_cfg).values())
        sync()
        t.append(time.perf_counter())
        opt.zero_grad()
        total.backward()
        sync()
        t.append(time.perf_counter())
        masked_step(opt, masks)
        sync()
        t.append(time.perf_counter())
        return t

    def lego_step(i):
        t = timed_step(i)
        return t[2] - t[0], t[4] - t[2]

    fns = {"lego": lego_step}
    if not a.no_baseline:  # one `drlab bench render` step, interleaved with ours
        fns["render"] = bridge_step(fm, a.res, spp=4, sppp=1)
        fns["renders_only"] = renders_only_step(fm, ds, scene.cfg, MI, MT)
    cpu0 = os.times()
    timed = _time_interleaved(fns, a.steps, warmup=1)
    f, b = timed["lego"]["forward_s"], timed["lego"]["backward_s"]
    cpu1 = os.times()
    rss = []
    for k in range(a.memory_steps):  # same loop, nothing timed: RSS only
        timed_step(a.steps + 1 + k)
        if k in (min(50, a.memory_steps - 1), a.memory_steps - 1):
            rss.append(_rss_mb())
    sections = None
    if a.sections:  # after the timed steps, so the wrappers never touch `step_s`
        import statistics

        timer = _SectionTimer(dt, ds, scene, embed)
        rows = []
        for k in range(a.sections):
            t0, t1, t2, t3, t4 = timed_step(a.steps + 1 + a.memory_steps + k)
            row = timer.take()
            row["make_terms_other"] = (t1 - t0) - sum(row.values())
            row.update(losses=t2 - t1, backward=t3 - t2, optimizer=t4 - t3, total=t4 - t0)
            rows.append(row)
        timer.close()
        sections = {n: statistics.median(r[n] for r in rows) for n in rows[0]}
        sections["steps"] = a.sections
    out = {
        "benchmark": "lego",
        "views": scene.n_views,
        "res": a.res,
        "width": a.width,
        "style_codes": a.style_codes,
        "finetune": a.finetune,
        "support_mask": a.support_mask if masks else 0.0,
        "shared_space": a.shared_space,
        "trained_parameters": int(sum(p.numel() for p in params)),
        "steps": a.steps,
        "forward_s": f,
        "backward_s": b,
        "step_s": f + b,
        "cpu_s_per_step_incl_baseline": (cpu1.user + cpu1.system - cpu0.user - cpu0.system)
        / (a.steps + 1),
        "target_ratio": TARGET_RATIO,
        "meets_target": None,
        "dt_digest": parameter_digest(dt),
        "threads": binfo.threads,
        "variant": binfo.variant,
        "load_average": list(os.getloadavg()),
        "machine": machine_info(binfo.variant, binfo.threads),
    }
    if sections is not None:
        out["sections"] = sections
    if a.memory_steps:
        out["memory"] = {
            "steps": a.memory_steps,
            "rss_mb_at_step_50": rss[0],
            "rss_mb_at_end": rss[-1],
            "growth_mb": rss[-1] - rss[0],
            "target_growth_mb": 50.0,
        }
    if not a.no_baseline:
        out["baseline"] = {"what": "drlab bench render step (10 views, normals+mask, 4 spp)"}
        out["baseline"].update(timed["render"])
        out["ratio"] = out["step_s"] / timed["render"]["step_s"]
        floor = timed["renders_only"]
        out["renders_only"] = {
            "what": "the step's five renders alone (M_T, M_I, D_S(z) forward only; two "
            "differentiable meshes, normals + mask, with their backward): no network, "
            "embedding or loss",
            **floor,
            "ratio": floor["step_s"] / timed["render"]["step_s"],
            "share_of_step": floor["step_s"] / out["step_s"],
        }
        out["meets_target"] = bool(out["ratio"] <= TARGET_RATIO)
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(sys.argv[1:]), indent=2))
