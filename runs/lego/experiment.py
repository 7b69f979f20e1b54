"""LeGO with CLIP-free geometric losses: `drlab run lego [--style NAME] [key=value ...] --out DIR`.

1. D_S: the cached source deformation network (framework.deformation), pretrained on the face model.
2. The exemplar: M_I = the face model at a fixed identity (neutral expression), M_T = a built-in
   style applied to it (framework.styles), or a user pair (identity_mesh= / stylized_mesh=).
3. z of M_I is fitted through the frozen D_S (Adam on the code, vertex MSE).
4. D_T = copy of D_S, fine-tuned with Adam (lr 3e-5 decaying geometrically to 1e-5) on
   w_vert L_vert + w_geo L_geo + w_in L_in + w_across L_across + w_style L_style, the
   embeddings E computed from the hierarchical 10-view renders (scenes.hierarchical_face),
   the rig jittered every step, z_s sampled every step.
5. Held-out evaluation on identities drawn far from the exemplar x expressions against the
   style's ground truth, for LeGO (D_T(z)), displacement transfer (target + M_T - M_I) and the
   source (D_S(z), unstylised). summary.json:
   {"exemplar": {"vertex_error"}, "heldout": {"cases", "lego", "displacement_transfer", "source"}}.
6. Applications: style interpolation strip and a retargeting sequence (frames + GIF).

Deviations from the seed, with reasons:
- `finetune=modulation` (default): D_T fine-tunes only a code-INDEPENDENT style modulation m(x)
  of the identity part of the displacement, D_T = D + m(x) * (D(z_s, z_e) - D(0, z_e)), m linear
  in the SIREN's shared features, initialised in closed form from the exemplar pair
  (`framework.deformation.init_modulation`, ridge `modulation_ridge`) and then fine-tuned by Adam
  on all loss terms with the seed's schedule; the hypernetwork and SIREN of D_S are unchanged.
  Reason (measured, 10 held-out identities x 3 expressions): fine-tuning the last hypernetwork
  head from ONE exemplar code is a rank-one update in code space, so far identities barely get
  the style (held-out style_error nose_chin 0.0199 / caricature 0.0255 / babyface 0.0203 vs
  transfer 0.0059 / 0.0157 / 0.0118). The seed's choice (`finetune=hyper`, whole hypernetwork)
  diverges at 3e-5; `finetune=last_head` is the previous default. The modulation encodes an
  inductive bias: a style acts on each identity's own deviation from the mean face (right for
  the built-in relative-to-mean styles, approximate for others such as `big_nose`).
- D_S size: width 256, one hidden layer (closed-form D_S error 0.0021 mean vertex distance; the
  former 128 x 2 had 0.0039, as large as the style signal itself).
- Loss weights: the seed's (80, 2e-3, 6e-3, 6e-3, 4e-3) unchanged. E here is an image-space
  vector whose per-level blocks are scaled to unit weight (|E|^2 ~ 60 for 10 views, CLIP's is
  a unit vector per view): the measured embedding losses are O(1e-2..1), so with the seed's
  weights the render terms are the same order as the vertex term (80 x O(1e-5)); see
  metrics.jsonl loss/* for the logged values.
- Default resolution 64 px per level (128 px is the bench's setting): 10 views at 64 px keep a
  step within the 20-minute budget on 2 cores.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment


@dataclass
class LegoConfig:
    seed: int = 0
    quick: bool = False
    style: str = "nose_chin"
    identity_mesh: str = ""  # user exemplar (template topology); with stylized_mesh
    stylized_mesh: str = ""
    steps: int = 150
    lr: float = 3e-5
    lr_end: float = 1e-5
    finetune: str = "modulation"  # modulation | last_head | hyper (see the module docstring)
    modulation_ridge: float = 1e-4  # ridge of the closed-form modulation init (finetune=modulation)
    w_vert: float = 80.0
    w_geo: float = 2e-3
    w_in: float = 6e-3
    w_across: float = 6e-3
    w_style: float = 4e-3
    style_variant: str = "ours"  # ours (z_e of the reference) | direct (z_e sampled)
    render_every: int = 2  # render-based losses every k steps (1: every step)
    res_part: int = 64
    res_closeup: int = 64
    res_full: int = 64
    depth: bool = False
    pyramid_levels: int = 3
    zs_scale: float = 0.8  # z_s ~ N(0, zs_scale^2) (reference: 0.8)
    ze_scale: float = 0.5  # z_e ~ N(0, ze_scale^2) for the sampled code
    width: int = 256
    hidden_layers: int = 1
    omega0: float = 6.0
    shape_code: int = 32
    expr_code: int = 16
    hyper_hidden: int = 64
    pretrain_steps: int = 100
    pretrain_seconds: float = 60.0
    pretrain_lr: float = 1e-6
    fit_steps: int = 200
    exemplar_seed: int = 5
    heldout_identities: int = 10
    heldout_expressions: int = 3
    heldout_candidates: int = 200
    interp_style: str = (
        "caricature"  # second D_T (vertex + style losses) for the blend strip; "" = D_S
    )
    interp_steps: int = 100
    interp_alphas: int = 5
    retarget_frames: int = 12
    checkpoint_every: int = 25
    self_intersection_cases: int = 30  # cases (per method) checked for self-intersections


def _quick(cfg: LegoConfig) -> LegoConfig:
    cfg.steps = min(cfg.steps, 4)
    cfg.res_part = cfg.res_closeup = cfg.res_full = min(cfg.res_full, 32)
    cfg.pretrain_seconds = 0.0
    cfg.pretrain_steps = 0
    cfg.fit_steps = min(cfg.fit_steps, 60)
    cfg.interp_steps = min(cfg.interp_steps, 10)
    cfg.interp_alphas = min(cfg.interp_alphas, 3)
    cfg.retarget_frames = min(cfg.retarget_frames, 3)
    cfg.self_intersection_cases = min(cfg.self_intersection_cases, 3)
    return cfg


def _normals_image(views, key="normals") -> np.ndarray:
    """Tile views side by side (resized to the largest height by nearest repeat) -> (H, W, 3)."""
    tiles = []
    H = max(v[key].shape[0] for v in views)
    for v in views:
        n = v[key].detach().cpu().numpy()
        m = np.abs(n).sum(-1, keepdims=True) > 0
        img = np.where(m, n * 0.5 + 0.5, 1.0).astype(np.float32)
        r = H // img.shape[0]
        tiles.append(np.repeat(np.repeat(img, r, 0), r, 1))
    return np.concatenate(tiles, 1)


def _fit_code(ds, fm, target, steps: int):
    beta = torch.zeros(fm.n_shape, requires_grad=True)
    psi = torch.zeros(fm.n_expr, requires_grad=True)
    opt = torch.optim.Adam([beta, psi], lr=0.05)
    for _ in range(steps):
        loss = ((ds(fm.template, beta, psi)[0] - target) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return beta.detach(), psi.detach()


def _make_dt(ds, fm, cfg, zs_ex, ze_ex, MT):
    """D_T = copy of D_S and the list of its fine-tuned parameters for `cfg.finetune`:
    modulation: the code-independent style modulation only (closed-form init from the exemplar,
    `framework.deformation.init_modulation`); last_head: the head of the last SIREN layer;
    hyper: the whole hypernetwork."""
    from drlab.runs.lego.deformation import fine_tune_copy, hyper_parameters, init_modulation

    dt = fine_tune_copy(ds)
    for p in dt.parameters():
        p.requires_grad_(False)
    if cfg.finetune == "modulation":
        init_modulation(dt, fm, zs_ex, ze_ex, MT, ridge=cfg.modulation_ridge)
        params = [dt.mod_w]
    elif cfg.finetune == "last_head":
        params = list(dt.heads[-1].parameters())
    else:
        params = hyper_parameters(dt)
    for p in params:
        p.requires_grad_(True)
    return dt, params


def _metrics(out, gt, out0, gt0, faces, n_si: int) -> dict:
    from drlab.framework.geometry.mesh import self_intersections
    from drlab.runs.lego.losses import flipped_fraction, mean_vertex_distance

    si = [
        len(self_intersections(out[i].numpy(), faces.numpy())) for i in range(min(n_si, len(out)))
    ]
    return {
        "style_error": float(mean_vertex_distance(out, gt)),
        "expression_error": float(mean_vertex_distance(out - out0, gt - gt0)),
        "flipped_faces": float(flipped_fraction(out, gt, faces)),
        "self_intersections": float(np.mean(si)) if si else 0.0,
    }


@experiment("lego", config=LegoConfig, flags={"--style": "style"})
def run_lego(cfg: LegoConfig, run: RunContext) -> dict:
    """LeGO: one-exemplar stylisation of a surface deformation network with geometric losses."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.runs.lego import losses as L
    from drlab.runs.lego.deformation import DeformConfig, PretrainConfig, load_or_pretrain_source
    from drlab.runs.lego.styles import ExemplarPair, get_style
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    if cfg.quick:
        cfg = _quick(cfg)
    if cfg.finetune not in ("modulation", "last_head", "hyper"):
        raise ConfigError(f"finetune must be modulation, last_head or hyper, got {cfg.finetune!r}")
    if cfg.style_variant not in ("ours", "direct"):
        raise ConfigError(f"style_variant must be ours or direct, got {cfg.style_variant!r}")
    run.seed_everything()
    t_start = time.time()
    fm = builtin_face()
    faces = fm.faces
    log = lambda s: print(f"[lego] {s}", flush=True)

    # 1. D_S (cached)
    dcfg = DeformConfig(
        width=cfg.width,
        hidden_layers=cfg.hidden_layers,
        omega0=cfg.omega0,
        shape_code=cfg.shape_code,
        expr_code=cfg.expr_code,
        hyper_hidden=cfg.hyper_hidden,
    )
    pcfg = PretrainConfig(
        steps=cfg.pretrain_steps,
        max_seconds=cfg.pretrain_seconds,
        lr=cfg.pretrain_lr,
        lr_end=cfg.pretrain_lr / 3,
    )
    ds, ds_info = load_or_pretrain_source(fm, dcfg, pcfg, log=log)
    for p in ds.parameters():
        p.requires_grad_(False)

    # 2. exemplar
    style = None
    if cfg.identity_mesh or cfg.stylized_mesh:
        if not (cfg.identity_mesh and cfg.stylized_mesh):
            raise ConfigError("a user exemplar needs both identity_mesh= and stylized_mesh=")
        pair = ExemplarPair.load(cfg.identity_mesh, cfg.stylized_mesh, fm)
        MI, MT = pair.identity, pair.stylized
        beta_ex = None
    else:
        style = get_style(cfg.style)
        g = torch.Generator().manual_seed(cfg.exemplar_seed)
        beta_ex = torch.randn(fm.n_shape, generator=g)
        MI = fm.vertices(beta_ex, torch.zeros(fm.n_expr))
        MT = style.apply(fm, beta_ex)

    # 3. z of M_I through the frozen D_S
    zs_ex, ze_ex = _fit_code(ds, fm, MI, cfg.fit_steps)
    with torch.no_grad():
        fit_err = float((ds(fm.template, zs_ex, ze_ex)[0] - MI).norm(dim=-1).mean())
    log(
        f"D_S: {ds_info.get('val_error', float('nan')):.4f} mean vertex error; "
        f"fit of M_I {fit_err:.4f}"
    )

    # 4. fine-tune D_T
    dt, params = _make_dt(ds, fm, cfg, zs_ex, ze_ex, MT)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gamma = (cfg.lr_end / cfg.lr) ** (1.0 / max(1, cfg.steps - 1))
    state = run.restore()
    if state is not None:
        dt.load_state_dict(state["dt"])
        opt.load_state_dict(state["opt"])
    scene = HierarchicalFaceScene(
        faces,
        fm.n_vertices,
        fm.pivots,
        HierarchicalFaceConfig(
            cfg.res_part, cfg.res_closeup, cfg.res_full, depth=cfg.depth, seed=cfg.seed
        ),
    )
    nv = scene.n_views
    E = lambda r: L.geometric_embedding(r, cfg.pyramid_levels)
    gen = torch.Generator().manual_seed(cfg.seed + 1000)
    t_ft = time.time()
    for step in run.steps(run.start_step, cfg.steps, desc="D_T"):
        for gp in opt.param_groups:
            gp["lr"] = cfg.lr * gamma**step
        zs = torch.randn(fm.n_shape, generator=gen) * cfg.zs_scale
        ze = torch.randn(fm.n_expr, generator=gen) * cfg.ze_scale
        out_ex = dt(fm.template, zs_ex, ze_ex)[0]
        l_vert = L.vertex_loss(out_ex, MT)
        ze_style = ze if cfg.style_variant == "direct" else ze_ex
        out_style = dt(fm.template, zs, ze_style)[0]
        l_style = L.style_loss(out_style, MT, faces)
        zero = torch.zeros(())
        l_geo = l_in = l_across = zero
        if cfg.render_every > 0 and step % cfg.render_every == 0:
            cams = scene.jittered(step)
            with torch.no_grad():
                e_T = E(scene.render(MT, seed=4 * step, cameras=cams))
                e_I = E(scene.render(MI, seed=4 * step + 1, cameras=cams))
                e_S = E(scene.render(ds(fm.template, zs, ze)[0], seed=4 * step + 2, cameras=cams))
            e_ex = E(scene.render(out_ex, seed=4 * step + 3, cameras=cams))
            out_s = dt(fm.template, zs, ze)[0]
            e_s = E(scene.render(out_s, seed=4 * step + 2, cameras=cams))
            l_geo = L.embedding_loss(e_ex, e_T, nv)
            l_in = L.in_loss(e_T, e_I, e_s, e_S, nv)
            l_across = L.across_loss(e_T, e_I, e_s, e_S, nv)
        total = (
            cfg.w_vert * l_vert
            + cfg.w_geo * l_geo
            + cfg.w_in * l_in
            + cfg.w_across * l_across
            + cfg.w_style * l_style
        )
        f = lambda t: float(t.detach())
        run.log_scalars(
            step,
            {
                "loss/vert": f(l_vert),
                "loss/geo": f(l_geo),
                "loss/in": f(l_in),
                "loss/across": f(l_across),
                "loss/style": f(l_style),
                "loss/total": f(total),
                "lr": opt.param_groups[0]["lr"],
            },
        )
        run.check_finite(step, {"total": total})
        opt.zero_grad()
        total.backward()
        run.check_finite_grads(step, {f"p{i}": p for i, p in enumerate(params)})
        opt.step()
        if (step + 1) % max(1, cfg.checkpoint_every) == 0 or step == cfg.steps - 1:
            run.checkpoint(step, {"dt": dt.state_dict(), "opt": opt.state_dict()})
    ft_seconds = time.time() - t_ft
    torch.save(
        {"state": dt.state_dict(), "net": asdict(dcfg), "z_exemplar": [zs_ex, ze_ex]},
        run.out / "dt.pt",
    )

    # 5. evaluation
    with torch.no_grad():
        ex_err = float((dt(fm.template, zs_ex, ze_ex)[0] - MT).norm(dim=-1).mean())
        summary = {"exemplar": {"vertex_error": ex_err}}
        if style is not None:
            g = torch.Generator().manual_seed(cfg.exemplar_seed + 77)
            cand = torch.randn(cfg.heldout_candidates, fm.n_shape, generator=g)
            far = cand[
                (cand - beta_ex).norm(dim=1).argsort(descending=True)[: cfg.heldout_identities]
            ]
            base_ex = [
                fm.expression(jaw_open=0.6),
                fm.expression(smile=1.0, brow_raise=0.5),
                fm.expression(pucker=0.8, eye_close=0.5),
            ]
            while len(base_ex) < cfg.heldout_expressions:
                base_ex.append(torch.randn(fm.n_expr, generator=g) * 0.5)
            exprs = torch.stack(base_ex[: cfg.heldout_expressions])
            ni, ne = len(far), len(exprs)
            B = far.repeat_interleave(ne, 0)
            P = exprs.repeat(ni, 1)
            P0 = torch.zeros_like(P)
            gt, gt0 = style.apply(fm, B, P), style.apply(fm, B, P0)
            tgt, tgt0 = fm.vertices(B, P), fm.vertices(B, P0)
            disp = MT - MI
            outs = {
                "lego": (dt(fm.template, B, P), dt(fm.template, B, P0)),
                "displacement_transfer": (tgt + disp, tgt0 + disp),
                "source": (ds(fm.template, B, P), ds(fm.template, B, P0)),
            }
            held = {"cases": int(len(B))}
            for k, (o, o0) in outs.items():
                held[k] = _metrics(o, gt, o0, gt0, faces, cfg.self_intersection_cases)
            summary["heldout"] = held
            # extra (not in summary.json's schema): LeGO's stylisation applied to the target mesh
            resid = tgt + outs["lego"][0] - outs["source"][0]
            extra = {
                "lego_residual_style_error": float(L.mean_vertex_distance(resid, gt)),
                "source_floor_style_error": float(
                    L.mean_vertex_distance(outs["source"][0] + gt - tgt, gt)
                ),
                "ds": {k: v for k, v in ds_info.items() if isinstance(v, (int, float, str, bool))},
                "fit_error": fit_err,
                "finetune_seconds": ft_seconds,
                "seconds_per_step": ft_seconds / max(1, cfg.steps - run.start_step),
                "total_seconds": time.time() - t_start,
            }
            (run.out / "extra_metrics.json").write_text(json.dumps(extra, indent=2))
        else:
            summary["heldout"] = {"cases": 0, "lego": {}, "displacement_transfer": {}, "source": {}}

        # renders through the (unjittered) rig
        rows = {
            "exemplar_identity": MI,
            "exemplar_style": MT,
            "lego_exemplar": dt(fm.template, zs_ex, ze_ex)[0],
        }
        if style is not None:
            rows.update(
                {
                    "heldout0_gt": gt[0],
                    "heldout0_lego": outs["lego"][0][0],
                    "heldout0_transfer": outs["displacement_transfer"][0][0],
                }
            )
        for name, v in rows.items():
            run.log_image(f"renders/{name}", _normals_image(scene.render(v, seed=1)))

        # 6. applications
        _applications(cfg, run, fm, ds, dt, dcfg, far[0] if style is not None else zs_ex, log)
    log(f"done in {time.time() - t_start:.0f}s")
    return summary


