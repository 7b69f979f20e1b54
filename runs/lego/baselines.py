"""Baselines LeGO is compared with (held-out evaluation only; nothing here trains D_T).

- `displacement_transfer`: target + (M_T - M_I) (seed B.2, Fig. 4).
- `Modulation` / `fit_modulation`: the closed-form style modulation of the previous drlab
  version, kept ONLY as the named baseline `modulation`. A code-independent per-point, per-channel
  scale m(x) = [phi(x); 1] M^T (phi = D_S's base SIREN features) of the identity part of D_S's
  displacement,

      D_mod(x; z) = D_S(x; z) + m(x) * (D_S(x; z_s, z_e) - D_S(x; 0, z_e)),

  with M solved by ridge least squares from the ONE exemplar pair. It is exact for styles of the
  form V + w(x) k (V - V_mean) (caricature, nose_chin, babyface) and has no means to represent
  any other form.
"""

from __future__ import annotations

import torch
from torch import nn

from drlab.runs.lego.deformation import HyperSiren


def displacement_transfer(
    target: torch.Tensor, identity_ex: torch.Tensor, style_ex: torch.Tensor
) -> torch.Tensor:
    """target (..., N, 3) + (M_T - M_I) (N, 3)."""
    return target + (style_ex - identity_ex)


class Modulation(nn.Module):
    """D_S plus a code-independent modulation of its identity displacement (see module doc)."""

    def __init__(self, ds: HyperSiren, mod_w: torch.Tensor):
        super().__init__()
        self.ds = ds
        self.mod_w = nn.Parameter(mod_w.clone(), requires_grad=False)  # (3, width + 1)

    def forward(self, x: torch.Tensor, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        if z_s.dim() == 1:
            z_s, z_e = z_s[None], z_e[None]
        d = self.ds.displacement(x, z_s, z_e)
        d_id = d - self.ds.displacement(x, torch.zeros_like(z_s), z_e)
        m = self.ds.base_features(x) @ self.mod_w.T  # (P, 3)
        return x + d + m * d_id


@torch.no_grad()
def fit_modulation(
    ds: HyperSiren,
    x: torch.Tensor,
    z_s: torch.Tensor,
    z_e: torch.Tensor,
    target: torch.Tensor,
    ridge: float = 1e-4,
) -> Modulation:
    """Closed-form modulation from ONE exemplar: per channel c the ridge least-squares M_c of
    m_c(x) d_id,c(x) = target_c(x) - D_c(x; z) over the template vertices x (N,3); `ridge`
    relative to the normal matrix's mean diagonal."""
    d = ds.displacement(x, z_s[None], z_e[None])[0]
    d_id = d - ds.displacement(x, torch.zeros_like(z_s)[None], z_e[None])[0]
    Phi = ds.base_features(x).double()
    r = (target - x - d).double()
    M = torch.zeros(3, Phi.shape[1], dtype=torch.float64)
    for c in range(3):
        A = Phi * d_id[:, c : c + 1].double()
        G = A.T @ A
        G = G + ridge * G.diagonal().mean() * torch.eye(G.shape[0], dtype=G.dtype)
        M[c] = torch.linalg.solve(G, A.T @ r[:, c])
    return Modulation(ds, M.float())
