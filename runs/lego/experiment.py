"""LeGO with CLIP-free geometric losses: `drlab run lego --style NAME|zoo [key=value] --out DIR`.

1. D_S (`deformation.py`): hypernetwork -> SIREN, trained by Adam on sampled (identity,
   expression) codes of the face model with vertex AND surface-point targets for a fixed number
   of steps, cached by a hash of its config and the face model; its held-out reconstruction
   error is reported (`ds` in extra_metrics.json).
2. The exemplar pair: M_I = the face model at `exemplar_seed`'s identity (neutral), M_T = a style
   of the zoo applied to it (`styles.py`, `zoo.py`), or a user pair (identity_mesh= /
   stylized_mesh=; no held-out ground truth then).
3. z_ex of M_I is fitted through the frozen D_S (`deformation.fit_code`).
4. D_T = a copy of D_S whose hypernetwork (`finetune`) is fine-tuned by Adam (lr 1e-3 decaying
   geometrically to 3.3e-4, the code-dependent part at `code_lr_scale` x lr; the seed's 3e-5 ->
   1e-5 over 2,000 steps is runs/lego/full.yaml, see docs/lego.md) on sum_k w_k L_k over the
   `losses:` dict (registered terms lego_vert, lego_geo, lego_in, lego_across, lego_style;
   `losses.py`), the embeddings computed from the 10-view hierarchical renders of the
   registered scene `scene` (jittered every step).
   No closed-form stylisation is involved.
5. Held-out evaluation (`evaluate.py`): `heldout_identities` random identities, neutral and under
   `heldout_expressions` expressions; methods lego, displacement_transfer, modulation (the
   closed-form baseline, `baselines.py`), source.
   summary.json of one style: {"exemplar": {"vertex_error"}, "heldout": {"cases", "lego",
   "displacement_transfer", "modulation", "source"}}; of `--style zoo`: {"styles": {NAME: that},
   "mean": {METHOD: {metric: value}}} (the mean over the zoo styles; the old styles are extra
   rows, not in the mean). extra_metrics.json: D_S, timings, raw network errors, diagnostics.
6. Applications (one style): a style interpolation strip and a retargeting sequence.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Dict, List

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment
from drlab.runs.lego import losses as _losses  # noqa: F401  (registers the lego_* loss terms)

DEFAULT_LOSSES = {
    "lego_vert": 80.0,
    "lego_geo": 2e-3,
    "lego_in": 6e-4,
    "lego_across": 6e-4,
    "lego_style": 4e-3,
}


@dataclass
class LegoConfig:
    seed: int = 0
    """Seed of the sampled codes, the rig jitter and the render sampling."""
    quick: bool = False
    """Smoke run for tests: a tiny D_S, 3 D_T steps at 32 px, 2 held-out identities."""
    style: str = "no_nose"
    """A style name (runs/lego/styles.py; `zoo` runs every style of zoo_styles)."""
    zoo_styles: List[str] = field(default_factory=list)
    """Styles of `style=zoo` (empty: the zoo, then the old styles as extra rows)."""
    identity_mesh: str = ""
    """User exemplar M_I (the face model's topology); needs stylized_mesh, no held-out metrics."""
    stylized_mesh: str = ""
    """User exemplar M_T (the face model's topology), with identity_mesh."""
    scene: str = "hierarchical_face"
    """Registered scene rendering the views (builder(faces, n_vertices, pivots, config))."""
    losses: Dict[str, float] = field(default_factory=lambda: dict(DEFAULT_LOSSES))
    """Eq. 9: {registered loss name: weight} (seed A weights, L_in / L_across at a tenth of
    them: docs/lego.md; 0 switches a term off)."""
    steps: int = 150
    """D_T Adam steps (the seed's full run: 2000, runs/lego/full.yaml)."""
    finetune: str = "output_head"
    """What D_T fine-tunes: output_head (the hypernetwork head of the SIREN output layer,
    code-dependent), hyper (the whole hypernetwork, as the reference) or output_weights."""
    lr: float = 3e-4
    """D_T Adam learning rate at step 0 (seed: 3e-5, which leaves M_T unfitted here)."""
    lr_end: float = 1e-4
    """... decayed geometrically to this at the last step (seed: 1e-5)."""
    code_lr_scale: float = 0.01
    """Adam lr of the code-dependent parameters (the heads' weights A_l, encoders) relative to
    lr; the heads' biases a_l (the style every code shares) get lr. One exemplar pins down only
    the sum W(z_ex); at equal rates Adam puts half of it into A_l f(z_ex), which reaches other
    codes with the signs of f(z_ex) (noise), so the code-dependent part is left to the
    sampled-code terms (L_in, L_across, L_style), which see many codes."""
    adam_eps: float = 1e-4
    """Adam's epsilon for D_T (torch: 1e-8); above the tiny gradients of far-away output
    coefficients, so they are not moved by lr per step (docs/lego.md)."""
    shared_space: str = "rbf"
    """How the output head's shared (code-independent) RBF bias is parametrised while D_T trains:
    rbf (its coefficients, as D_S has them) or vertex (the displacement it adds at each RBF
    centre, i.e. each template vertex with rbf_centres=-1; deformation.py: add_vertex_bias):
    the same function class, but L_vert is diagonal in it (docs/lego.md)."""
    shared_lr_scale: float = 1.0
    """Adam lr of the vertex-space shared bias (shared_space=vertex) relative to lr (the run's
    config: 4, so the exemplar's 0.1-0.2 displacements are reached in 150 steps: Adam moves an
    entry by at most about its lr a step)."""
    support_mask: float = 0.0
    """> 0: D_T may change only where the exemplar pair differs. Every Adam step of the output
    head's rows weighing centre k's RBF is scaled by min(1, |M_T - M_I|_k / (support_mask x
    max |M_T - M_I|)); its rows of the SIREN features and the output bias (which move every
    point) are frozen (train.support_step_masks; docs/lego.md). 0: off."""
    exemplar_projection: bool = False
    """With shared_space=vertex: after the last Adam step, add the exemplar's remaining residual
    M_T' - D_T(z_ex) to the shared displacement delta (train.project_exemplar), so D_T(z_ex)
    meets the exemplar exactly. L_vert is diagonal in delta, so this is L_vert's own minimiser
    over delta with every other parameter fixed (the seed's soft L_vert at infinite weight for
    the shared part); what the sampled-code terms taught the code-dependent weights is kept."""
    sampled_shared_grad: bool = True
    """With shared_space=vertex: whether the sampled codes' terms also train the shared
    displacement (false: only the exemplar's L_vert / L_geo do; the sampled codes train the
    code-dependent weights)."""
    style_variant: str = "ours"
    """ours: L_style on D_T([z_s; z_e of the reference]); direct: z_e sampled too (seed C.2)."""
    style_mask_angle: float = 2.0
    """L_style compares a sampled face's normals with M_T's only where the exemplar pair's
    normals differ (weight min(1, |n_T - n_I| / angle), angle in degrees) and with D_S's at the
    same code elsewhere; 0: the seed's unmasked form, which pulls every sampled identity's
    normals to the exemplar's (measured: held-out error 0.0042 vs 0.00034 without L_style)."""
    style_codes: int = 2
    """Sampled identities per step in L_style."""
    code_anchor: bool = False
    """The code-dependent change of the output head acts on f(z) - f(z_ex) (deformation.py:
    anchor_output_head): at the exemplar's code only the shared biases move D_T, so L_vert's one
    exemplar cannot leak into the code-dependent weights and those learn from the sampled-code
    terms alone. Needs finetune output_head or output_weights."""
    exemplar_frame: str = "ds"
    """The exemplar pair D_T is trained on. ds: re-expressed through the frozen D_S,
    M_I' = D_S(z_ex), M_T' = D_S(z_ex) + (M_T - M_I), so D_T(z_ex) - D_S(z_ex) is trained
    towards the style's own displacement and D_S's reconstruction error at the exemplar
    (0.0001-0.0002) is not learned as part of the style and carried to every target; mesh: the
    pair as given (the seed's form: L_vert = |D_T(z_ex) - M_T|^2)."""
    render_every: int = 1
    """Render (L_geo, L_in, L_across) every k-th step; 0 never."""
    res_part: int = 64
    """Pixels of the 4 part views."""
    res_closeup: int = 64
    """Pixels of the 3 close-up views."""
    res_full: int = 64
    """Pixels of the 3 full views."""
    pyramid_levels: int = 3
    """Gaussian-pyramid levels of the embedding (blocks per view)."""
    embed_channels: int = 8
    """Random filters per pyramid level of the embedding."""
    zs_scale: float = 0.8
    """Sampled identity codes ~ N(0, zs_scale^2) (reference: 0.8)."""
    ze_scale: float = 0.5
    """Sampled expression codes ~ N(0, ze_scale^2) (jaw_open, eye_close one-sided)."""
    width: int = 256
    """D_S / D_T SIREN width."""
    hidden_layers: int = 1
    """D_S / D_T SIREN hidden layers."""
    omega0: float = 6.0
    """SIREN frequency."""
    first_bound: float = 1.0
    """First SIREN layer weights ~ U(-b, b)."""
    rank: int = 32
    """Rank of the hypernetwork head of each width x width SIREN tensor."""
    rbf_centres: int = -1
    """Gaussian RBFs of the template point fed to the output layer: -1 one per template vertex
    (a local basis fine enough for sculpted styles), k > 0 k centres by farthest-point
    sampling, 0 a plain SIREN."""
    rbf_sigma: float = 0.02
    """Width of those RBFs (normalised units)."""
    shape_code: int = 32
    """Identity encoder width of the hypernetwork."""
    expr_code: int = 16
    """Expression encoder width of the hypernetwork."""
    hyper_hidden: int = 64
    """Hypernetwork hidden width."""
    pretrain_steps: int = 300
    """D_S Adam steps (fixed; no wall-clock budget)."""
    pretrain_lr: float = 1e-5
    """D_S Adam learning rate at step 0."""
    pretrain_lr_end: float = 2e-6
    """D_S Adam learning rate at the last step."""
    pretrain_batch: int = 8
    """D_S codes per step."""
    pretrain_points: int = 1024
    """D_S vertices per code and step (plus as many surface samples)."""
    fit_steps: int = 100
    """Adam steps fitting a mesh's code through D_S (after a least-squares start)."""
    exemplar_seed: int = 5
    """Seed of the exemplar identity M_I."""
    heldout_seed: int = 77
    """Seed of the held-out identities (random draws, independent of the exemplar)."""
    heldout_identities: int = 10
    """Held-out identities, drawn at random (neutral: style_error)."""
    heldout_expressions: int = 3
    """Expressions per held-out identity (expression_error)."""
    self_intersection_cases: int = 20
    """Held-out cases per method checked for self-intersections."""
    modulation_ridge: float = 1e-4
    """Ridge of the closed-form `modulation` baseline."""
    interp_style: str = "caricature"
    """Second D_T for the interpolation strip (fine-tuned with L_vert only); '' = D_S."""
    interp_steps: int = 100
    """Adam steps of that second D_T."""
    interp_alphas: int = 5
    """Tiles of the interpolation strip."""
    retarget_frames: int = 12
    """Frames of the retargeting sequence."""
    checkpoint_every: int = 50
    """D_T steps between checkpoints."""
    log_grads_every: int = 100
    """Steps between per-term gradient-norm diagnostics (metrics.jsonl grad/*); 0 never."""

    def __post_init__(self):
        from drlab.runs.lego.styles import STYLES

        def bad(key, value, problem):
            raise ConfigError(f"{key}={value}: {problem}")

        user = bool(self.identity_mesh or self.stylized_mesh)
        if user and not (self.identity_mesh and self.stylized_mesh):
            bad(
                "identity_mesh",
                self.identity_mesh,
                "a user exemplar needs both identity_mesh= and stylized_mesh=",
            )
        if not user and self.style != "zoo" and self.style not in STYLES:
            bad("style", self.style, f"unknown style; styles: {', '.join(STYLES)}, zoo")
        for s in self.zoo_styles:
            if s not in STYLES:
                bad("zoo_styles", s, f"unknown style; styles: {', '.join(STYLES)}")
        if self.finetune not in ("hyper", "output_head", "output_weights"):
            bad("finetune", self.finetune, "must be hyper, output_head or output_weights")
        if self.shared_space not in ("rbf", "vertex"):
            bad("shared_space", self.shared_space, "must be rbf or vertex")
        if self.shared_space == "vertex" and self.finetune == "output_weights":
            bad(
                "shared_space",
                self.shared_space,
                "vertex trains the shared bias, which finetune=output_weights freezes: "
                "use shared_space=rbf or finetune output_head",
            )
        if self.exemplar_projection and self.shared_space != "vertex":
            bad(
                "exemplar_projection",
                self.exemplar_projection,
                "projects onto the vertex-space shared displacement: needs shared_space=vertex",
            )
        if self.shared_space == "vertex" and self.rbf_centres == 0:
            bad(
                "shared_space",
                self.shared_space,
                "vertex needs RBF centres (rbf_centres -1 or > 0): "
                "use shared_space=rbf with rbf_centres=0",
            )
        if self.style_variant not in ("ours", "direct"):
            bad("style_variant", self.style_variant, "must be ours or direct")
        if self.code_anchor and self.finetune == "hyper":
            bad("code_anchor", self.code_anchor, "needs finetune output_head or output_weights")
        if self.support_mask < 0 or not math.isfinite(self.support_mask):
            bad("support_mask", self.support_mask, "must be finite and >= 0")
        if self.support_mask > 0 and self.finetune == "hyper":
            bad(
                "support_mask",
                self.support_mask,
                "confines the output head only: use finetune output_head or output_weights, "
                "or support_mask=0 with finetune=hyper",
            )
        if self.exemplar_frame not in ("ds", "mesh"):
            bad("exemplar_frame", self.exemplar_frame, "must be ds or mesh")
        for k in (
            "lr",
            "lr_end",
            "adam_eps",
            "code_lr_scale",
            "shared_lr_scale",
            "pretrain_lr",
            "pretrain_lr_end",
            "zs_scale",
            "ze_scale",
            "omega0",
        ):
            v = getattr(self, k)
            if not (v > 0 and math.isfinite(v)):
                bad(k, v, "must be > 0")
        for k in (
            "steps",
            "res_part",
            "res_closeup",
            "res_full",
            "pyramid_levels",
            "embed_channels",
            "width",
            "shape_code",
            "expr_code",
            "hyper_hidden",
            "pretrain_batch",
            "pretrain_points",
            "style_codes",
            "heldout_identities",
            "heldout_expressions",
            "interp_alphas",
            "retarget_frames",
            "checkpoint_every",
        ):
            v = getattr(self, k)
            if not v > 0:
                bad(k, v, "must be > 0")
        if self.rbf_centres < -1:
            bad("rbf_centres", self.rbf_centres, "must be -1 (every vertex), 0 or > 0")
        if not (self.style_mask_angle >= 0 and math.isfinite(self.style_mask_angle)):
            bad("style_mask_angle", self.style_mask_angle, "must be >= 0 (degrees)")
        if not self.rbf_sigma > 0:
            bad("rbf_sigma", self.rbf_sigma, "must be > 0")
        for k in (
            "hidden_layers",
            "rank",
            "pretrain_steps",
            "fit_steps",
            "render_every",
            "interp_steps",
            "self_intersection_cases",
            "log_grads_every",
        ):
            v = getattr(self, k)
            if v < 0:
                bad(k, v, "must be >= 0")
        for name, w in self.losses.items():
            if not (math.isfinite(float(w)) and float(w) >= 0):
                bad(f"losses.{name}", w, "weights must be finite and >= 0")
        if not any(float(w) > 0 for w in self.losses.values()):
            bad("losses", dict(self.losses), "at least one weight must be > 0")
        if self.interp_style and self.interp_style not in STYLES:
            bad("interp_style", self.interp_style, "unknown style")


def _quick(cfg: LegoConfig) -> LegoConfig:
    cfg.steps = min(cfg.steps, 3)
    cfg.res_part = cfg.res_closeup = cfg.res_full = min(cfg.res_full, 32)
    cfg.width, cfg.rank, cfg.hyper_hidden = min(cfg.width, 32), min(cfg.rank, 4), 16
    cfg.shape_code = cfg.expr_code = 8
    cfg.rbf_centres = 128 if cfg.rbf_centres < 0 else min(cfg.rbf_centres, 128)
    cfg.pretrain_steps = min(cfg.pretrain_steps, 3)
    cfg.pretrain_points = min(cfg.pretrain_points, 64)
    cfg.fit_steps = min(cfg.fit_steps, 10)
    cfg.heldout_identities = min(cfg.heldout_identities, 2)
    cfg.heldout_expressions = min(cfg.heldout_expressions, 3)
    cfg.self_intersection_cases = min(cfg.self_intersection_cases, 2)
    cfg.interp_steps = min(cfg.interp_steps, 2)
    cfg.interp_alphas = min(cfg.interp_alphas, 3)
    cfg.retarget_frames = min(cfg.retarget_frames, 3)
    return cfg


def deform_config(cfg: LegoConfig):
    """The network architecture: LegoConfig's fields of the same names as DeformConfig's."""
    from dataclasses import fields

    from drlab.runs.lego.deformation import DeformConfig

    return DeformConfig(**{f.name: getattr(cfg, f.name) for f in fields(DeformConfig)})


def pretrain_config(cfg: LegoConfig):
    from drlab.runs.lego.deformation import PretrainConfig

    return PretrainConfig(
        steps=cfg.pretrain_steps,
        batch=cfg.pretrain_batch,
        points=cfg.pretrain_points,
        lr=cfg.pretrain_lr,
        lr_end=cfg.pretrain_lr_end,
        ls_samples=2000 if cfg.quick else 12000,
    )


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


def _save_torch(path, obj) -> None:
    from drlab.framework.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


class _Ctx:
    """What every style of a run shares: face model, D_S, scene, embedding, loss terms."""

    def __init__(self, cfg: LegoConfig, run: RunContext, log, with_scene: bool = True):
        from drlab.framework.faces.builtin import builtin_face
        from drlab.framework.lab.registry import get_scene, resolve_losses
        from drlab.runs.lego.deformation import load_or_pretrain_source
        from drlab.runs.lego.losses import GeometricEmbedding
        from drlab.scenes.hierarchical_face import HierarchicalFaceConfig

        self.cfg, self.run, self.log = cfg, run, log
        self.terms = resolve_losses(cfg.losses)
        self.fm = fm = builtin_face()
        self.dcfg, self.pcfg = deform_config(cfg), pretrain_config(cfg)
        self.ds, self.ds_info = load_or_pretrain_source(fm, self.dcfg, self.pcfg, log=log)
        for p in self.ds.parameters():
            p.requires_grad_(False)
        self.scene = None  # render-free runs (render_every=0, e.g. the vertex-only ablation)
        if cfg.render_every > 0 or with_scene:
            builder = get_scene(cfg.scene)
            self.scene = builder(
                fm.faces,
                fm.n_vertices,
                fm.pivots,
                HierarchicalFaceConfig(cfg.res_part, cfg.res_closeup, cfg.res_full, seed=cfg.seed),
            )
        self.embed = GeometricEmbedding(cfg.pyramid_levels, cfg.embed_channels, seed=cfg.seed)
        self.resume_extra: dict = {}
        log(
            f"D_S: held-out vertex error {self.ds_info['val_error']:.5f} "
            f"(neutral {self.ds_info['val_error_neutral']:.5f}); loss terms "
            + ", ".join(f"{k}={w:g}" for k, (_, w) in self.terms.items())
        )


def exemplar(ctx: _Ctx, style_name: str):
    """(style or None, M_I, M_T) of a built-in style or of the user's pair."""
    from drlab.runs.lego.styles import ExemplarPair, get_style

    cfg, fm = ctx.cfg, ctx.fm
    if cfg.identity_mesh:
        pair = ExemplarPair.load(cfg.identity_mesh, cfg.stylized_mesh, fm)
        return None, pair.identity, pair.stylized
    style = get_style(style_name)
    g = torch.Generator().manual_seed(cfg.exemplar_seed)
    beta_ex = torch.randn(fm.n_shape, generator=g)
    return style, fm.vertices(beta_ex), style.apply(fm, beta_ex)


def finetune(ctx: _Ctx, MI, MT, z_ex, step0: int, total: int, state=None, tag: str = ""):
    """Fine-tune a fresh D_T (copy of D_S) for cfg.steps steps; metrics/checkpoints are logged
    at global steps step0 + s. `state` resumes a checkpointed D_T. Returns (D_T, info)."""
    from drlab.runs.lego.deformation import (
        anchor_output_head,
        bake_anchor,
        bake_vertex_bias,
        fine_tune_copy,
    )
    from drlab.runs.lego.losses import style_weights
    from drlab.runs.lego.train import (
        at_centres,
        lr_at,
        make_optimizer,
        make_terms,
        masked_step,
        param_change,
        project_exemplar,
        support_step_masks,
        support_weights,
        term_gradient_norms,
        weighted_terms,
    )

    cfg, run, fm = ctx.cfg, ctx.run, ctx.fm
    dt = fine_tune_copy(ctx.ds, cfg.finetune)
    if cfg.code_anchor:
        anchor_output_head(dt, *z_ex)
    opt, params, delta = make_optimizer(
        dt, cfg.code_lr_scale, cfg.shared_space, cfg.shared_lr_scale, cfg.lr, cfg.adam_eps
    )
    start = 0
    if state is not None:
        dt.load_state_dict(state["dt"])
        if delta is not None:
            with torch.no_grad():
                delta.copy_(state["vertex_bias"])
        opt.load_state_dict(state["opt"])
        start = int(state["local_step"]) + 1
    # the first logged step's gradient norms (a resumed run's come from its checkpoint)
    first_grads = None if state is None else state.get("first_grads")
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + 17 + step0)
    for _ in range(start):  # a resumed run continues the same code stream
        fm.sample_codes(cfg.style_codes + 1, generator=gen)
    step_masks = {}
    if cfg.support_mask > 0:
        support = at_centres(support_weights(MT, MI, cfg.support_mask), fm.template, dt.centres)
        step_masks = support_step_masks(dt, support, delta)
    style_w = None
    if cfg.style_mask_angle > 0:
        style_w = style_weights(MT, MI, fm.faces, math.radians(cfg.style_mask_angle))
    t0 = time.time()
    desc = f"D_T {tag}".strip()
    for s in run.steps(start, cfg.steps, desc=desc):
        g = step0 + s
        for gp in opt.param_groups:
            gp["lr"] = gp["scale"] * lr_at(s, cfg.steps, cfg.lr, cfg.lr_end)
        render = cfg.render_every > 0 and s % cfg.render_every == 0
        terms = make_terms(
            cfg, fm, ctx.ds, dt, ctx.scene, ctx.embed, MI, MT, z_ex, g, gen, render, style_w
        )
        parts = weighted_terms(terms, ctx.terms)
        total_loss = sum(parts.values())
        vals = {f"loss/{k}": float(v.detach()) for k, v in parts.items()}
        vals["loss/total"] = float(total_loss.detach())
        vals["lr"] = opt.param_groups[0]["lr"]
        if cfg.log_grads_every and (s % cfg.log_grads_every == 0 or s == cfg.steps - 1):
            gn = term_gradient_norms(parts, params)
            vals.update({f"grad/{k}": v for k, v in gn.items()})
            if first_grads is None:
                first_grads = gn
        run.log_scalars(g, vals)
        run.check_finite(g, {"total": total_loss, **parts})
        opt.zero_grad()
        total_loss.backward()
        run.check_finite_grads(g, {f"p{i}": p for i, p in enumerate(params)})
        masked_step(opt, step_masks)  # no masks: a plain Adam step
        if (s + 1) % cfg.checkpoint_every == 0 or s == cfg.steps - 1:
            run.checkpoint(
                g,
                {
                    "dt": dt.state_dict(),
                    "opt": opt.state_dict(),
                    "local_step": s,
                    "tag": tag,
                    "first_grads": first_grads,
                    **({"vertex_bias": delta.detach().clone()} if delta is not None else {}),
                    **ctx.resume_extra,
                },
            )
    seconds = time.time() - t0
    projected = None
    if cfg.exemplar_projection:
        projected = project_exemplar(dt, delta, fm.template, z_ex, MT)
    bake_anchor(dt)  # the saved D_T is a plain HyperSiren
    bake_vertex_bias(dt)
    info = {
        "finetune_seconds": seconds,
        "seconds_per_step": seconds / max(1, cfg.steps - start),
        "hyper_relative_change": param_change(dt, ctx.ds),
        "first_step_grad_norms": first_grads,
        **({"projected_residual": projected} if projected is not None else {}),
    }
    return dt, info


