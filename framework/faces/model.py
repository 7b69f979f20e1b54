"""The face model container: a linear, labelled face model V = T + S beta + E psi.

    fm = drlab.framework.faces.builtin.builtin_face()   # or faces.flame.load_flame(path)
    beta, psi = fm.sample_codes(4, generator=torch.Generator().manual_seed(0))
    V = fm.vertices(beta, psi)               # (4, N, 3) = T + S beta + E psi
    mesh = fm.mesh(psi=torch.tensor([1.0]))  # geometry.mesh.Mesh, jaw open

Coordinates: normalised (centred, inside the unit sphere), y up, the face looks toward +z, the
subject's left is +x. Pivots (left_eye, right_eye, nose, mouth) are where LeGO's part cameras
aim; `compute_pivots` derives them from the labels.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np
import torch

from drlab.framework.geometry.mesh import Mesh

LABEL_NAMES = ("skin", "eyebrows", "eyes", "nose", "upper_lip", "lower_lip")
PIVOT_NAMES = ("left_eye", "right_eye", "nose", "mouth")

#: a vertex of a face mesh farther than this many median radii from the mesh's median point
#: is a stray one (`geometry.alignment.stray_vertex`): the model's faces, +-1.5 sigma
#: identities and the LeGO zoo's styles included, reach `FACE_EXTENT_RADII`; a vertex at 48
#: radii made `drlab lego apply`'s alignment shrink the whole face (the style came out 57 %
#: wrong, and 55x its size at 480 radii) with nothing said
FACE_STRAY_RADII = 10.0
FACE_EXTENT_RADII = 2.5


@dataclass
class FaceModel:
    """Linear face model V = T + S beta + E psi (torch float32 tensors).

    template (N,3); shapedirs (N,3,K_s); exprdirs (N,3,K_e); faces (F,3) long; labels (N,) long
    into `label_names`; pivots {left_eye, right_eye, nose, mouth: (3,)}; uvs (N,2) or None.
    """

    template: torch.Tensor
    shapedirs: torch.Tensor
    exprdirs: torch.Tensor
    faces: torch.Tensor
    labels: torch.Tensor
    label_names: tuple = LABEL_NAMES
    pivots: dict = field(default_factory=dict)
    expression_names: tuple = ()
    shape_names: tuple = ()
    uvs: Optional[torch.Tensor] = None
    name: str = "builtin:face"
    #: the `geometry.mesh.Normalization` that brought a loaded model into normalised
    #: coordinates (`.invert` maps vertices back to the file's units); None for the built-in face
    normalization: Optional[object] = None

    @property
    def n_shape(self) -> int:
        return int(self.shapedirs.shape[-1])

    @property
    def n_expr(self) -> int:
        return int(self.exprdirs.shape[-1])

    @property
    def n_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def device(self) -> torch.device:
        return self.template.device

    def _code(self, code, k: int, what: str, batch: Optional[int]):
        """Coerce a code to (B, k) (zero-padded) or None. Returns (tensor, was_batched)."""
        if code is None:
            return None, False
        c = torch.as_tensor(code, dtype=self.template.dtype, device=self.template.device)
        batched = c.dim() == 2
        if c.dim() == 1:
            c = c[None]
        elif c.dim() != 2:
            raise ValueError(f"{what} must have shape (K,) or (B, K), got {tuple(c.shape)}")
        if c.shape[1] > k:
            raise ValueError(f"{what} has {c.shape[1]} components, the model has {k}")
        if c.shape[1] < k:
            c = torch.nn.functional.pad(c, (0, k - c.shape[1]))
        return c, batched

    def vertices(self, beta=None, psi=None) -> torch.Tensor:
        """(N,3) for 1-D codes (or none), (B,N,3) when beta or psi is (B,K). Shorter codes are
        zero-padded; differentiable in beta and psi."""
        b, bb = self._code(beta, self.n_shape, "beta", None)
        p, pb = self._code(psi, self.n_expr, "psi", None)
        out = self.template[None]
        if b is not None:
            out = out + torch.einsum("nck,bk->bnc", self.shapedirs, b)
        if p is not None:
            out = out + torch.einsum("nck,bk->bnc", self.exprdirs, p)
        return out if (bb or pb) else out[0]

    def mesh(self, beta=None, psi=None) -> Mesh:
        """A framework.mesh.Mesh (numpy) with labels and UVs for one code pair."""
        with torch.no_grad():
            v = self.vertices(beta, psi)
        if v.dim() == 3:
            raise ValueError("mesh() takes one code (1-D beta/psi), not a batch")
        return Mesh(
            vertices=v.detach().cpu().numpy(),
            faces=self.faces.cpu().numpy(),
            uvs=None if self.uvs is None else self.uvs.cpu().numpy(),
            labels=self.labels.cpu().numpy(),
            label_names=tuple(self.label_names),
            name=self.name,
        )

    def sample_codes(
        self,
        n: int,
        generator: Optional[torch.Generator] = None,
        scale: float = 1.0,
        expr_scale: Optional[float] = None,
        one_sided: tuple = ("jaw_open", "eye_close"),
    ):
        """(beta (n,K_s), psi (n,K_e)) ~ N(0, scale^2) (psi with `expr_scale` when given).

        Components named in `one_sided` are sampled as |N(0, s^2)|: a negative jaw_open pushes
        the lower lip up through the upper one and a negative eye_close has no meaning (pass
        `one_sided=()` for plain Gaussian codes)."""
        beta = torch.randn(n, self.n_shape, generator=generator) * scale
        psi = torch.randn(n, self.n_expr, generator=generator) * (
            scale if expr_scale is None else expr_scale
        )
        for name in one_sided:
            if name in self.expression_names:
                k = self.expression_index(name)
                psi[:, k] = psi[:, k].abs()
        return beta.to(self.device), psi.to(self.device)

    def label_mask(self, name: str) -> torch.Tensor:
        """(N,) bool: the vertices labelled `name`; ValueError naming the labels if unknown."""
        return self.labels == _index_of(name, self.label_names, "label")

    def expression_index(self, name: str) -> int:
        """Index of the expression component `name` in psi; ValueError naming the known ones."""
        return _index_of(name, self.expression_names, "expression")

    def expression(self, **weights) -> torch.Tensor:
        """psi vector from named weights, e.g. fm.expression(jaw_open=1.0, smile=0.5)."""
        psi = torch.zeros(self.n_expr, dtype=self.template.dtype, device=self.device)
        for k, w in weights.items():
            psi[self.expression_index(k)] = float(w)
        return psi

    def to(self, device=None, dtype=None) -> "FaceModel":
        """A copy on `device` / with floating tensors in `dtype`; every other field (names,
        normalisation, ...) carried over as it is (`dataclasses.replace`, so a new field is
        never dropped)."""

        def mv(t, floating=True):
            if t is None:
                return None
            return t.to(device=device, dtype=dtype if (floating and dtype is not None) else None)

        return replace(
            self,
            template=mv(self.template),
            shapedirs=mv(self.shapedirs),
            exprdirs=mv(self.exprdirs),
            faces=mv(self.faces, False),
            labels=mv(self.labels, False),
            pivots={k: mv(v) for k, v in self.pivots.items()},
            uvs=mv(self.uvs),
        )


def _index_of(name: str, names, what: str) -> int:
    """Position of `name` in `names`, else a one-line ValueError listing (a few of) them."""
    names = tuple(names)
    if name in names:
        return names.index(name)
    shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
    raise ValueError(f"unknown {what} {name!r}; this face model has: {shown or 'none'}")


def front_surface_z(v, f, xy):
    """z of the front-most surface point above each query (x, y) (vertical ray from +z); (Q,)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    tri = v[f]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = np.full(len(xy), np.nan)
    for qi, (qx, qy) in enumerate(xy):  # a handful of queries (pivots), vectorised over faces
        d1 = b[:, :2] - a[:, :2]
        d2 = c[:, :2] - a[:, :2]
        det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        px, py = qx - a[:, 0], qy - a[:, 1]
        ok = np.abs(det) > 1e-15
        det_s = np.where(ok, det, 1.0)
        l1 = (px * d2[:, 1] - py * d2[:, 0]) / det_s
        l2 = (d1[:, 0] * py - d1[:, 1] * px) / det_s
        inside = ok & (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
        if inside.any():
            z = a[:, 2] + l1 * (b[:, 2] - a[:, 2]) + l2 * (c[:, 2] - a[:, 2])
            out[qi] = z[inside].max()
    return out


def compute_pivots(vertices, faces, labels, label_names=LABEL_NAMES) -> dict:
    """Pivots from labelled regions: the (x, y) centroid of the region's vertices, z on the
    front-most surface above it. left_eye = eye vertices with x > 0 (the subject's left)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    lab = np.asarray(labels)
    idx = {n: i for i, n in enumerate(label_names)}
    eyes = lab == idx["eyes"]
    regions = {
        "left_eye": eyes & (v[:, 0] > 0),
        "right_eye": eyes & (v[:, 0] < 0),
        "nose": lab == idx["nose"],
        "mouth": (lab == idx["upper_lip"]) | (lab == idx["lower_lip"]),
    }
    out = {}
    for name, m in regions.items():
        if not m.any():
            continue
        cen = v[m].mean(0)
        z = front_surface_z(v, f, cen[None, :2])[0]
        out[name] = np.array([cen[0], cen[1], z if np.isfinite(z) else v[m, 2].max()])
    return out
