"""Held-out evaluation of a LeGO style (seed C / A "deformation targets").

Cases: `identities` drawn at random from the face model's prior (beta ~ N(0, 1), a seed of their
own; NOT chosen by distance to the exemplar), each neutral AND under each of `expressions`.
Ground truth: the style's operator applied to each case's own vertices (`styles.Style.apply`).

Methods (every output is a mesh in the template's topology):
- `lego`: the target's own vertices + D_T(z) - D_S(z), z the target's code: LeGO's stylisation
  of the target mesh, as `drlab lego apply` computes it (D_S's reconstruction error stays out);
- `displacement_transfer`: target + (M_T - M_I);
- `modulation`: target + D_mod(z) - D_S(z), the closed-form baseline (`baselines.py`);
- `source`: the target unstylised.
Extra (not in summary.json's methods): `lego_network`, D_T(z) itself, and `source_network`,
D_S(z) itself (the floor every raw network output carries).

Metrics (per method):
- `style_error`: mean vertex distance to the ground truth over the neutral cases;
- `expression_error`: mean vertex distance between the method's expression displacement
  out(beta, psi) - out(beta, 0) and the ground truth's, over the expressed cases (animatability);
- `flipped_faces`: fraction of faces whose normal points against the ground truth's, all cases;
- `self_intersections`: mean number of (edge, face) crossings per mesh
  (`framework.geometry.mesh.self_intersections`), over the first `n_si` cases;
- `penetrations`: mean number of eye and mouth vertices inside the head per mesh
  (`losses.mesh.penetrating_vertices`), all cases.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from drlab.losses.mesh import flipped_fraction, mean_vertex_distance, penetration_count

METHODS = ("lego", "displacement_transfer", "modulation", "source")
METRICS = ("style_error", "expression_error", "flipped_faces", "self_intersections", "penetrations")


def heldout_codes(fm, n_identities: int, n_expressions: int, seed: int):
    """(identities (I, K_s) ~ N(0,1), expressions (E, K_e)): the first three expressions are
    named (jaw open; smile + brow raise; pucker + eye close), further ones random one-sided."""
    g = torch.Generator().manual_seed(int(seed))
    ids = torch.randn(n_identities, fm.n_shape, generator=g)
    named = [
        fm.expression(jaw_open=0.6),
        fm.expression(smile=1.0, brow_raise=0.5),
        fm.expression(pucker=0.8, eye_close=0.5),
    ]
    if n_expressions > len(named):
        _, extra = fm.sample_codes(n_expressions - len(named), generator=g, expr_scale=0.5)
        named += list(extra)
    return ids, torch.stack(named[:n_expressions])


def eye_mouth_vertices(fm) -> torch.Tensor:
    """Indices of the eye and lip vertices (the regions the penetration count watches)."""
    names = ("eyes", "upper_lip", "lower_lip")
    m = torch.zeros(fm.n_vertices, dtype=torch.bool)
    for n in names:
        m |= fm.labels == fm.label_names.index(n)
    return torch.nonzero(m)[:, 0]


@torch.no_grad()
def batched(net, x, B, P, chunk: int = 8) -> torch.Tensor:
    """net(x, B[i], P[i]) for all codes, in chunks: (len(B), N, 3)."""
    return torch.cat([net(x, B[i : i + chunk], P[i : i + chunk]) for i in range(0, len(B), chunk)])


def _metrics(out0, outx, gt0, gtx, rep, faces, query, n_si: int, full: bool = True):
    """The METRICS of one method (`full=False`: only the three cheap ones)."""
    from drlab.framework.geometry.mesh import self_intersections

    allo = torch.cat([out0, outx])
    allg = torch.cat([gt0, gtx])
    res = {
        "style_error": float(mean_vertex_distance(out0, gt0)),
        "expression_error": float(mean_vertex_distance(outx - out0[rep], gtx - gt0[rep])),
        "flipped_faces": float(flipped_fraction(allo, allg, faces)),
    }
    if full:
        f = faces.numpy()
        si = [len(self_intersections(allo[i].numpy(), f)) for i in range(min(n_si, len(allo)))]
        pen = [penetration_count(allo[i], faces, query) for i in range(len(allo))]
        res["self_intersections"] = float(np.mean(si)) if si else 0.0
        res["penetrations"] = float(np.mean(pen))
    return res


@torch.no_grad()
def evaluate_style(
    fm,
    style,
    ds,
    dt,
    mod,
    MI: torch.Tensor,
    MT: torch.Tensor,
    identities: torch.Tensor,
    expressions: torch.Tensor,
    n_si: int = 20,
    progress: Callable = None,
) -> tuple[dict, dict, dict]:
    """(held-out dict {cases, METHOD: {metric}}, extra dict, the meshes of case 0 per method)."""
    x = fm.template
    ni, ne = len(identities), len(expressions)
    B0, P0 = identities, torch.zeros(ni, fm.n_expr)
    Bx, Px = identities.repeat_interleave(ne, 0), expressions.repeat(ni, 1)
    rep = torch.arange(ni).repeat_interleave(ne)
    if progress:
        progress(f"ground truth of {ni * (1 + ne)} held-out cases")
    gt0, gtx = style.apply(fm, B0, P0), style.apply(fm, Bx, Px)
    t0, tx = fm.vertices(B0, P0), fm.vertices(Bx, Px)
    s0, sx = batched(ds, x, B0, P0), batched(ds, x, Bx, Px)
    d0, dx = batched(dt, x, B0, P0), batched(dt, x, Bx, Px)
    m0, mx = batched(mod, x, B0, P0), batched(mod, x, Bx, Px)
    outs = {
        "lego": (t0 + d0 - s0, tx + dx - sx),
        "displacement_transfer": (t0 + MT - MI, tx + MT - MI),
        "modulation": (t0 + m0 - s0, tx + mx - sx),
        "source": (t0, tx),
        "lego_network": (d0, dx),
        "source_network": (s0, sx),
        "ground_truth": (gt0, gtx),
    }
    query = eye_mouth_vertices(fm)
    res = {}
    for k, (o0, ox) in outs.items():
        if progress:
            progress(f"metrics of {k}")
        full = k in METHODS or k == "ground_truth"
        res[k] = _metrics(o0, ox, gt0, gtx, rep, fm.faces, query, n_si, full)
    held = {"cases": int(ni * (1 + ne))}
    held.update({k: res[k] for k in METHODS})
    extra = {k: res[k] for k in res if k not in METHODS}
    first = {k: v[0][0] for k, v in outs.items()}
    return held, extra, first
