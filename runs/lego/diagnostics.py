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


@torch.no_grad()
def loss_preference(
    fm,
    style,
    beta_ex: torch.Tensor,
    identities: torch.Tensor,
    scene,
    embed: Callable,
    mask_angle_deg: float = 2.0,
) -> Dict[str, dict]:
    """{loss: {"gt_lower", "gt", "transfer"}} for one style (`styles.Style`), the exemplar
    identity beta_ex (K_s,) and held-out identities (I, K_s) (neutral); `scene` renders (N,3)
    vertices (`render(V, seed=, cameras=)`, `jittered(step)`), `embed` maps renders to blocks."""
    MI = fm.vertices(beta_ex)
    MT = style.apply(fm, beta_ex)
    sw = style_weights(MT, MI, fm.faces, math.radians(mask_angle_deg))
    vals = {k: [] for k in LOSSES}
    for i, b in enumerate(identities):
        S = fm.vertices(b)
        GT, TR = style.apply(fm, b), S + (MT - MI)
        cams, seed = scene.jittered(i), 2 * i + 1
        eT, eI, eS, eG, eR = (
            embed(scene.render(v, seed=seed, cameras=cams)) for v in (MT, MI, S, GT, TR)
        )
        vals["lego_across"].append([float(across_loss(eT, eI, e, eS)) for e in (eG, eR)])
        vals["lego_in"].append([float(in_loss(eT, eI, e, eS)) for e in (eG, eR)])
        vals["lego_style"].append(
            [float(masked_style_loss(v, MT, S, fm.faces, sw)) for v in (GT, TR)]
        )
        vals["lego_geo"].append([float(embedding_loss(e, eT)) for e in (eG, eR)])
    n = max(1, len(identities))
    return {
        k: {
            "gt_lower": sum(g < t for g, t in v) / n,
            "gt": sum(g for g, _ in v) / n,
            "transfer": sum(t for _, t in v) / n,
        }
        for k, v in vals.items()
    }


def preference_table(result: Dict[str, Dict[str, dict]]) -> str:
    """Markdown table: per style, each loss's gt_lower fraction (GT value vs TR value)."""
    lines = [
        "| style | " + " | ".join(LOSSES) + " |",
        "|---|" + "---|" * len(LOSSES),
    ]
    for name, r in result.items():
        cells = [
            f"{r[k]['gt_lower']:.2f} ({r[k]['gt']:.3g} vs {r[k]['transfer']:.3g})" for k in LOSSES
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_preference(
    styles: Sequence[str],
    n_identities: int = 8,
    seed: int = 2026,
    exemplar_seed: int = 5,
    res: int = 64,
    mask_angle_deg: float = 2.0,
    progress: Optional[Callable[[str], None]] = None,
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
        out[name] = loss_preference(fm, get_style(name), beta_ex, ids, scene, embed, mask_angle_deg)
    return out