def training_pair(MI, MT, rec_ex, frame: str):
    """(M_I', M_T') (N,3) the D_T fine-tuning (and the modulation baseline) are fitted to:
    `frame` "mesh": the exemplar pair itself; "ds": rec_ex = D_S(z_ex) with the style's
    displacement M_T - M_I added, so only the style (not D_S's reconstruction error at the
    exemplar) is learned."""
    if frame == "mesh":
        return MI, MT
    return rec_ex, rec_ex + (MT - MI)


def run_style(ctx: _Ctx, style_name: str, step0: int, state=None, prefix: str = ""):
    """Exemplar -> z_ex -> D_T -> held-out evaluation for one style. Returns (summary, extra,
    D_T, objects for the applications)."""
    from drlab.runs.lego.baselines import fit_modulation
    from drlab.runs.lego.deformation import fit_code
    from drlab.runs.lego.evaluate import evaluate_style, heldout_codes

    cfg, run, fm, log = ctx.cfg, ctx.run, ctx.fm, ctx.log
    style, MI, MT = exemplar(ctx, style_name)
    zs_ex, ze_ex = fit_code(ctx.ds, fm, MI, steps=cfg.fit_steps)
    with torch.no_grad():
        rec_ex = ctx.ds(fm.template, zs_ex, ze_ex)[0]
    fit_err = float((rec_ex - MI).norm(dim=-1).mean())
    MI_fit, MT_fit = training_pair(MI, MT, rec_ex, cfg.exemplar_frame)
    dt, info = finetune(ctx, MI_fit, MT_fit, (zs_ex, ze_ex), step0, cfg.steps, state, style_name)
    _save_torch(
        run.out / (f"dt/{style_name}.pt" if prefix else "dt.pt"),
        {
            "dt": dt.state_dict(),
            "ds": ctx.ds.state_dict(),
            "net": asdict(ctx.dcfg),
            "face_model": {"name": ctx.fm.name, "n_vertices": fm.n_vertices},
            "face_model_digest": _digest(fm),
            "z_exemplar": [zs_ex, ze_ex],
            "style": style_name if style is not None else "user",
        },
    )
    with torch.no_grad():
        out_ex = dt(fm.template, zs_ex, ze_ex)[0]
        # the exemplar stylised as every target is (`drlab lego apply`): M_I + D_T - D_S
        applied_ex = MI + out_ex - rec_ex
        summary = {"exemplar": {"vertex_error": float((applied_ex - MT).norm(dim=-1).mean())}}
        extra = {"fit_error": fit_err, **info}
        first = {}
        if style is not None:
            mod = fit_modulation(ctx.ds, fm.template, zs_ex, ze_ex, MT_fit, cfg.modulation_ridge)
            ids, exprs = heldout_codes(
                fm, cfg.heldout_identities, cfg.heldout_expressions, cfg.heldout_seed
            )
            held, ex2, first = evaluate_style(
                fm,
                style,
                ctx.ds,
                dt,
                mod,
                MI,
                MT,
                ids,
                exprs,
                cfg.self_intersection_cases,
                progress=lambda m: log(f"{style_name}: {m}"),
            )
            summary["heldout"] = held
            extra.update(ex2)
        else:
            summary["heldout"] = {"cases": 0}
        rows = {"exemplar_identity": MI, "exemplar_style": MT, "lego_exemplar": applied_ex}
        for k in ("ground_truth", "lego", "displacement_transfer", "modulation"):
            if k in first:
                rows[f"heldout0_{k}"] = first[k]
        for name, v in rows.items():
            run.log_image(f"renders/{prefix}{name}", _normals_image(ctx.scene.render(v, seed=1)))
    return summary, extra, dt, (zs_ex, ze_ex)


