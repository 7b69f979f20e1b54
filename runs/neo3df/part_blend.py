"""NEO-3DF's part blend: the five face parts move by (y, z) offsets and the skin between them
is solved by the differentiable ARAP of `framework.geometry.arap` (seed Algorithms 1-2).

    blend = PartBlend(face_model)                    # part vertices as ARAP handles
    V = blend.deform(rest, offsets)                  # offsets (5, 2): (y, z) per part
    V = blend.deform(rest, offsets, local=c)         # + a smooth local field (K, 2) in x, y

The local field (`local_basis`) is drlab's addition for faces outside the model's span: per
part a few normalised Gaussian bumps (centres by farthest-point sampling over the part's
vertices) whose (x, y) coefficients move the part's handles smoothly -- a generic local
refinement of the parts' image-plane shape, not any particular edit.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch

from drlab.framework.errors import DrlabInputError

#: the five parts that get (y, z) offsets, in the order of the 10-number offset vector
PARTS = ("eyebrows", "eyes", "nose", "upper_lip", "lower_lip")
AXES = ("y", "z")


def offset_names(parts: Sequence[str] = PARTS) -> list[str]:
    """Names of the 10 offsets in vector order: eyebrows/y, eyebrows/z, eyes/y, ..."""
    return [f"{p}/{a}" for p in parts for a in AXES]


# ----------------------------------------------------------------------------------- ARAP blend
class PartBlend:
    """NEO-3DF's blending module: every vertex of the five parts is an ARAP handle moved by
    its part's (y, z) offset; the skin around them is solved by `framework.arap.arap_deform`.

    anchor_radius > 0 also pins skin vertices farther than that (normalised units) from every
    part vertex at their rest position, so the edit stays local (with no anchors, moving all
    parts up by d moves the whole head up by d: a rigid motion costs no ARAP energy). The handle
    set is fixed (computed on the template), so one factorisation serves every identity and
    every step (combinatorial Laplacian) or every step of one identity (cotangent)."""

    def __init__(
        self,
        face_model,
        parts: Sequence[str] = PARTS,
        anchor_radius: float = 0.25,
        iters: int = 2,
        system: str = "neo3df",
    ):
        from drlab.framework.geometry.labels import face_labels

        names = tuple(face_model.label_names)
        missing = [p for p in parts if p not in names]
        if missing:
            raise DrlabInputError(
                f"face_segments: the face model has no label(s) {missing}; labels: {names}"
            )
        self.parts = tuple(parts)
        self.iters, self.system = int(iters), system
        self.faces = face_model.faces
        n = int(face_model.n_vertices)
        # a part's vertices: every vertex of the faces rendered as that part (face_labels),
        # so the part's image moves rigidly; a vertex shared by two parts (the mouth corners of
        # the lips) moves by the mean of their offsets
        fl = torch.from_numpy(face_labels(face_model.labels.numpy(), face_model.faces.numpy()))
        member = torch.zeros(n, len(self.parts))
        for k, p in enumerate(self.parts):
            member[torch.unique(face_model.faces[fl == names.index(p)]), k] = 1.0
        moving = torch.nonzero(member.sum(1) > 0).flatten()
        self.weights = member[moving] / member[moving].sum(1, keepdim=True)  # (H_moving, P)
        anchors = torch.zeros(0, dtype=torch.long)
        if anchor_radius > 0:
            T = face_model.template.double()
            is_part = torch.zeros(n, dtype=torch.bool)
            is_part[moving] = True
            others = torch.nonzero(~is_part).flatten()
            d = torch.cdist(T[others], T[moving]).min(dim=1).values
            anchors = others[d > anchor_radius]
        self.moving_idx = moving
        self.anchor_idx = anchors
        self.handle_idx = torch.cat([moving, anchors])
        self.n_vertices = n
        self._template = face_model.template.detach().double()
        self.basis: Optional[torch.Tensor] = None  # (H_moving, K) once `local_basis` ran

    def local_basis(self, centres_per_part: int = 4, width: float = 1.0) -> torch.Tensor:
        """(H_moving, K) smooth local basis over the part handles, K = centres_per_part * P.

        Per part: `centres_per_part` centres by farthest-point sampling of the part's template
        vertices in the image plane (x, y), Gaussian bumps of sigma = `width` * the mean distance
        from a centre to its nearest other centre, normalised to sum to 1 over the part's centres
        (so a constant coefficient is a translation of the whole part), times the vertex's part
        weight (shared vertices split between parts). Stored in `self.basis`."""
        T = self._template[self.moving_idx, :2]
        cols = []
        for k in range(len(self.parts)):
            on = self.weights[:, k] > 0
            pts = T[on]
            m = min(int(centres_per_part), len(pts))
            idx = [int(torch.argmin(pts[:, 0]))]  # deterministic: the leftmost vertex first
            d = (pts - pts[idx[0]]).norm(dim=1)
            for _ in range(m - 1):
                idx.append(int(torch.argmax(d)))
                d = torch.minimum(d, (pts - pts[idx[-1]]).norm(dim=1))
            c = pts[idx]
            if m > 1:
                cd = torch.cdist(c, c) + torch.eye(m, dtype=c.dtype) * 1e9
                sigma = width * float(cd.min(dim=1).values.mean())
            else:
                sigma = 1.0
            phi = torch.exp(-0.5 * (torch.cdist(T, c) / sigma) ** 2)  # (H, m)
            phi = phi / phi.sum(1, keepdim=True).clamp_min(1e-300)
            cols.append(phi * self.weights[:, k : k + 1].double())
        self.basis = torch.cat(cols, dim=1).float()
        return self.basis

    def handle_positions(
        self, rest: torch.Tensor, offsets: torch.Tensor, local: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """(H, 3) handle targets: part vertices + their part's (0, y, z) offset (+ the local
        field `basis @ local`, local (K, 2) in x, y), anchors at rest."""
        off = torch.as_tensor(offsets, dtype=rest.dtype).reshape(len(self.parts), 2)
        d = torch.cat([torch.zeros_like(off[:, :1]), off], dim=1)
        moved = rest[self.moving_idx] + self.weights.to(rest.dtype) @ d
        if local is not None:
            if self.basis is None or local.shape != (self.basis.shape[1], 2):
                k = None if self.basis is None else self.basis.shape[1]
                raise DrlabInputError(
                    f"part_blend: local must be (K, 2) for the local_basis (K = {k}), "
                    f"got {tuple(local.shape)}"
                )
            dxy = self.basis.to(rest.dtype) @ local.to(rest.dtype)
            moved = moved + torch.cat([dxy, torch.zeros_like(dxy[:, :1])], dim=1)
        return torch.cat([moved, rest[self.anchor_idx]], dim=0)

    def deform(
        self,
        rest: torch.Tensor,
        offsets: torch.Tensor,
        laplacian: str = "combinatorial",
        iters: Optional[int] = None,
        local: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """(N, 3) blended face: rest (N, 3) identity, offsets (5, 2) or (10,) (y, z per part),
        local (K, 2) optional local-field coefficients (`local_basis`). Differentiable in
        offsets, local and rest."""
        from drlab.framework.geometry.arap import arap_deform

        if rest.shape != (self.n_vertices, 3):
            raise DrlabInputError(
                f"face_segments: rest must be ({self.n_vertices}, 3), got {tuple(rest.shape)}"
            )
        return arap_deform(
            rest,
            self.faces,
            self.handle_idx,
            self.handle_positions(rest, offsets, local),
            iters=self.iters if iters is None else int(iters),
            laplacian=laplacian,
            system=self.system,
        )
