"""Losses and metrics between two vertex sets of the same topology (pure torch).

Shapes: vertices (..., N, 3) in any units (the results carry those units), faces (F, 3) long.
"""

from __future__ import annotations

import torch

from drlab.framework.geometry.normals import face_normals
from drlab.framework.lab.registry import register_loss


def _check_vertex_sets(pred: torch.Tensor, target: torch.Tensor, what: str) -> None:
    """ValueError unless pred is (..., N, 3) and target has its shape or is one (N, 3) set
    (broadcast over pred's leading dims); torch's own broadcasting would pair a (N, 3) set
    with a (1, 3) or (N, 1) one, or a (N, 3) prediction with a batch of targets."""
    ok = pred.ndim >= 2 and pred.shape[-1] == 3 and target.shape in (pred.shape, pred.shape[-2:])
    if not ok:
        raise ValueError(
            f"{what}: vertex sets of shapes {tuple(pred.shape)} and {tuple(target.shape)}; "
            "they take (..., N, 3) and the same shape (or one (N, 3) target)"
        )


@register_loss("vertex_mse")
def vertex_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over vertices (and leading dims) of the squared distance |pred - target|^2
    (units^2). pred (..., N, 3), target the same shape or (N, 3) -> scalar."""
    _check_vertex_sets(pred, target, "vertex_mse")
    return ((pred - target) ** 2).sum(-1).mean()


def mean_vertex_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean vertex distance (units), a (..., N, 3), b the same or (N, 3) -> scalar."""
    _check_vertex_sets(a, b, "mean_vertex_distance")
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


def winding_numbers(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor):
    """Generalised winding numbers (Q,) of points (Q, 3) w.r.t. the triangle mesh (N,3)/(F,3):
    sum over faces of the signed solid angle / 4 pi (Van Oosterom & Strackee); 1 inside a
    closed outward-oriented mesh, 0 outside. Vectorised over (Q, F)."""
    tri = vertices[faces][None] - points[:, None, None, :]  # (Q, F, 3, 3)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    num = (a * torch.cross(b, c, dim=-1)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
    return (2.0 * torch.atan2(num, den)).sum(-1) / (4.0 * torch.pi)


def penetrating_vertices(
    vertices: torch.Tensor, faces: torch.Tensor, query: torch.Tensor, offset: float = 0.25
) -> torch.Tensor:
    """Which `query` vertices (indices (Q,)) end up INSIDE the closed mesh (a bool (Q,)).

    Definition: a vertex p penetrates when the point q = p + offset * h * n(p), just outside
    the surface along the mesh's own area-weighted vertex normal n(p) (h = the mean length of
    p's edges), has winding number > 0.5: another sheet of the surface encloses p (e.g. an upper
    lip pushed through the lower lip, an eyelid pushed under the brow), or the surface at p is
    folded inside out. A vertex on the outer surface, also at the bottom of a deep pit, has
    q outside (winding ~0). The mesh must be closed and outward-oriented (the built-in face is).
    vertices (N, 3), faces (F, 3) long, query (Q,) long."""
    from drlab.framework.geometry.normals import vertex_normals

    V = vertices.detach().double()
    n = vertex_normals(V, faces)[query]
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    elen = (V[e[:, 0]] - V[e[:, 1]]).norm(dim=-1)
    tot = torch.zeros(V.shape[0], dtype=V.dtype).index_add(0, e.reshape(-1), elen.repeat(2))
    cnt = torch.zeros(V.shape[0], dtype=V.dtype).index_add(
        0, e.reshape(-1), torch.ones(2 * len(e), dtype=V.dtype)
    )
    h = (tot / cnt.clamp_min(1))[query]
    q = V[query] + offset * h[:, None] * n
    return winding_numbers(q, V, faces) > 0.5


def penetration_count(
    vertices: torch.Tensor, faces: torch.Tensor, query: torch.Tensor, offset: float = 0.25
) -> int:
    """Number of `query` vertices inside the head (`penetrating_vertices`)."""
    return int(penetrating_vertices(vertices, faces, query, offset).sum())