def _digest(fm) -> str:
    from drlab.runs.lego.deformation import face_model_digest

    return face_model_digest(fm)


def _mean(summaries: Dict[str, dict], names) -> dict:
    from drlab.runs.lego.evaluate import METHODS, METRICS

    out = {}
    for m in METHODS:
        out[m] = {
            k: float(np.mean([summaries[n]["heldout"][m][k] for n in names])) for k in METRICS
        }
    return out


def zoo_table(styles: Dict[str, dict], mean: dict, extras_names=()) -> str:
    """A markdown table: one row per style (and the mean), style_error of each method plus
    LeGO's and transfer's penetrations / self-intersections."""
    from drlab.runs.lego.evaluate import METHODS

    head = (
        "| style | " + " | ".join(METHODS) + " | lego pen / si | transfer pen / si |\n"
        "|---|" + "---|" * (len(METHODS) + 2) + "\n"
    )
    rows = []
    for name, s in list(styles.items()) + [("**mean (zoo)**", {"heldout": mean})]:
        h = s["heldout"]
        cells = [f"{h[m]['style_error']:.5f}" for m in METHODS]
        pens = [
            f"{h[m]['penetrations']:.1f} / {h[m]['self_intersections']:.1f}"
            for m in ("lego", "displacement_transfer")
        ]
        label = f"{name} (extra)" if name in extras_names else name
        rows.append(f"| {label} | " + " | ".join(cells + pens) + " |")
    return head + "\n".join(rows) + "\n"


