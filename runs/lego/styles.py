"""Style operators for LeGO: M_T from M_I, and a ground-truth stylisation for ANY identity and
expression of the face model (evaluation only).

A style is `Style.apply(fm, beta, psi) -> (..., N, 3)` vertices (differentiable, batched like
`FaceModel.vertices`). Built-in styles (all identity-dependent: plain displacement transfer of
M_T - M_I to another identity is wrong for them, seed B.2 / Fig. 4):

- `nose_chin`: exaggerate the nose and the chin relative to the mean face (caricature of two
  parts): V + k w(x) (V(beta, psi) - V(0, psi)), k = 1.5, w a smooth template-space mask.
- `caricature`: the same over the whole front of the face with k = 0.8 (a classic caricature).
- `babyface`: the opposite, pull the whole face toward the mean face (k = -0.6).

`big_nose` (enlarge the nose about the identity's own nose centroid, s = 1.5) is available as an
extra, NOT built-in: its displacement is mostly the same for every identity, so plain
displacement transfer is already nearly right there (measured 5e-4 mean vertex error).

User exemplars: `ExemplarPair.load(identity_mesh, stylized_mesh, fm)` reads two meshes with the
template's topology (same vertex count and faces) - there is no ground truth for other identities
then, so held-out metrics need a built-in style.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError


def _smooth(d2: torch.Tensor, r: float) -> torch.Tensor:
    return torch.exp(-0.5 * d2 / (r * r))


def region_weights(fm, name: str) -> torch.Tensor:
    """(N,) smooth weights in [0, 1] on the template: 'nose', 'chin', 'nose_chin', 'face'."""
    T = fm.template
    x, y, z = T[:, 0], T[:, 1], T[:, 2]
    front = torch.clamp((z - 0.05) / 0.25, 0, 1)
    piv = fm.pivots
    nose_c = piv["nose"]
    mouth_c = piv["mouth"]
    nose = _smooth((x - nose_c[0]) ** 2 + ((y - nose_c[1]) / 1.4) ** 2, 0.09) * front
    chin_y = float(mouth_c[1]) - 0.2
    chin = _smooth((x / 1.3) ** 2 + (y - chin_y) ** 2, 0.11) * front
    if name == "nose":
        return nose
    if name == "chin":
        return chin
    if name == "nose_chin":
        return torch.clamp(nose + chin, 0, 1)
    if name == "face":
        return (
            torch.clamp((z - 0.0) / 0.3, 0, 1)
            * torch.clamp((0.75 - y) / 0.2, 0, 1)
            * torch.clamp((y + 0.75) / 0.2, 0, 1)
        )
    raise KeyError(name)


@dataclass
class Style:
    name: str
    fn: Callable  # fn(fm, V, beta, psi) -> stylised V
    doc: str = ""

    def apply(self, fm, beta, psi=None) -> torch.Tensor:
        beta = torch.as_tensor(beta, dtype=torch.float32)
        if psi is None:
            psi = torch.zeros(*beta.shape[:-1], fm.n_expr)
        psi = torch.as_tensor(psi, dtype=torch.float32)
        V = fm.vertices(beta, psi)
        return self.fn(fm, V, beta, psi)


def _relative_to_mean(region: str, k: float):
    def fn(fm, V, beta, psi):
        mean = fm.vertices(torch.zeros_like(beta), psi)
        w = region_weights(fm, region)[:, None]
        return V + k * w * (V - mean)

    return fn


def _scale_about_centroid(region: str, s: float):
    def fn(fm, V, beta, psi):
        w = region_weights(fm, region)[:, None]
        c = (w * V).sum(-2, keepdim=True) / w.sum()
        return V + (s - 1.0) * w * (V - c)

    return fn


STYLES: Dict[str, Style] = {
    "nose_chin": Style(
        "nose_chin",
        _relative_to_mean("nose_chin", 1.5),
        "exaggerate nose and chin relative to the mean face (k=1.5)",
    ),
    "caricature": Style(
        "caricature",
        _relative_to_mean("face", 0.8),
        "exaggerate the whole face relative to the mean face (k=0.8)",
    ),
    "babyface": Style(
        "babyface",
        _relative_to_mean("face", -0.6),
        "pull the whole face toward the mean face (k=-0.6)",
    ),
}
BUILTIN = tuple(STYLES)
STYLES["big_nose"] = Style(
    "big_nose",
    _scale_about_centroid("nose", 1.5),
    "enlarge the nose about the identity's own nose centroid (s=1.5); extra",
)


def get_style(name: str) -> Style:
    if name not in STYLES:
        raise DrlabInputError(f"unknown style {name!r}; styles: {', '.join(STYLES)}")
    return STYLES[name]


@dataclass
class ExemplarPair:
    """A user exemplar: M_I and M_T vertices (N,3) on the template's topology."""

    identity: torch.Tensor
    stylized: torch.Tensor
    name: str = "user"

    @staticmethod
    def load(identity_path, stylized_path, fm) -> "ExemplarPair":
        from drlab.framework.geometry.mesh import load_mesh

        out = []
        for p in (identity_path, stylized_path):
            m = load_mesh(p)
            if (
                m.vertices.shape[0] != fm.n_vertices
                or m.faces.shape != tuple(fm.faces.shape)
                or not np.array_equal(np.asarray(m.faces), fm.faces.numpy())
            ):
                raise DrlabInputError(
                    f"{p}: exemplar meshes must have the template's topology "
                    f"({fm.n_vertices} vertices, {fm.faces.shape[0]} faces in the same order)"
                )
            out.append(torch.as_tensor(np.asarray(m.vertices), dtype=torch.float32))
        return ExemplarPair(out[0], out[1], name=Path(stylized_path).stem)
