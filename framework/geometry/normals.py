"""Face and vertex normals of triangle meshes (torch, differentiable, batched over leading dims)."""

from __future__ import annotations

import torch

from drlab.framework.geometry.indexing import take_rows


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    """Unit face normals (..., F, 3) of vertices (..., N, 3) and faces (F, 3) long
    (counter-clockwise winding faces the viewer)."""
    tri = take_rows(vertices, faces, dim=-2)  # (..., F, 3, 3): vertices[..., faces, :]
    n = torch.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :], dim=-1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(eps)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    """Area-weighted unit vertex normals (..., N, 3) of vertices (..., N, 3), faces (F, 3) long.

    Each face adds its unnormalised normal (twice its area times the unit normal) to its three
    vertices; isolated vertices get a zero normal. `eps` only keeps that zero from dividing by
    zero: the summed normals scale with the mesh's area, and at 1e-12 it shortened the normals
    of a mesh 1e-6 units across (off by 1e-2) and zeroed those of one 1e-9 across (NaN shading)."""
    tri = take_rows(vertices, faces, dim=-2)  # (..., F, 3, 3): vertices[..., faces, :]
    fn = torch.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :], dim=-1)
    n = torch.zeros_like(vertices).index_add(-2, faces.reshape(-1), fn.repeat_interleave(3, dim=-2))
    return n / n.norm(dim=-1, keepdim=True).clamp_min(eps)