def check_inputs(cfg: LegoConfig) -> None:
    """Checked before the run directory is written: the scene is a hierarchical face scene
    (`registry.check_scene_kind`), the embedding's pyramid fits the smallest view of the run
    as it will run (quick=true caps the resolution), and a user exemplar pair (identity_mesh=,
    stylized_mesh=) loads in the face model's topology (`DrlabInputError` naming the key and
    file)."""
    import copy

    from drlab.framework.lab.registry import check_scene_kind
    from drlab.scenes.hierarchical_face import HierarchicalFaceScene

    check_scene_kind(cfg.scene, HierarchicalFaceScene, "lego")
    eff = _quick(copy.deepcopy(cfg)) if cfg.quick else cfg
    smallest = min(eff.res_part, eff.res_closeup, eff.res_full)
    most = smallest.bit_length()  # each level halves: the last one keeps >= 1 pixel
    if cfg.pyramid_levels > most:
        raise ConfigError(
            f"pyramid_levels={cfg.pyramid_levels}: the smallest view is {smallest} px"
            + (" (quick=true)" if cfg.quick else "")
            + f", which halves to nothing after {most} levels; use pyramid_levels <= {most}"
        )
    if not cfg.identity_mesh:
        return
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.faces.builtin import builtin_face
    from drlab.runs.lego.styles import ExemplarPair

    try:
        with warnings.catch_warnings():  # the run's own load warns (once)
            warnings.simplefilter("ignore")
            ExemplarPair.load(cfg.identity_mesh, cfg.stylized_mesh, builtin_face())
    except DrlabInputError as exc:
        raise DrlabInputError(f"identity_mesh= / stylized_mesh=: {exc}") from None


