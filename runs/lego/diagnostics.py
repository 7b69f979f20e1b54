"""Do LeGO's sampled-code losses point at the right answer? (`drlab lego prefer`)

A D_T step asks its sampled-code terms (L_across, L_in, L_style) what a sampled identity's
stylisation should look like. Before blaming the optimiser or the network for a result, check
the losses themselves: for identities s with a known ground truth GT = style(M_s), is each loss
lower at GT than at what displacement transfer gives, TR = M_s + (M_T - M_I)? If a loss prefers
TR, no amount of training with it can beat transfer on that style; if it prefers GT, the
information is there and the failure is in how D_T learns from it.

`loss_preference` evaluates the losses exactly as a D_T step does (same embedding, same jittered
rig, one sampling seed for the renders of a case, the style mask of the exemplar pair), with
M_s standing in for D_S(z_s) (so D_S's reconstruction error plays no part) and GT / TR for
D_T(z_s). Per style and loss: the fraction of identities where GT is lower (`gt_lower`) and the
mean values at GT and TR; L_geo here is the embedding distance to M_T (what the seed's L_CLIP
would say about each candidate).

Preferring GT is not yet being able to reach it. So each loss is also asked where it would
move TR (`descent_check`): the cosine between its vertex gradient's descent direction at TR and
GT - TR (`descent_cos`; 1: it points straight at GT), and the mean vertex distance to GT after
the best step along that direction (`step_error`, the step length chosen with GT known:
optimistic) against TR's own (`transfer_error`). A `step_error` above `transfer_error` says
that even the best first-order move the loss asks for makes the held-out error (mean vertex
distance, the evaluation's `style_error`) worse.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Optional, Sequence

import torch

from drlab.runs.lego.losses import (
    across_loss,
    embedding_loss,
    in_loss,
    masked_style_loss,
    style_weights,
)

LOSSES = ("lego_across", "lego_in", "lego_style", "lego_geo")


def descent_check(x: torch.Tensor, grad: torch.Tensor, target: torch.Tensor) -> tuple:
    """Where does a loss's gradient descent move x, relative to the right answer?

    x, grad, target: (N, 3) vertices, the loss's gradient at x, the ground truth.
    Returns (cos, t, step_error): the cosine between -grad and target - x (over all 3N
    coordinates; 0 for a zero gradient), the step t >= 0 along -grad closest to target in the
    least-squares sense, and the mean vertex distance |x - t grad - target| after it."""
    d, g = (target - x).flatten().double(), -grad.flatten().double()
    gg = float(g @ g)
    if gg == 0.0 or float(d @ d) == 0.0:
        cos, t = 0.0, 0.0
    else:
        cos = float(d @ g) / math.sqrt(float(d @ d) * gg)
        t = max(0.0, float(d @ g) / gg)
    moved = x.double() - t * grad.double()
    return cos, t, float((moved - target.double()).norm(dim=-1).mean())


def loss_preference(
    fm,
    style,
    beta_ex: torch.Tensor,
    identities: torch.Tensor,
    scene,
    embed: Callable,
    mask_angle_deg: float = 2.0,
    support_mask: float = 0.0,
) -> Dict[str, dict]:
    """{loss: {"gt_lower", "gt", "transfer", "descent_cos", "step_error", "transfer_error"}} for
    one style (`styles.Style`), the exemplar
    identity beta_ex (K_s,) and held-out identities (I, K_s) (neutral); `scene` renders (N,3)
    vertices (`render(V, seed=, cameras=)`, `jittered(step)`), `embed` maps renders to blocks.
    support_mask > 0: each gradient is first weighted per vertex by the exemplar's support
    (`train.support_weights`, as D_T's steps are with the experiment's `support_mask`)."""
    from drlab.runs.lego.train import support_weights

    MI = fm.vertices(beta_ex)
    MT = style.apply(fm, beta_ex)
    sw = style_weights(MT, MI, fm.faces, math.radians(mask_angle_deg))
    sup = support_weights(MT, MI, support_mask)[:, None] if support_mask > 0 else 1.0
    vals = {k: [] for k in LOSSES}  # per identity: (at GT, at TR, cos, step_error, TR error)
    for i, b in enumerate(identities):
        with torch.no_grad():
            S = fm.vertices(b)
            GT, TR = style.apply(fm, b), S + (MT - MI)
        cams, seed = scene.jittered(i), 2 * i + 1
        with torch.no_grad():
            eT, eI, eS, eG = (
                embed(scene.render(v, seed=seed, cameras=cams)) for v in (MT, MI, S, GT)
            )
        V = TR.detach().clone().requires_grad_(True)  # TR, differentiable: each loss's gradient
        eR = embed(scene.render(V, seed=seed, cameras=cams))
        at_tr = {
            "lego_across": across_loss(eT, eI, eR, eS),
            "lego_in": in_loss(eT, eI, eR, eS),
            "lego_style": masked_style_loss(V, MT, S, fm.faces, sw),
            "lego_geo": embedding_loss(eR, eT),
        }
        with torch.no_grad():
            at_gt = {
                "lego_across": across_loss(eT, eI, eG, eS),
                "lego_in": in_loss(eT, eI, eG, eS),
                "lego_style": masked_style_loss(GT, MT, S, fm.faces, sw),
                "lego_geo": embedding_loss(eG, eT),
            }
        tr_error = float((TR - GT).norm(dim=-1).mean())
        for k in LOSSES:
            (g,) = torch.autograd.grad(at_tr[k], V, retain_graph=True, allow_unused=True)
            g = torch.zeros_like(TR) if g is None else g * sup
            cos, _, step_error = descent_check(TR, g, GT)
            vals[k].append((float(at_gt[k]), float(at_tr[k].detach()), cos, step_error, tr_error))
    n = max(1, len(identities))
    return {
        k: {
            "gt_lower": sum(v[0] < v[1] for v in rows) / n,
            "gt": sum(v[0] for v in rows) / n,
            "transfer": sum(v[1] for v in rows) / n,
            "descent_cos": sum(v[2] for v in rows) / n,
            "step_error": sum(v[3] for v in rows) / n,
            "transfer_error": sum(v[4] for v in rows) / n,
        }
        for k, rows in vals.items()
    }


def preference_table(result: Dict[str, Dict[str, dict]]) -> str:
    """Markdown tables: per style, each loss's gt_lower fraction (GT value vs TR value); then
    each loss's descent cosine and best-step error against transfer's error."""
    head = ["| style | " + " | ".join(LOSSES) + " |", "|---|" + "---|" * len(LOSSES)]
    lines = ["GT scores lower than transfer (fraction; mean at GT vs at TR):", *head]
    for name, r in result.items():
        cells = [
            f"{r[k]['gt_lower']:.2f} ({r[k]['gt']:.3g} vs {r[k]['transfer']:.3g})" for k in LOSSES
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Descent from TR: cos(-grad, GT - TR); error after the best step (TR's):", *head]
    for name, r in result.items():
        err = next(iter(r.values()))["transfer_error"]
        cells = [f"{r[k]['descent_cos']:+.2f}; {r[k]['step_error']:.3g}" for k in LOSSES]
        lines.append(f"| {name} ({err:.3g}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_preference(
    styles: Sequence[str],
    n_identities: int = 8,
    seed: int = 2026,
    exemplar_seed: int = 5,
    res: int = 64,
    mask_angle_deg: float = 2.0,
    progress: Optional[Callable[[str], None]] = None,
    support_mask: float = 0.0,
) -> Dict[str, Dict[str, dict]]:
    """`loss_preference` for each named style on the built-in face, with the experiment's
    exemplar (identity of `exemplar_seed`), embedding (3 levels x 8 filters, seed 0) and
    hierarchical rig at `res` px per view; identities beta ~ N(0, 1) of `seed`."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.runs.lego.evaluate import heldout_codes
    from drlab.runs.lego.losses import GeometricEmbedding
    from drlab.runs.lego.styles import get_style
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face()
    scene = HierarchicalFaceScene(
        fm.faces, fm.n_vertices, fm.pivots, HierarchicalFaceConfig(res, res, res, seed=0)
    )
    embed = GeometricEmbedding(3, 8, seed=0)
    ids, _ = heldout_codes(fm, n_identities, 1, seed)
    beta_ex = torch.randn(fm.n_shape, generator=torch.Generator().manual_seed(exemplar_seed))
    out = {}
    for k, name in enumerate(styles):
        if progress:
            progress(f"style {k + 1}/{len(styles)}: {name}")
        out[name] = loss_preference(
            fm, get_style(name), beta_ex, ids, scene, embed, mask_angle_deg, support_mask
        )
    return out
