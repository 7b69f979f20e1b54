"""D_T fine-tuning (seed A "Training D_T", Eq. 9): one step and its pieces.

Every step draws codes from the seed's prior, z ~ N(0, zs_scale^2) (shape) with expression
codes ~ N(0, ze_scale^2) (jaw_open / eye_close one-sided), and evaluates the loss terms named in
the experiment's `losses:` dict on a `LegoTerms`:

- D_T(z_ex) (the identity exemplar's code fitted through the frozen D_S) against M_T (L_vert)
  and, on render steps, its embedding against M_T's (L_geo);
- `style_codes` sampled identities with the reference expression, D_T([z_s; z_e_ref]), against
  M_T's face normals (L_style; `style_variant=direct` samples z_e too, seed C.2);
- on render steps, one sampled code z_s: the embeddings of D_T(z_s) and D_S(z_s) with those of
  M_T and M_I (L_in, L_across).
All five renders of a step use one jittered rig and one sampling seed, so embedding differences
come from geometry only (common random numbers).
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import torch

from drlab.runs.lego.deformation import same_hidden_layers
from drlab.runs.lego.losses import LegoTerms


def lr_at(step: int, steps: int, lr: float, lr_end: float) -> float:
    """The seed's schedule: lr at step 0 decaying geometrically to lr_end at the last step."""
    if steps <= 1:
        return lr
    return lr * (lr_end / lr) ** (step / (steps - 1))


def param_groups(dt, params: list, code_scale: float) -> list:
    """Adam parameter groups of D_T: the heads' biases a_l (code-independent: the style every
    code shares) at the base lr (`scale` 1), every other trainable parameter (code-dependent:
    head weights A_l, encoders, hidden layer) at `code_scale` times it. The caller sets
    group["lr"] = group["scale"] * lr each step."""
    biases = {id(h.bias) for h in dt.heads}
    shared = [p for p in params if id(p) in biases]
    coded = [p for p in params if id(p) not in biases]
    groups = [{"params": shared, "scale": 1.0}, {"params": coded, "scale": float(code_scale)}]
    return [g for g in groups if g["params"]]


def make_optimizer(
    dt, code_scale: float, shared_space: str, shared_scale: float, lr: float, eps: float
):
    """Adam over D_T's trainable parameters in `param_groups`' groups; with shared_space
    "vertex" the shared RBF bias is trained as a per-vertex displacement delta
    (`deformation.add_vertex_bias`) in its own group at `shared_scale` x lr. Each group starts
    at group["scale"] * lr. Returns (optimiser, trained parameters incl. delta, delta or None)."""
    from drlab.runs.lego.deformation import add_vertex_bias

    params = [p for p in dt.parameters() if p.requires_grad]
    groups = param_groups(dt, params, code_scale)
    delta = None
    if shared_space == "vertex":
        delta = add_vertex_bias(dt)
        params.append(delta)
        groups.append({"params": [delta], "scale": float(shared_scale)})
    for g in groups:
        g["lr"] = lr * g["scale"]
    # fused: one pass over each parameter instead of torch's ~6 elementwise ones (1.4 against
    # 5.3 ms for D_T's 2 M head weights on 2 cores); elementwise, so deterministic, and at the
    # ATen capability `framework.numerics` pins, the same bits on every AVX2 machine
    return torch.optim.Adam(groups, lr=lr, eps=eps, fused=True), params, delta


def support_weights(MT: torch.Tensor, MI: torch.Tensor, frac: float) -> torch.Tensor:
    """Per vertex (N,) in [0, 1]: min(1, |M_T - M_I| / (frac * max |M_T - M_I|)), where the
    exemplar pair differs (1 once a vertex moves by frac of the largest displacement, 0 where it
    does not move at all)."""
    d = (MT - MI).detach().norm(dim=-1)
    top = float(d.max())
    if top == 0.0:
        return torch.zeros_like(d)
    return (d / (frac * top)).clamp(max=1.0)


