"""NEO-3DF 3D-to-2D segment alignment: fit the 10 part offsets to a face's segment masks.

``drlab run neo3df [key=value ...] --out DIR`` (``quick=true``: a smoke run for tests/sweeps).

Per case (deterministic from ``seed`` and the case index):
1. a ground-truth face: an identity ``beta`` of the builtin face model plus per-part offsets
   along y and z of eyebrows, eyes, nose, upper lip and lower lip (the 10 numbers of the seed's
   offset regressor), blended into the face by the differentiable ARAP with the cotangent
   Laplacian (`runs.neo3df.part_blend.PartBlend`: part vertices are handles, the skin is solved);
2. its target: the rendered segment coverage, as is (``clean``), Gaussian-blurred (``blur``:
   a parser's soft probabilities) or blurred + smooth label noise + argmax (``noise``: a
   parser's hard label map with ragged borders), cycling through ``target_kinds``;
3. the start: the same identity with zero offsets;
4. the fit: Adam on the 10 offsets minimising the soft IoU loss (``losses.silhouette``) between
   the rendered segments (`scenes.face_segments.FaceSegments`, projective boundary gradients)
   and the target, both Gaussian-blurred with a width annealed to ``blur_end`` (a wider basin
   first), coarse resolution first; the ARAP blend uses the combinatorial Laplacian while
   fitting and the cotangent one for the final result, as in the seed;
5. evaluation: hard IoU per segment (and the mean) of the final render against the clean
   ground-truth segments (``iou_*``; ``iou_*_vs_target`` against what the fit saw), RMS offset
   error over the 10 numbers (model units; the face is ~1.1 wide).

Writes per case ``images/caseNN/{umi_before,umi_after}.png`` (union-minus-intersection maps
vs the ground truth with the IoU printed, NEO-3DF Fig. 3), segment renders
``render_{gt,target,before,after}.png`` (+ ``after_segments.exr``), the target as a label PNG +
camera JSON (``target_labels.png``, ``camera.json``: the external-target format of
`scenes.face_segments.load_target`), ``result.json``; ``metrics.jsonl`` (one record per step);
and ``summary.json`` (means over cases).

External target: ``target_png=FILE target_camera=FILE.json`` fits one case to that label map
(identity ``beta`` zero, no offset ground truth: IoU is measured against the given target).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import List

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment

TARGET_KINDS = ("clean", "blur", "noise")


@dataclass
class Neo3dfConfig:
    seed: int = 0
    quick: bool = False
    cases: int = 6
    target_kinds: List[str] = field(default_factory=lambda: ["clean", "blur", "noise"])
    steps: int = 40  # Adam steps per case
    lr: float = 0.005  # offsets, model units per step (Adam)
    lr_end: float = 0.05  # final lr as a fraction of lr (cosine decay)
    res: int = 224  # the seed's 224 px frontal view
    coarse_res: int = 112  # first `coarse_frac` of the steps at this resolution (0: off)
    coarse_frac: float = 0.6
    fov_deg: float = 22.0
    distance: float = 3.0
    elevation_deg: float = 0.0
    spp: int = 2  # primal samples per pixel while fitting
    sppp: int = 1  # projective samples per pixel (boundary gradients)
    eval_spp: int = 16  # ground truth / evaluation renders
    blur_start: float = 3.0  # loss blur sigma at the start, pixels of `res`
    blur_end: float = 0.5  # ... and from `blur_frac` of the steps on
    blur_frac: float = 0.7
    identity_scale: float = 0.7  # beta ~ N(0, identity_scale^2)
    offset_max_y: float = 0.035  # |offset| in [offset_min_frac, 1] * max (model units)
    offset_max_z: float = 0.03
    offset_min_frac: float = 0.4
    reach: float = 0.6  # y offsets also <= reach * the part's height (reachable)
    anchor_radius: float = 0.25  # skin this far from every part stays put (0: all skin free)
    arap_iters: int = 2
    target_blur_px: float = 1.5  # blur of the `blur` and `noise` targets
    target_noise: float = 0.2  # amplitude of the `noise` targets' label noise
    target_png: str = ""  # external target (label PNG) ...
    target_camera: str = ""  # ... and its camera JSON (drlab render manifest format)
    checkpoint_every: int = 20


def _validate(cfg: Neo3dfConfig) -> None:
    bad = [k for k in cfg.target_kinds if k not in TARGET_KINDS]
    if bad or not cfg.target_kinds:
        raise ConfigError(f"target_kinds: unknown {bad} (use {', '.join(TARGET_KINDS)})")
    if cfg.cases < 1 or cfg.steps < 1:
        raise ConfigError("cases and steps must be >= 1")
    if bool(cfg.target_png) != bool(cfg.target_camera):
        raise ConfigError("give both target_png and target_camera (or neither)")
    if cfg.coarse_res and cfg.coarse_res > cfg.res:
        raise ConfigError(f"coarse_res {cfg.coarse_res} must be <= res {cfg.res}")


def _effective(cfg: Neo3dfConfig) -> dict:
    """Settings after `quick` (a ~1 minute smoke run)."""
    e = dict(
        cases=cfg.cases,
        steps=cfg.steps,
        res=cfg.res,
        coarse_res=cfg.coarse_res,
        eval_spp=cfg.eval_spp,
        lr=cfg.lr,
    )
    if cfg.quick:
        e.update(
            cases=min(cfg.cases, 2),
            steps=min(cfg.steps, 8),
            res=min(cfg.res, 96),
            coarse_res=0,
            eval_spp=min(cfg.eval_spp, 4),
            lr=max(cfg.lr, 0.006),
        )
    if cfg.target_png:
        e["cases"] = 1
    return e


def _sample_offsets(gen: torch.Generator, cfg: Neo3dfConfig, part_y: dict, parts) -> torch.Tensor:
    """(5, 2) ground-truth offsets with reachable magnitudes and no part crossing another."""
    ext = {p: part_y[p][1] - part_y[p][0] for p in parts}
    pairs = [
        (a, b)
        for a, b in (("eyebrows", "eyes"), ("nose", "upper_lip"), ("upper_lip", "lower_lip"))
        if a in parts and b in parts
    ]
    for _ in range(200):
        u = torch.rand(len(parts), 2, generator=gen)
        sign = torch.where(torch.rand(len(parts), 2, generator=gen) < 0.5, -1.0, 1.0)
        mag = cfg.offset_min_frac + (1 - cfg.offset_min_frac) * u
        ymax = torch.tensor([min(cfg.offset_max_y, cfg.reach * ext[p]) for p in parts])
        off = torch.stack(
            [sign[:, 0] * mag[:, 0] * ymax, sign[:, 1] * mag[:, 1] * cfg.offset_max_z], 1
        )
        k = {p: i for i, p in enumerate(parts)}
        ok = all(
            (part_y[a][0] + off[k[a], 0]) - (part_y[b][1] + off[k[b], 0])
            >= 0.5 * (part_y[a][0] - part_y[b][1])
            for a, b in pairs
        )
        if ok:
            return off
    return off * 0.5


def _downsample(masks: torch.Tensor, res_hw) -> torch.Tensor:
    if tuple(masks.shape[-2:]) == tuple(res_hw):
        return masks
    return torch.nn.functional.interpolate(masks[None], size=tuple(res_hw), mode="area")[0]


def _iou_dict(names, iou) -> dict:
    return {n: float(v) for n, v in zip(names, iou)}


@experiment("neo3df", config=Neo3dfConfig)
def run_neo3df(cfg: Neo3dfConfig, run: RunContext) -> dict:
    """Fit the 10 NEO-3DF part offsets (y, z of five parts) by soft IoU through ARAP + segments."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.imaging.files import write_exr, write_png_preview
    from drlab.losses.silhouette import hard_iou, mean_iou, soft_iou_loss, write_umi_png
    from drlab.runs.neo3df.part_blend import PARTS, PartBlend, offset_names
    from drlab.scenes.face_segments import (
        FaceSegments,
        default_camera,
        gaussian_blur,
        load_target,
        parser_like,
        save_target,
    )

    _validate(cfg)
    eff = _effective(cfg)
    n_cases, steps, res = eff["cases"], eff["steps"], eff["res"]
    run.seed_everything()
    t_start = time.time()
    fm = builtin_face()
    names = tuple(fm.label_names)
    external = None
    if cfg.target_png:
        external = load_target(cfg.target_png, cfg.target_camera, label_names=names)
        camera = external.camera
    else:
        camera = default_camera(res, cfg.distance, cfg.fov_deg, elevation_deg=cfg.elevation_deg)
    full_hw = (camera.height, camera.width)
    fit_full = FaceSegments(fm, camera, spp=cfg.spp, sppp=cfg.sppp)
    coarse = None
    if eff["coarse_res"] and eff["coarse_res"] < camera.width and cfg.coarse_frac > 0:
        ch = max(8, round(camera.height * eff["coarse_res"] / camera.width))
        coarse = FaceSegments(
            fm, camera.with_resolution(eff["coarse_res"], ch), spp=cfg.spp, sppp=cfg.sppp
        )
    evaluator = FaceSegments(fm, camera, spp=eff["eval_spp"], sppp=1)
    blend = PartBlend(fm, PARTS, anchor_radius=cfg.anchor_radius, iters=cfg.arap_iters)
    T = fm.template
    part_y = {
        p: (
            float(T[fm.labels == names.index(p), 1].min()),
            float(T[fm.labels == names.index(p), 1].max()),
        )
        for p in PARTS
    }
    onames = offset_names(PARTS)
    n_coarse = int(round(cfg.coarse_frac * steps)) if coarse is not None else 0
    n_blur = max(1, int(round(cfg.blur_frac * steps)))

    def render_eval(V, seed):
        with torch.no_grad():
            return evaluator.render(V, seed=seed)

    def make_case(c: int) -> dict:
        gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + 7919 * c + 1)
        if external is not None:
            rest = fm.vertices()
            target = external.masks
            return dict(kind="external", rest=rest, gt_off=None, gt=target, target=target)
        beta, _ = fm.sample_codes(1, generator=gen, scale=cfg.identity_scale)
        rest = fm.vertices(beta[0]).detach()
        gt_off = _sample_offsets(gen, cfg, part_y, PARTS)
        with torch.no_grad():
            gt_v = blend.deform(rest.double(), gt_off.double(), laplacian="cotangent").float()
        gt = render_eval(gt_v, seed=10_000 + c)
        kind = cfg.target_kinds[c % len(cfg.target_kinds)]
        if kind == "clean":
            target = gt
        elif kind == "blur":
            target = parser_like(gt, blur_px=cfg.target_blur_px * res / 224)
        else:
            target = parser_like(
                gt,
                blur_px=cfg.target_blur_px * res / 224,
                noise=cfg.target_noise,
                noise_scale_px=3.0 * res / 224,
                generator=gen,
            )
        return dict(kind=kind, rest=rest, gt_off=gt_off, gt=gt, target=target, gt_vertices=gt_v)

    def offset_err(off, gt_off):
        if gt_off is None:
            return None, None, None
        d = (off.detach() - gt_off).double()
        return (
            float(d.pow(2).mean().sqrt()),
            float(d[:, 0].pow(2).mean().sqrt()),
            float(d[:, 1].pow(2).mean().sqrt()),
        )

    def seg_hw(masks):  # (L,H,W) -> (H,W,L) numpy
        return masks.detach().permute(1, 2, 0).cpu().numpy()

    state = run.restore()
    results: list = list(state["results"]) if state else []
    resume_off = state.get("offsets") if state else None
    resume_opt = state.get("opt") if state else None
    case_id, case, offsets, opt, before = -1, None, None, None, None

    def lr_at(s):
        f = s / max(1, steps - 1)
        return eff["lr"] * (cfg.lr_end + (1 - cfg.lr_end) * 0.5 * (1 + math.cos(math.pi * f)))

    for gstep in run.steps(run.start_step, n_cases * steps, desc="fit"):
        c, s = divmod(gstep, steps)
        if c != case_id:
            case_id, t_case = c, time.time()
            case = make_case(c)
            cdir = run.out / "images" / f"case{c:02d}"
            cdir.mkdir(parents=True, exist_ok=True)
            gt_hard = case["gt"]
            start_v = case["rest"]
            pred0 = render_eval(start_v, seed=20_000 + c)
            before = dict(
                iou=hard_iou(pred0, gt_hard),
                miou=float(mean_iou(pred0, gt_hard)),
                iou_t=hard_iou(pred0, case["target"]),
                miou_t=float(mean_iou(pred0, case["target"])),
                err=offset_err(torch.zeros(len(PARTS), 2), case["gt_off"]),
            )
            write_umi_png(cdir / "umi_before.png", pred0, gt_hard, names, scale=2)
            write_png_preview(cdir / "render_before.png", seg_hw(pred0), "segments")
            write_png_preview(cdir / "render_gt.png", seg_hw(case["gt"]), "segments")
            write_png_preview(cdir / "render_target.png", seg_hw(case["target"]), "segments")
            save_target(
                cdir / "target_labels.png", cdir / "camera.json", case["target"], camera, names
            )
            targets = {full_hw: case["target"]}
            if coarse is not None:
                targets[coarse.shape] = _downsample(case["target"], coarse.shape)
            offsets = torch.zeros(len(PARTS), 2, requires_grad=True)
            opt = torch.optim.Adam([offsets], lr=eff["lr"])
            if resume_off is not None and s > 0:
                with torch.no_grad():
                    offsets.copy_(torch.as_tensor(resume_off))
                opt.load_state_dict(resume_opt)
            resume_off = resume_opt = None
        scene = coarse if s < n_coarse else fit_full
        hw = scene.shape
        sigma = cfg.blur_start + (cfg.blur_end - cfg.blur_start) * min(1.0, s / n_blur)
        sigma_px = sigma * hw[1] / 224.0
        for g in opt.param_groups:
            g["lr"] = lr_at(s)
        V = blend.deform(case["rest"], offsets, laplacian="combinatorial")
        pred = scene.render(V, seed=gstep + 1)
        tgt = targets[hw]
        loss = soft_iou_loss(gaussian_blur(pred, sigma_px), gaussian_blur(tgt, sigma_px))
        run.check_finite(gstep, {"soft_iou": loss})
        opt.zero_grad()
        loss.backward()
        run.check_finite_grads(gstep, {"offsets": offsets})
        opt.step()
        rec = {
            "case": c,
            "loss/soft_iou": float(loss.detach()),
            "fit/blur_px": sigma_px,
            "fit/res": hw[1],
            "fit/lr": lr_at(s),
            "fit/miou_vs_target": float(mean_iou(pred.detach(), tgt)),
        }
        err = offset_err(offsets, case["gt_off"])
        if err[0] is not None:
            rec["offsets/rms_error"] = err[0]
        for n, v in zip(onames, offsets.detach().flatten().tolist()):
            rec[f"offsets/{n}"] = v
        if s == steps - 1:
            with torch.no_grad():
                Vf = blend.deform(
                    case["rest"].double(), offsets.detach().double(), laplacian="cotangent"
                ).float()
            pred1 = render_eval(Vf, seed=30_000 + c)
            gt_hard = case["gt"]
            iou1, miou1 = hard_iou(pred1, gt_hard), float(mean_iou(pred1, gt_hard))
            iou1_t, miou1_t = (
                hard_iou(pred1, case["target"]),
                float(mean_iou(pred1, case["target"])),
            )
            err1 = offset_err(offsets, case["gt_off"])
            cdir = run.out / "images" / f"case{c:02d}"
            write_umi_png(cdir / "umi_after.png", pred1, gt_hard, names, scale=2)
            write_png_preview(cdir / "render_after.png", seg_hw(pred1), "segments")
            write_exr(cdir / "after_segments.exr", seg_hw(pred1), list(names))
            r = {
                "case": c,
                "kind": case["kind"],
                "iou_before": _iou_dict(names, before["iou"]),
                "iou_after": _iou_dict(names, iou1),
                "miou_before": before["miou"],
                "miou_after": miou1,
                "miou_before_vs_target": before["miou_t"],
                "miou_after_vs_target": miou1_t,
                "iou_after_vs_target": _iou_dict(names, iou1_t),
                "target_miou_vs_gt": float(mean_iou(case["target"], gt_hard)),
                "offset_error_before": before["err"][0],
                "offset_error_after": err1[0],
                "offset_error_y_before": before["err"][1],
                "offset_error_y_after": err1[1],
                "offset_error_z_before": before["err"][2],
                "offset_error_z_after": err1[2],
                "offsets_fit": dict(zip(onames, offsets.detach().flatten().tolist())),
                "offsets_gt": None
                if case["gt_off"] is None
                else dict(zip(onames, case["gt_off"].flatten().tolist())),
                "seconds": time.time() - t_case,
            }
            (cdir / "result.json").write_text(json.dumps(r, indent=2))
            results.append(r)
            rec.update({"eval/miou_before": before["miou"], "eval/miou_after": miou1})
            if err1[0] is not None:
                rec.update(
                    {
                        "eval/offset_error_before": before["err"][0],
                        "eval/offset_error_after": err1[0],
                    }
                )
        run.log_scalars(gstep, rec)
        if s == steps - 1:
            run.checkpoint(gstep, {"results": results})
        elif cfg.checkpoint_every > 0 and (s + 1) % cfg.checkpoint_every == 0:
            run.checkpoint(
                gstep,
                {"results": results, "offsets": offsets.detach().clone(), "opt": opt.state_dict()},
            )

    # drop the last autograd graph (it holds ARAP factors) before the solver cache goes
    V = pred = loss = None
    from drlab.framework.geometry.arap import clear_cache

    clear_cache()

    def mean(key):
        vals = [r[key] for r in results if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    def mean_iou_dict(key):
        return {n: float(np.mean([r[key][n] for r in results])) for n in names}

    return {
        "cases": len(results),
        "iou_before": mean_iou_dict("iou_before"),
        "iou_after": mean_iou_dict("iou_after"),
        "miou_before": mean("miou_before"),
        "miou_after": mean("miou_after"),
        "offset_error_before": mean("offset_error_before"),
        "offset_error_after": mean("offset_error_after"),
        "offset_error_y_before": mean("offset_error_y_before"),
        "offset_error_y_after": mean("offset_error_y_after"),
        "offset_error_z_before": mean("offset_error_z_before"),
        "offset_error_z_after": mean("offset_error_z_after"),
        "miou_before_vs_target": mean("miou_before_vs_target"),
        "miou_after_vs_target": mean("miou_after_vs_target"),
        "target_kinds": [r["kind"] for r in results],
        "per_case": [
            {
                k: r[k]
                for k in (
                    "case",
                    "kind",
                    "miou_before",
                    "miou_after",
                    "offset_error_before",
                    "offset_error_after",
                )
            }
            for r in results
        ],
        "steps_per_case": steps,
        "res": camera.width,
        "seconds": time.time() - t_start,
    }
