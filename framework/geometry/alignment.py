"""Similarity alignment of corresponding point sets (Umeyama 1991): the scale, rotation and
translation that best map one set onto another in the least-squares sense.

Used to bring a user's mesh in a known topology (a scan exported in millimetres, a head turned
or moved in a modelling tool) into a model's frame before fitting the model's codes, and to map
a displacement computed in the model's frame back onto the user's mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch


@dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation. scale: float (> 0); rotation: (3, 3) proper
    rotation; translation: (3,), in the target frame's units."""

    scale: float
    rotation: torch.Tensor
    translation: torch.Tensor

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Points (..., 3) -> (..., 3) in the target frame."""
        R, t = self.rotation.to(points), self.translation.to(points)
        return self.scale * points @ R.T + t

    def apply_inverse_to_vectors(self, vectors: torch.Tensor) -> torch.Tensor:
        """Displacements (..., 3) given in the target frame -> the source frame (no translation:
        rotation back and divided by the scale)."""
        return (vectors @ self.rotation.to(vectors)) / self.scale

    @property
    def rotation_degrees(self) -> float:
        """The rotation's angle (degrees, 0-180)."""
        c = (float(torch.trace(self.rotation)) - 1.0) / 2.0
        return math.degrees(math.acos(max(-1.0, min(1.0, c))))

    def as_dict(self) -> dict:
        return {
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "rotation_degrees": self.rotation_degrees,
            "translation": self.translation.tolist(),
        }


def similarity_transform(
    source: torch.Tensor, target: torch.Tensor, scale: Optional[float] = None
) -> Similarity:
    """The similarity minimising sum_i |s R source_i + t - target_i|^2 (Umeyama's closed form,
    reflections excluded). source, target: (N, 3) corresponding points, N >= 3 and not all on
    one line. scale: s held at this value (R and t the best for it; the rotation does not
    depend on s), None: fitted. Computed in float64."""
    X, Y = source.double(), target.double()
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var_x = (Xc * Xc).sum(-1).mean()
    if not bool(var_x > 0):
        raise ValueError("similarity_transform: the source points all coincide")
    U, S, Vh = torch.linalg.svd(Yc.T @ Xc / X.shape[0])
    d = torch.ones(3, dtype=X.dtype)
    d[-1] = torch.sign(torch.linalg.det(U @ Vh))  # a reflection is not a rotation
    R = U @ torch.diag(d) @ Vh
    s = float((S * d).sum() / var_x) if scale is None else float(scale)
    t = my - s * R @ mx
    return Similarity(s, R, t)


def stray_vertex(vertices: np.ndarray, limit: float) -> Optional[tuple]:
    """(index, distance over the median distance) of the vertex (N, 3) farthest from the
    vertices' median point when that ratio exceeds `limit`, else None. Median-based, so one
    stray vertex cannot hide itself by moving the centre or the radius (a mean or a
    least-squares fit takes it in: a similarity of every vertex shrinks to reach it)."""
    v = np.asarray(vertices, np.float64)
    d = np.linalg.norm(v - np.median(v, 0), axis=1)
    k = int(d.argmax())
    med = float(np.median(d))
    ratio = d[k] / med if med > 0 else float("inf")
    return (k, float(ratio)) if ratio > limit else None