def at_centres(values: torch.Tensor, vertices: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Per-vertex values (N,) read at RBF centres (K, 3): each centre takes its nearest vertex's
    value (the centres are template vertices, so with rbf_centres=-1 this is the identity)."""
    if centres.shape[0] == vertices.shape[0] and torch.equal(centres, vertices.float()):
        return values
    return values[torch.cdist(centres.float(), vertices.float()).argmin(1)]


def support_step_masks(dt, support: torch.Tensor, delta=None) -> dict:
    """{parameter: step mask} confining D_T's changes to the exemplar's support (`support`,
    (K,) per RBF centre = per template vertex with rbf_centres=-1): the output head's rows
    that weigh centre k's RBF (code-dependent weights A and shared bias a) step by support[k];
    its rows of the SIREN features and of the output bias, which move every point, are frozen;
    the vertex-space shared displacement `delta` (K, 3) steps by support per vertex."""
    head = dt.heads[len(dt.shapes) - 1]
    K = dt.centres.shape[0]
    width = dt.shapes[-1][1] - K
    rows = torch.zeros(head.bias.shape[0])
    rows[: 3 * (width + K)].view(3, width + K)[:, width:] = support.reshape(1, K)
    masks = {head.weight: rows[:, None], head.bias: rows}
    if delta is not None:
        masks[delta] = support.reshape(K, 1)
    return {p: m for p, m in masks.items() if p.requires_grad}


def masked_step(opt: torch.optim.Optimizer, masks: dict) -> None:
    """opt.step() with each masked parameter's step scaled elementwise by its mask (Adam's
    normalisation would undo a scaled gradient, so the step itself is scaled); no masks: a
    plain step."""
    prev = {p: p.detach().clone() for p in masks}
    opt.step()
    with torch.no_grad():
        for p, m in masks.items():
            # prev + m (p - prev), in place: the same operations in the same order (so the same
            # bits) without three temporaries of the parameter's size and a copy back
            p.sub_(prev[p]).mul_(m).add_(prev[p])


@torch.no_grad()
def project_exemplar(dt, delta: torch.Tensor, template: torch.Tensor, z_ex: tuple, MT) -> float:
    """Move the vertex-space shared displacement `delta` (`deformation.add_vertex_bias`, (K, 3)
    at D_T's K RBF centres) to L_vert's minimiser over delta alone, every other parameter held:
    the same shift for every code. With the centres at the template's vertices (rbf_centres=-1)
    D_T adds delta exactly there, so delta += M_T - D_T(z_ex) and afterwards D_T(z_ex) = M_T;
    with fewer centres the vertices move by A delta (A = rbf(template) R^-1, (N, K)) and the
    least-squares step is solved in float64. template, MT: (N, 3). In place; returns the mean
    vertex distance of the exemplar's residual before the projection (world units)."""
    if delta is None:
        raise ValueError("exemplar_projection needs shared_space=vertex")
    residual = MT - dt(template, z_ex[0], z_ex[1])[0]  # (N, 3)
    if template.shape == dt.centres.shape and torch.equal(template, dt.centres):
        delta.add_(residual)
    else:
        _, r_inv = dt.vertex_bias
        A = dt.rbf(template).double() @ r_inv().double()  # (N, K): how delta moves the vertices
        # gelsd: torch's CPU default (gelsy) gave other last bits on every run (probe 62)
        delta.add_(torch.linalg.lstsq(A, residual.double(), driver="gelsd").solution.float())
    return float(residual.norm(dim=-1).mean())


def sample_codes(fm, gen: torch.Generator, n: int, zs_scale: float, ze_scale: float):
    """(beta (n, K_s), psi (n, K_e)) from the seed's prior (one-sided jaw_open / eye_close)."""
    return fm.sample_codes(n, generator=gen, scale=zs_scale, expr_scale=ze_scale)


def make_terms(
    cfg,
    fm,
    ds,
    dt,
    scene,
    embed: Callable,
    MI: torch.Tensor,
    MT: torch.Tensor,
    z_ex: tuple,
    step: int,
    gen: torch.Generator,
    render: bool,
    style_w: Optional[torch.Tensor] = None,
) -> LegoTerms:
    """Forward pass of one D_T step -> `LegoTerms` (graph attached to D_T's parameters)."""
    x = fm.template
    zs_ex, ze_ex = z_ex
    beta, psi = sample_codes(fm, gen, cfg.style_codes + 1, cfg.zs_scale, cfg.ze_scale)
    k = cfg.style_codes
    ze_style = psi[:k] if cfg.style_variant == "direct" else ze_ex.expand(k, -1)
    # every D_T evaluation of the step in one batched call (one SIREN pass, one RBF product):
    # row 0 the exemplar, rows 1..k the L_style codes, row k+1 the rendered sampled code
    zs_all = torch.cat([zs_ex.reshape(1, -1), beta[:k]] + ([beta[k : k + 1]] if render else []))
    ze_all = torch.cat([ze_ex.reshape(1, -1), ze_style] + ([psi[k : k + 1]] if render else []))
    # D_S and a D_T that fine-tunes only its output head share the hidden SIREN features:
    # computed once, for D_T's rows, and read by D_S at its rows below
    hidden = None
    if same_hidden_layers(dt, ds):
        with torch.no_grad():  # row 0, the exemplar's code, is the same at every step
            hidden = dt.hidden_features(x, zs_all, ze_all, reuse_first=True)
    out_all = dt(x, zs_all, ze_all, hidden=hidden)
    vb = getattr(dt, "vertex_bias", None)
    if vb is not None and not getattr(cfg, "sampled_shared_grad", True):
        # the sampled codes' terms do not train the shared displacement (the exemplar's alone):
        # D_T(template) = ... + delta exactly, so subtracting delta - delta.detach() keeps the
        # values and drops that gradient path for rows 1..
        d = vb[0]
        keep = torch.zeros(out_all.shape[0], 1, 1)
        keep[0] = 1.0
        out_all = out_all - (1.0 - keep) * (d - d.detach())
    out_ex, out_style = out_all[0], out_all[1 : k + 1]
    terms = LegoTerms(out_ex=out_ex, target=MT, out_style=out_style, faces=fm.faces, identity=MI)
    terms.style_w = style_w
    need_src = style_w is not None or getattr(cfg, "losses", {}).get("lego_transfer_prior", 0) > 0
    src_rows = ([beta[:k]] if need_src else []) + ([beta[k : k + 1]] if render else [])
    if src_rows:
        with torch.no_grad():  # D_S at the style codes (masked L_style, the prior) and at z_s
            src_e = ([ze_style] if need_src else []) + ([psi[k : k + 1]] if render else [])
            # D_T's rows 1..k are the style codes, row k + 1 the rendered one
            rows = (list(range(1, k + 1)) if need_src else []) + ([k + 1] if render else [])
            # the rows are consecutive (1..k+1) whenever both parts are there: a view, not a
            # copy of 3 x 4,058 x 256 features
            consecutive = rows == list(range(rows[0], rows[0] + len(rows)))
            pick = slice(rows[0], rows[0] + len(rows)) if consecutive else rows
            h_src = None if hidden is None else hidden[pick]
            src_all = ds(x, torch.cat(src_rows), torch.cat(src_e), hidden=h_src)
        if need_src:
            terms.src_style = src_all[:k]
    if render:
        cams = scene.jittered(step)
        seed = 2 * int(step) + 1
        many = getattr(embed, "many", None) or (lambda rs: [embed(r) for r in rs])
        # each mesh in a renderer slot of its own (`HierarchicalFaceScene.render`): M_T and M_I
        # never change, so their BVHs are built once, and the two differentiable meshes' BVHs
        # are still in place when the boundary gradient casts its visibility rays; the five
        # share one rig and seed, so their rays are cast once (`render_many`)
        meshes = [(MT.detach(), "M_T"), (MI.detach(), "M_I"), (src_all[-1].detach(), 0)]
        meshes += [(out_ex, "D_T(z_ex)"), (out_all[k + 1], "D_T(z_s)")]
        renders = draw_many(scene, meshes, seed, cams)
        with torch.no_grad():  # the fixed meshes and D_S(z_s): forward only, one embedding batch
            terms.e_T, terms.e_I, terms.e_S = many(renders[:3])
        terms.e_ex, terms.e_s = many(renders[3:])
    return terms


def draw_many(scene, meshes: list, seed: int, cams) -> list:
    """Renders of each (vertices, slot) of `meshes` through the cameras `cams` with one
    sampling seed: `scene.render_many` where the scene has it (`HierarchicalFaceScene`: the
    rays cast once for all meshes), else `scene.render` per mesh, with a slot of its own where
    the scene takes one (a registered scene of a user's may render every mesh through one
    renderer)."""
    import inspect

    if hasattr(scene, "render_many"):
        out = scene.render_many(meshes, seed=seed, cameras=cams)
    elif "slot" in inspect.signature(scene.render).parameters:
        out = [scene.render(v, seed=seed, cameras=cams, slot=s) for v, s in meshes]
    else:
        out = [scene.render(v, seed=seed, cameras=cams) for v, _ in meshes]
    problem = renders_problem(out, len(meshes))
    if problem:
        who = f"{type(scene).__module__}.{type(scene).__qualname__}"
        raise ValueError(f"scene {who}: {problem}")
    return out


#: what the LeGO embedding reads from every view: pass -> channels of its (H, W, C) image
LEGO_PASSES = {"normals": 3, "mask": 1}


def renders_problem(renders, n_meshes: int) -> str:
    """'' when `renders` is what LeGO's losses read: one list per mesh (`n_meshes`) of the same
    number of view dicts, each with `LEGO_PASSES` as (H, W, C) tensors of the same (H, W) per
    view across meshes; else one sentence saying what is not (a user's registered scene that
    returns another layout fails here, naming it, instead of inside the embedding)."""
    if not isinstance(renders, (list, tuple)) or len(renders) != n_meshes:
        return f"render_many must return one list of views per mesh ({n_meshes})"
    n_views = None
    for m, views in enumerate(renders):
        if not isinstance(views, (list, tuple)) or not views:
            return f"mesh {m}: expected a non-empty list of per-view dicts"
        if n_views is not None and len(views) != n_views:
            return f"mesh {m} has {len(views)} views, mesh 0 has {n_views}"
        n_views = len(views)
        for i, v in enumerate(views):
            for name, c in LEGO_PASSES.items():
                img = v.get(name) if isinstance(v, dict) else None
                if not isinstance(img, torch.Tensor) or img.dim() != 3 or img.shape[-1] != c:
                    got = tuple(img.shape) if isinstance(img, torch.Tensor) else type(img).__name__
                    return f"view {i} of mesh {m}: pass {name!r} must be (H, W, {c}), got {got}"
                ref = renders[0][i][name].shape[:2]
                if img.shape[:2] != ref:
                    hw = tuple(img.shape[:2])
                    return f"view {i}: mesh {m}'s {name!r} is {hw}, mesh 0's {tuple(ref)}"
    return ""


def weighted_terms(terms: LegoTerms, resolved: Dict[str, tuple]) -> Dict[str, torch.Tensor]:
    """{name: weight * loss(terms)} for the resolved `losses:` dict ({name: (fn, weight)})."""
    return {name: w * fn(terms) for name, (fn, w) in resolved.items()}


def term_gradient_norms(
    parts: Dict[str, torch.Tensor], params: list, retain: bool = True
) -> Dict[str, float]:
    """|d(weighted term)/d(params)| per term (diagnostics: which term drives Adam)."""
    out = {}
    for name, v in parts.items():
        if not v.requires_grad:
            out[name] = 0.0
            continue
        g = torch.autograd.grad(v, params, retain_graph=retain, allow_unused=True)
        out[name] = float(torch.sqrt(sum((gi.detach() ** 2).sum() for gi in g if gi is not None)))
    return out


def param_change(dt, ds, names: Optional[list] = None) -> float:
    """Relative change |theta_T - theta_S| / |theta_S| over the fine-tuned (hypernetwork)
    parameters."""
    num, den = 0.0, 0.0
    sd = dict(ds.named_parameters())
    for n, p in dt.named_parameters():
        if names is not None and n not in names:
            continue
        if n.startswith("base_"):
            continue
        num += float(((p.detach() - sd[n].detach()) ** 2).sum())
        den += float((sd[n].detach() ** 2).sum())
    return (num / max(den, 1e-30)) ** 0.5