def _applications(cfg, run, fm, ds, dt, dcfg, beta_show, log) -> None:
    """Style interpolation strip (blend of two D_T) and a retargeting sequence (frames + GIF)."""
    from PIL import Image

    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import front_rig
    from drlab.framework.render.settings import RenderSettings
    from drlab.runs.lego import losses as L
    from drlab.runs.lego.deformation import fine_tune_copy, interpolate_state
    from drlab.runs.lego.styles import get_style

    rend = MeshRenderer(
        fm.faces.numpy(),
        fm.n_vertices,
        front_rig(96, distance=2.2, fov_deg=40),
        passes=["normals"],
        settings=RenderSettings(spp=2),
    )
    other = ds.state_dict()
    other_name = "source"
    if cfg.interp_style and cfg.interp_style != cfg.style:
        with torch.enable_grad():
            st = get_style(cfg.interp_style)
            g = torch.Generator().manual_seed(cfg.exemplar_seed)
            b = torch.randn(fm.n_shape, generator=g)
            MT2 = st.apply(fm, b)
            zs2, ze2 = _fit_code(ds, fm, fm.vertices(b, torch.zeros(fm.n_expr)), cfg.fit_steps)
            dt2, ps = _make_dt(ds, fm, cfg, zs2, ze2, MT2)
            opt = torch.optim.Adam(ps, lr=cfg.lr)
            for s in range(cfg.interp_steps):
                loss = cfg.w_vert * L.vertex_loss(dt2(fm.template, zs2, ze2)[0], MT2)
                opt.zero_grad()
                loss.backward()
                opt.step()
        other, other_name = dt2.state_dict(), cfg.interp_style
    a_state = dt.state_dict()
    net = fine_tune_copy(ds)
    tiles = []
    z_e = torch.zeros(fm.n_expr)
    for a in np.linspace(0, 1, max(2, cfg.interp_alphas)):
        net.load_state_dict(interpolate_state(other, a_state, float(a)))
        v = net(fm.template, beta_show, z_e)[0]
        tiles.append(_normals_image(rend.render(v, seed=0)))
    run.log_image(
        f"applications/interpolation_{other_name}_to_{cfg.style or 'user'}",
        np.concatenate(tiles, 1),
    )
    # retargeting: the held-out identity follows an expression sequence
    frames = []
    n = max(2, cfg.retarget_frames)
    for i in range(n):
        t = i / (n - 1)
        psi = fm.expression(
            jaw_open=0.6 * math.sin(math.pi * t),
            smile=math.sin(2 * math.pi * t) * 0.8,
            brow_raise=0.5 * t,
        )
        img = _normals_image(rend.render(dt(fm.template, beta_show, psi)[0], seed=i))
        frames.append(img)
        run.log_image(f"applications/retarget/frame_{i:03d}", img)
    gif = run.out / "images" / "applications" / "retarget.gif"
    ims = [Image.fromarray(np.round(np.clip(f, 0, 1) * 255).astype(np.uint8)) for f in frames]
    ims[0].save(gif, save_all=True, append_images=ims[1:], duration=100, loop=0)
    log(f"applications written ({gif})")
