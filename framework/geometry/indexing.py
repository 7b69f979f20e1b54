"""Row gathers by a long index tensor, through `index_select` rather than ``x[idx]``.

Why: on the CPU, torch's advanced indexing (``aten::index``) costs several times what
`torch.index_select` costs for the same gather (measured on the project's 2-core machine,
8,717 indices: 100 us against 13 us into a (10,) tensor, 179 us against 53 us into a (4,058, 3)
one), and the edge-sampled boundary gradient and the normals do a few hundred such gathers at
every LeGO step. The values are the same; the gradient of `index_select` is an `index_add`,
which adds each row's contributions in index order, as the backward of ``x[idx]`` does.
"""

from __future__ import annotations

import torch


def take_rows(x: torch.Tensor, idx: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """x[idx] along `dim` for a long index tensor idx of any shape S: for dim=0, x (N, ...) ->
    (*S, ...); for dim=-2, x (..., N, C) -> (..., *S, C) (e.g. vertices[..., faces, :])."""
    if idx.dim() == 1:
        return x.index_select(dim, idx)
    d = dim % x.dim()
    flat = x.index_select(d, idx.reshape(-1))
    return flat.reshape(*x.shape[:d], *idx.shape, *x.shape[d + 1 :])