@experiment(
    "lego",
    config=LegoConfig,
    flags={"--style": "style"},
    check=check_inputs,
    quick=_quick,
    loss_args=("terms",),
)
def run_lego(cfg: LegoConfig, run: RunContext) -> dict:
    """LeGO: one-exemplar stylisation of a surface deformation network with geometric losses."""
    from drlab.framework.atomic import atomic_write_text
    from drlab.runs.lego.styles import EXTRAS, ZOO

    if cfg.quick:
        cfg = _quick(cfg)
    run.seed_everything()
    t_start = time.time()
    log = lambda s: print(f"[lego] {s}", flush=True)  # noqa: E731
    ctx = _Ctx(cfg, run, log)
    state = run.restore()
    ctx.resume_extra = {}
    if cfg.style != "zoo" or cfg.identity_mesh:
        name = style_name(cfg)  # what the log and dt.pt call it
        summary, extra, dt, z_ex = run_style(ctx, name, 0, state)
        extra.update(ds=_ds_info(ctx), total_seconds=time.time() - t_start)
        atomic_write_text(run.out / "extra_metrics.json", json.dumps(extra, indent=2))
        with torch.no_grad():
            show = torch.randn(ctx.fm.n_shape, generator=torch.Generator().manual_seed(99))
            _applications(ctx, dt, show)
        log(f"done in {time.time() - t_start:.0f}s")
        return summary

    names = list(cfg.zoo_styles) or list(ZOO) + list(EXTRAS)
    zoo_names = [n for n in names if n in ZOO] or names
    done: Dict[str, dict] = {}
    extras: Dict[str, dict] = {}
    si0, st = 0, None
    if state is not None:
        done, extras = state.get("done", {}), state.get("extras", {})
        si0 = int(state["style_index"])
        if names[si0] in done:  # that style is evaluated: go on with the next
            si0, st = si0 + 1, None
        else:  # resume its fine-tuning (possibly with no step left) and evaluate it
            st = state
    for si in range(si0, len(names)):
        name = names[si]
        log(f"style {si + 1}/{len(names)}: {name}")
        ctx.resume_extra = {"style_index": si, "done": done, "extras": extras}
        s, e, _, _ = run_style(ctx, name, si * cfg.steps, st, prefix=f"{name}/")
        st = None
        done[name], extras[name] = s, e
        h = s["heldout"]
        log(
            f"{name}: style_error lego {h['lego']['style_error']:.5f} transfer "
            f"{h['displacement_transfer']['style_error']:.5f} modulation "
            f"{h['modulation']['style_error']:.5f} source {h['source']['style_error']:.5f}"
        )
        ctx.resume_extra = {"style_index": si, "done": done, "extras": extras}
        run.checkpoint(
            (si + 1) * cfg.steps - 1,
            {"style_index": si, "local_step": cfg.steps - 1, "tag": name, **ctx.resume_extra},
        )
    mean = _mean(done, zoo_names)
    table = zoo_table(done, mean, [n for n in names if n not in zoo_names])
    print(table, flush=True)
    atomic_write_text(run.out / "zoo_table.md", table)
    atomic_write_text(
        run.out / "extra_metrics.json",
        json.dumps(
            {"styles": extras, "ds": _ds_info(ctx), "total_seconds": time.time() - t_start},
            indent=2,
        ),
    )
    log(f"done in {time.time() - t_start:.0f}s")
    return {"styles": done, "mean": mean}


