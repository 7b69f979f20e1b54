"""LeGO losses with CLIP-free geometric embeddings (pure torch functions).

Shapes: vertices (N, 3) or (B, N, 3) in normalised units (head inside the unit sphere); faces
(F, 3) long; `renders` is the list per view of {pass: (H, W, C)} that
`drlab.scenes.hierarchical_face.HierarchicalFaceScene.render` / `drlab.MeshRenderer`
return (passes `normals` (C=3, unit world normals, 0 on background) and `mask` (C=1, coverage)).

The embedding E(renders) stands in for LeGO's stacked 10-view CLIP image embedding: for every
view, a kornia Gaussian pyramid (`levels` levels, each a 5x5 Gaussian blur and 2x decimation)
of the normal image and of the mask, every level flattened and divided by sqrt(its number of
elements) so each level (and each view) weighs the same whatever its resolution; the views'
vectors are concatenated. It has no weights and is deterministic (a fixed linear map of the
images), so it is differentiable wherever the renders are.

All embedding losses are MSE (sum of squared differences of the embedding vectors, divided by
the number of views), as in the reference code (not cosine).
"""

from __future__ import annotations

from typing import Sequence

import torch

from drlab.framework.geometry.normals import face_normals
from drlab.losses.mesh import flipped_fraction, mean_vertex_distance, vertex_mse

__all__ = ["flipped_fraction", "mean_vertex_distance"]  # re-exported evaluation metrics


def vertex_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_vert: mean over vertices of the squared distance |pred - target|^2 (units^2).
    pred, target (..., N, 3) -> scalar (`losses.mesh.vertex_mse`)."""
    return vertex_mse(pred, target)


def geometric_embedding(
    renders: Sequence[dict], levels: int = 3, passes: Sequence[str] = ("normals", "mask")
) -> torch.Tensor:
    """E(renders): (D,) multi-scale Gaussian-pyramid features of each view's normals and mask.

    Each view contributes, per pass and pyramid level l (l = 0 the full image), the image
    flattened and scaled by 1/sqrt(numel), so |E| ~ sqrt(n_views * n_passes * levels) for unit
    images. D depends only on the resolutions, not on the content.
    """
    import kornia

    feats = []
    for view in renders:
        for p in passes:
            img = view[p]
            x = img.permute(2, 0, 1)[None].float()  # (1, C, H, W)
            pyr = kornia.geometry.transform.build_pyramid(x, levels)
            for lev in pyr:
                feats.append(lev.reshape(-1) / lev.numel() ** 0.5)
    return torch.cat(feats)


def embedding_loss(e_pred: torch.Tensor, e_target: torch.Tensor, n_views: int = 10) -> torch.Tensor:
    """L_geo (stands in for L_CLIP): |E(pred) - E(target)|^2 / n_views."""
    return ((e_pred - e_target) ** 2).sum() / n_views


def across_loss(
    e_style, e_identity, e_target_sampled, e_source_sampled, n_views: int = 10
) -> torch.Tensor:
    """L_across: the style direction of the exemplar pair, E(M_T) - E(M_I), against the one of the
    networks on a sampled code, E(D_T(z_s)) - E(D_S(z_s)): |(a - b) - (c - d)|^2 / n_views."""
    return (((e_style - e_identity) - (e_target_sampled - e_source_sampled)) ** 2).sum() / n_views


def in_loss(
    e_style, e_identity, e_target_sampled, e_source_sampled, n_views: int = 10
) -> torch.Tensor:
    """L_in: the identity direction within each network, E(D_S(z_s)) - E(M_I) against
    E(D_T(z_s)) - E(M_T): |(d - b) - (c - a)|^2 / n_views. (With MSE it equals L_across
    numerically - the two differ only in which differences they name; both are kept, as in the
    paper, so their weights can be set separately.)"""
    return (((e_source_sampled - e_identity) - (e_target_sampled - e_style)) ** 2).sum() / n_views


def style_loss(pred: torch.Tensor, target: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """L_style: mean over faces of 1 - cos(n_pred, n_target) (dimensionless, in [0, 2]).

    "Ours" (seed): pred = D_T([z_s sampled; z_e of the reference]), target = M_T, which keeps
    animatability; the "direct" variant (seed C.2) passes pred = D_T([z_s; z_e sampled]).
    pred (..., N, 3) (batched over leading dims), target (N, 3)."""
    return (1.0 - (face_normals(pred, faces) * face_normals(target, faces)).sum(-1)).mean()


def direct_style_loss(
    pred: torch.Tensor, target: torch.Tensor, faces: torch.Tensor
) -> torch.Tensor:
    """The direct L_style variant of seed C.2 (same formula; the caller samples z_e too)."""
    return style_loss(pred, target, faces)
