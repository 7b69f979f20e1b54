"""Ground-truth faces for the NEO-3DF alignment cases (pure functions, torch, deterministic from
a `torch.Generator`).

Three families (the issue's "cases as a user has them"):

* the model's own faces: an identity ``beta`` (and optionally an expression ``psi``) of the face
  model plus the 10 part offsets, blended by the ARAP part blend (`sample_offsets`,
  `sample_expression`): identity, expression and offsets are known, so their errors are
  reported;
* the same, degraded like a face parser's output (blur, label noise: `scenes.face_segments.
  parser_like`; done by the experiment);
* faces OUTSIDE the model's span (`edit_out_of_span`): a face of the first family edited by
  ARAP handle moves that no identity coefficient or part offset reproduces -- left-right
  asymmetries (the offsets and the model's named components are symmetric): the two eyebrows
  and the two eyes moved and tilted / resized independently, the nose tip pushed sideways, the
  mouth rotated in the image plane.
  Only IoU can be reported for them;
* faces OUTSIDE the model's family (`warp_out_of_family`): a face of the first family under a
  smooth random 3D warp (Gaussian displacement bumps at random places of the face and a change
  of its width) made with neither ARAP nor the parts' handles nor any basis of the model, so
  neither the fit's parameters nor its local field on the handles was built around it.

Units: the face model's normalised frame (y up, the face looks toward +z; the face is ~1.1 wide).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

#: pairs of parts that must not cross each other vertically (upper part first)
_STACKED = (("eyebrows", "eyes"), ("nose", "upper_lip"), ("upper_lip", "lower_lip"))

#: the expression components the fit and the expression targets use (mouth and eyes)
EXPRESSION_PARTS = ("jaw_open", "smile", "eye_close", "brow_raise")


def part_extents(face_model, parts: Sequence[str]) -> dict:
    """{part: (y_min, y_max)} of the part's template vertices (model units)."""
    names = tuple(face_model.label_names)
    T = face_model.template
    out = {}
    for p in parts:
        y = T[face_model.labels == names.index(p), 1]
        out[p] = (float(y.min()), float(y.max()))
    return out


def sample_offsets(
    gen: torch.Generator,
    part_y: dict,
    parts: Sequence[str],
    max_y: float,
    max_z: float,
    min_frac: float,
    reach: float,
) -> torch.Tensor:
    """(P, 2) ground-truth (y, z) offsets: |offset| in [min_frac, 1] * max, random signs, y also
    <= reach * the part's height (so the target still overlaps the start), and no part crossing
    the one below it (rejection sampling, 200 tries, then halved)."""
    ext = {p: part_y[p][1] - part_y[p][0] for p in parts}
    pairs = [(a, b) for a, b in _STACKED if a in parts and b in parts]
    k = {p: i for i, p in enumerate(parts)}
    ymax = torch.tensor([min(max_y, reach * ext[p]) for p in parts])
    off = torch.zeros(len(parts), 2)
    for _ in range(200):
        u = torch.rand(len(parts), 2, generator=gen)
        sign = torch.where(torch.rand(len(parts), 2, generator=gen) < 0.5, -1.0, 1.0)
        mag = min_frac + (1 - min_frac) * u
        off = torch.stack([sign[:, 0] * mag[:, 0] * ymax, sign[:, 1] * mag[:, 1] * max_z], 1)
        ok = all(
            (part_y[a][0] + off[k[a], 0]) - (part_y[b][1] + off[k[b], 0])
            >= 0.5 * (part_y[a][0] - part_y[b][1])
            for a, b in pairs
        )
        if ok:
            return off
    return off * 0.5


def sample_expression(
    face_model, gen: torch.Generator, scale: float, components: Sequence[str] = EXPRESSION_PARTS
) -> torch.Tensor:
    """(K_e,) expression code: the named components ~ |N(0, scale^2)| (one-sided: a mild open
    jaw, smile, closing lids, raised brows), all others 0. scale 0 gives the neutral face."""
    psi = torch.zeros(face_model.n_expr)
    if scale <= 0:
        return psi
    draw = torch.randn(len(components), generator=gen).abs() * scale
    for name, v in zip(components, draw.tolist()):
        psi[face_model.expression_index(name)] = v
    return psi


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    """One draw from U(lo, hi) with a random sign."""
    u = float(torch.rand(1, generator=gen))
    s = 1.0 if float(torch.rand(1, generator=gen)) < 0.5 else -1.0
    return s * (lo + (hi - lo) * u)


def _rotate_xy(p: torch.Tensor, centre: torch.Tensor, angle: float) -> torch.Tensor:
    """(n, 3) points rotated by `angle` (radians) about the z axis through `centre` (3,)."""
    c, s = math.cos(angle), math.sin(angle)
    d = p - centre
    return torch.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1) + centre