def style_name(cfg: LegoConfig) -> str:
    """What a one-style run's outputs call its style: "user" for a user pair (identity_mesh=,
    whatever `style` says), else `style`."""
    return "user" if cfg.identity_mesh else cfg.style


def _ds_info(ctx: _Ctx) -> dict:
    return {k: v for k, v in ctx.ds_info.items() if isinstance(v, (int, float, str, bool))}


def _applications(ctx: _Ctx, dt, beta_show) -> None:
    """Style interpolation strip (weights of two D_T blended) and a retargeting sequence."""
    from PIL import Image

    from drlab.framework.atomic import atomic_path
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import front_rig
    from drlab.framework.render.settings import RenderSettings
    from drlab.runs.lego.deformation import (
        fine_tune_copy,
        fit_code,
        interpolate_state,
    )
    from drlab.runs.lego.losses import vertex_loss
    from drlab.runs.lego.styles import get_style

    cfg, run, fm, ds = ctx.cfg, ctx.run, ctx.fm, ctx.ds
    rend = MeshRenderer(
        fm.faces.numpy(),
        fm.n_vertices,
        front_rig(96, distance=2.2, fov_deg=40),
        passes=["normals"],
        settings=RenderSettings(spp=2),
    )
    other, other_name = ds.state_dict(), "source"
    if cfg.interp_style and (cfg.identity_mesh or cfg.interp_style != cfg.style):
        with torch.enable_grad():
            st = get_style(cfg.interp_style)
            b = torch.randn(fm.n_shape, generator=torch.Generator().manual_seed(cfg.exemplar_seed))
            MT2 = st.apply(fm, b)
            zs2, ze2 = fit_code(ds, fm, fm.vertices(b), steps=cfg.fit_steps)
            dt2 = fine_tune_copy(ds, cfg.finetune)
            opt = torch.optim.Adam([p for p in dt2.parameters() if p.requires_grad], lr=cfg.lr)
            for _ in range(cfg.interp_steps):
                loss = vertex_loss(dt2(fm.template, zs2, ze2)[0], MT2)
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
        f"applications/interpolation_{other_name}_to_{style_name(cfg)}",
        np.concatenate(tiles, 1),
    )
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
    with atomic_path(gif) as tmp:
        ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:], duration=100, loop=0)
    ctx.log(f"applications written ({gif})")
