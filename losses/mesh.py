"""Losses and metrics between two vertex sets of the same topology (pure torch).

Shapes: vertices (..., N, 3) in any units (the results carry those units), faces (F, 3) long.
"""

from __future__ import annotations

import torch

from drlab.framework.geometry.normals import face_normals
from drlab.framework.lab.registry import register_loss


@register_loss("vertex_mse")
def vertex_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over vertices (and leading dims) of the squared distance |pred - target|^2
    (units^2). pred, target (..., N, 3) -> scalar."""
    return ((pred - target) ** 2).sum(-1).mean()


def mean_vertex_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean vertex distance (units), (..., N, 3) -> scalar."""
    return (a - b).norm(dim=-1).mean()


@register_loss("normal_cosine")
def normal_cosine_loss(
    pred: torch.Tensor, target: torch.Tensor, faces: torch.Tensor
) -> torch.Tensor:
    """Mean over faces of 1 - cos(n_pred, n_target) (dimensionless, in [0, 2]).
    pred (..., N, 3) batched over leading dims, target (..., N, 3) or (N, 3)."""
    return (1.0 - (face_normals(pred, faces) * face_normals(target, faces)).sum(-1)).mean()


def flipped_fraction(
    pred: torch.Tensor, reference: torch.Tensor, faces: torch.Tensor
) -> torch.Tensor:
    """Fraction of faces whose normal points against the reference's (cos < 0), in [0, 1]."""
    return ((face_normals(pred, faces) * face_normals(reference, faces)).sum(-1) < 0).float().mean()