def edit_out_of_span(
    face_model,
    vertices: torch.Tensor,
    blend,
    gen: torch.Generator,
    strength: float = 1.0,
    iters: int = 2,
) -> tuple[torch.Tensor, dict]:
    """A face outside the model's span: `vertices` (N, 3) edited by ARAP handle moves.

    Handles are the part vertices of `blend` (a `runs.neo3df.part_blend.PartBlend`: every vertex
    of a part's rendered faces) and its far skin anchors (kept where they are); the skin in
    between is solved by
    `framework.geometry.arap.arap_deform` (cotangent Laplacian). The moves are facial
    asymmetries of everyday size (anthropometric orders of magnitude, 1 model unit ~ 150 mm:
    brow-height differences of 1-3 mm, eye-height differences ~1 mm, nasal-tip deviation 1-2.5 mm,
    a mouth-corner height difference of 1-3 mm), fixed before any fit was run on this family
    and scaled by `strength`:

    * eyebrows: the left and right brow move vertically by +-d/2 (opposite signs), d in
      [0.007, 0.02], and each tilts by an independent +-[2, 5] degrees about its centroid (in
      the image plane);
    * eyes: the left and right eye move vertically by +-d/2, d in [0.0035, 0.01], and each gets
      its own width scale 1 +- [0.02, 0.06] about its centroid;
    * nose: sideways (x) by +-[0.007, 0.017], weighted toward the tip
      (exp(-((y - y_tip) / 0.08)^2)), a crooked nose;
    * mouth (both lips): rotated by +-[1.5, 4] degrees about its centroid in the image plane.

    Returns the edited (N, 3) vertices (float64 solve, the input's dtype) and the drawn
    parameters (a dict of floats)."""
    from drlab.framework.geometry.arap import arap_deform

    names = tuple(face_model.label_names)
    V = vertices.detach().double()
    handle_idx, anchor_idx = blend.moving_idx, blend.anchor_idx
    H = V[handle_idx].clone()
    x = V[handle_idx, 0]
    info = {}

    def part(name):  # (H,) bool: handle vertices of that part (shared ones belong to both)
        if name not in blend.parts:
            return torch.zeros(len(handle_idx), dtype=torch.bool)
        return blend.weights[:, blend.parts.index(name)] > 0

    for side in ("left", "right"):  # the subject's left is +x
        info[f"brow_tilt_{side}_deg"] = _uniform(gen, 2.0, 5.0) * strength
        info[f"eye_scale_{side}"] = 1.0 + _uniform(gen, 0.02, 0.06) * strength
    d_b = _uniform(gen, 0.007, 0.02) * strength
    info["brow_dy_left"], info["brow_dy_right"] = 0.5 * d_b, -0.5 * d_b
    d_e = _uniform(gen, 0.0035, 0.01) * strength
    info["eye_dy_left"], info["eye_dy_right"] = 0.5 * d_e, -0.5 * d_e
    info["nose_dx"] = _uniform(gen, 0.007, 0.017) * strength
    info["mouth_rotation_deg"] = _uniform(gen, 1.5, 4.0) * strength

    for side, sgn in (("left", 1.0), ("right", -1.0)):
        m = part("eyebrows") & (sgn * x > 0)
        if m.any():
            c = H[m].mean(0)
            H[m] = _rotate_xy(H[m], c, math.radians(info[f"brow_tilt_{side}_deg"]))
            H[m, 1] += info[f"brow_dy_{side}"]
        m = part("eyes") & (sgn * x > 0)
        if m.any():
            c = H[m].mean(0)
            H[m, 0] = c[0] + (H[m, 0] - c[0]) * info[f"eye_scale_{side}"]
            H[m, 1] += info[f"eye_dy_{side}"]
    m = part("nose")
    if m.any():
        y_tip = float(V[face_model.labels == names.index("nose"), 1].min())
        w = torch.exp(-(((H[m, 1] - y_tip) / 0.08) ** 2))
        H[m, 0] += info["nose_dx"] * w
    m = part("upper_lip") | part("lower_lip")
    if m.any():
        c = H[m].mean(0)
        H[m] = _rotate_xy(H[m], c, math.radians(info["mouth_rotation_deg"]))
    hidx = torch.cat([handle_idx, anchor_idx])
    hpos = torch.cat([H, V[anchor_idx]])
    with torch.no_grad():
        out = arap_deform(
            V, face_model.faces, hidx, hpos, iters=iters, laplacian="cotangent", system="neo3df"
        )
    return out.to(vertices.dtype), info


def warp_out_of_family(
    face_model, vertices: torch.Tensor, gen: torch.Generator, strength: float = 1.0, bumps: int = 5
) -> tuple[torch.Tensor, dict]:
    """A smooth random 3D warp of a face (N, 3) that nothing of the fit parametrises.

    * `bumps` Gaussian displacement fields: centre at a random vertex of the face's front half
      (template z > 0), sigma in [0.08, 0.2] model units (a cheek, a brow ridge, a chin), a
      displacement of length [0.008, 0.025] * strength in a random 3D direction;
    * the face's width scaled by 1 +- [0.02, 0.05] * strength about x = 0 (proportions).

    Sizes are those of `edit_out_of_span`'s edits (a few millimetres on a ~150 mm face), fixed
    before any fit was run on this family. Returns the warped (N, 3) vertices (the input's
    dtype) and the drawn parameters (a dict of floats and lists)."""
    V = vertices.detach().double()
    front = torch.nonzero(face_model.template[:, 2] > 0).ravel()
    info: dict = {"bumps": []}
    field = torch.zeros_like(V)
    for _ in range(int(bumps)):  # a handful of fields, each vectorised over the vertices
        i = int(front[int(torch.randint(len(front), (1,), generator=gen))])
        c = V[i]
        sigma = abs(_uniform(gen, 0.08, 0.2))
        d = torch.randn(3, generator=gen, dtype=torch.float64)
        d = d / d.norm() * abs(_uniform(gen, 0.008, 0.025)) * strength
        w = torch.exp(-((V - c) ** 2).sum(1) / (2 * sigma**2))
        field += w[:, None] * d
        info["bumps"].append({"centre": c.tolist(), "sigma": sigma, "displacement": d.tolist()})
    info["width_scale"] = 1.0 + _uniform(gen, 0.02, 0.05) * strength  # wider or narrower
    out = V + field
    out[:, 0] = out[:, 0] * info["width_scale"]
    return out.to(vertices.dtype), info
