"""Style operators for LeGO: M_T from M_I, and a ground-truth stylisation for ANY identity and
expression of the face model (evaluation only).

A style is `Style.apply(fm, beta, psi) -> (..., N, 3)` vertices (batched like
`FaceModel.vertices`): the face V(beta, psi) is built, then the style's operator is applied to
V itself (its own landmarks, labels and local frames; `runs/lego/zoo.py`).

- `ZOO` (the evaluation set, >= 8 operators modelled on the paper's hand-made styles, see
  runs/lego/zoo.py): unicorn_horn, cat_ears, orc_brow (additive); no_nose, flat_lips
  (removal / flattening); pixar_child, long_chin (proportions about the identity's own
  landmarks); big_smile (expression-like, from the face's own mouth corners); caricature
  (mean-relative, V + 0.8 w (V - V_mean)).
- `EXTRAS` (the old built-ins, kept as extra rows): nose_chin (V + 1.5 w (V - V_mean) on nose and
  chin), babyface (k = -0.6 over the face), big_nose (the nose x1.5 about its own centroid).

`caricature`, `nose_chin` and `babyface` share the functional form of the closed-form
`modulation` baseline, D + m(x) (D(z) - D(0, z_e)); no other style does.

User exemplars: `ExemplarPair.load(identity_mesh, stylized_mesh, fm)` reads two meshes with the
template's topology (same vertex count and faces); there is no ground truth for other identities
then, so held-out metrics need a built-in style. A pair (or a mesh given to `drlab lego apply`)
outside the face model's frame (other units, turned or moved) is brought into it by the
similarity that maps the identity mesh onto the model's mean face (`to_model_frame`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError
from drlab.framework.faces.model import FACE_EXTENT_RADII, FACE_STRAY_RADII
from drlab.framework.geometry.alignment import Similarity, similarity_transform, stray_vertex
from drlab.framework.geometry.topology import topology_problem

KINDS = ("additive", "removal", "proportion", "expression", "mean-relative")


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
    fn: Callable  # fn(fm, V, beta, psi) -> stylised V (..., N, 3)
    kind: str
    doc: str = ""
    modulation_form: bool = False  # exactly the closed-form modulation's functional form

    def apply(self, fm, beta, psi=None) -> torch.Tensor:
        beta = torch.as_tensor(beta, dtype=torch.float32)
        if psi is None:
            psi = torch.zeros(*beta.shape[:-1], fm.n_expr)
        psi = torch.as_tensor(psi, dtype=torch.float32)
        V = fm.vertices(beta, psi)
        return self.fn(fm, V, beta, psi)

    def apply_vertices(self, fm, V: torch.Tensor) -> torch.Tensor:
        """The style of a mesh given by its vertices (N,3) (mean-relative styles need codes and
        are refused)."""
        if self.modulation_form:
            raise DrlabInputError(f"style {self.name!r} needs the face's code, not vertices")
        return self.fn(fm, V, None, None)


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


def _recipe(name: str):
    def fn(fm, V, beta, psi):
        from drlab.runs.lego.zoo import apply_recipe

        return apply_recipe(name, fm, V)

    return fn


def _zoo_styles() -> Dict[str, Style]:
    from drlab.runs.lego.zoo import RECIPES

    out = {}
    for name, (kind, fn) in RECIPES.items():
        doc = " ".join((fn.__doc__ or "").split())
        out[name] = Style(name, _recipe(name), kind, doc.split("; ")[0].split(". ")[0])
    return out


STYLES: Dict[str, Style] = _zoo_styles()
STYLES["caricature"] = Style(
    "caricature",
    _relative_to_mean("face", 0.8),
    "mean-relative",
    "exaggerate the whole face relative to the mean face (k=0.8)",
    modulation_form=True,
)
ZOO = tuple(STYLES)
STYLES["nose_chin"] = Style(
    "nose_chin",
    _relative_to_mean("nose_chin", 1.5),
    "mean-relative",
    "exaggerate nose and chin relative to the mean face (k=1.5); old built-in",
    modulation_form=True,
)
STYLES["babyface"] = Style(
    "babyface",
    _relative_to_mean("face", -0.6),
    "mean-relative",
    "pull the whole face toward the mean face (k=-0.6); old built-in",
    modulation_form=True,
)
STYLES["big_nose"] = Style(
    "big_nose",
    _scale_about_centroid("nose", 1.5),
    "proportion",
    "enlarge the nose about the identity's own nose centroid (s=1.5); old extra",
)
EXTRAS = ("nose_chin", "babyface", "big_nose")
BUILTIN = ("nose_chin", "caricature", "babyface")  # the three styles of the previous version


def get_style(name: str) -> Style:
    if name not in STYLES:
        raise DrlabInputError(f"unknown style {name!r}; styles: {', '.join(STYLES)}, zoo")
    return STYLES[name]


@dataclass
class ExemplarPair:
    """A user exemplar: M_I and M_T vertices (N,3) on the template's topology."""

    identity: torch.Tensor
    stylized: torch.Tensor
    name: str = "user"
    alignment: Optional[Similarity] = None  # file frame -> model frame, when they differ

    @staticmethod
    def load(identity_path, stylized_path, fm) -> "ExemplarPair":
        """Both meshes in the model's frame: the similarity that aligns the identity mesh (when
        it is outside the frame) moves the stylised one too, so the pair's difference (the style)
        is only rotated and rescaled."""
        out = [load_template_mesh(p, fm) for p in (identity_path, stylized_path)]
        problem = pair_problem(out[0], out[1])
        if problem:
            raise DrlabInputError(f"{stylized_path}: {problem}")
        note = pair_warning(out[0], out[1])
        if note:
            warnings.warn(f"{stylized_path}: {note}", stacklevel=2)
        # aligned in float64, then float32 in the model's frame (near the origin, unit size)
        ident, sim = to_model_frame(out[0], fm)
        styl = out[1] if sim is None else sim.apply(out[1])
        return ExemplarPair(
            ident.float(), styl.float(), name=Path(stylized_path).stem, alignment=sim
        )


# an exemplar pair whose difference a similarity (a move, turn or scale of the whole head)
# explains but for this fraction of it is warned about (the zoo's styles leave 1.1-2.4 of it)
WHOLE_HEAD_FRACTION = 0.2


# an exemplar pair whose vertices differ by at most this fraction of the identity mesh's RMS
# radius differs by rounding (a mesh written again with fewer digits), not by a style
ROUNDING_FRACTION = 1e-5


def pair_problem(identity: torch.Tensor, stylized: torch.Tensor) -> str:
    """'' or why an exemplar pair (N, 3) + (N, 3) cannot be learned from: identical meshes have
    no style (D_T would equal D_S and every output its input), and meshes that differ by
    rounding only (`ROUNDING_FRACTION`) would teach D_T that noise, amplified: measured, a
    pair 8.7e-7 apart (re-written with 6 decimals) added up to 1.8e-4 to other faces."""
    if bool((identity == stylized).all()):
        return "the stylised mesh equals the identity mesh: there is no style to learn"
    a, b = identity.double(), stylized.double()
    radius = float(((a - a.mean(0)) ** 2).sum(-1).mean().sqrt())
    most = float((b - a).norm(dim=-1).max())
    if most <= ROUNDING_FRACTION * radius:
        return (
            f"the stylised mesh differs from the identity mesh by at most {most:.3g} "
            f"({most / radius:.1e} of the face's radius): rounding, not a style to learn"
        )
    return ""


def pair_warning(identity: torch.Tensor, stylized: torch.Tensor) -> Optional[str]:
    """A warning (str) when the exemplar pair's difference is mostly a similarity of the whole
    head (the stylised mesh moved, turned or scaled in the sculpting tool): LeGO would learn
    that move as the style. None otherwise. identity, stylized: (N, 3)."""
    raw = float((stylized.double() - identity.double()).norm(dim=-1).mean())
    sim = similarity_transform(identity, stylized)
    left = float((stylized.double() - sim.apply(identity.double())).norm(dim=-1).mean())
    if raw > 0 and left < WHOLE_HEAD_FRACTION * raw:
        return (
            f"it differs from the identity mesh by {raw:.3g} on average, and all but {left:.3g} "
            "of that is a move, turn or scale of the whole head: LeGO learns it as the style "
            "(was the stylised mesh moved in the sculpting tool?)"
        )
    return None


# A mesh the face model reproduces as it is, to this fraction of the mean face's RMS radius
# (mean vertex distance of its least-squares codes), is in the model's frame and used as it is:
# the model's own identities and expressions, read from a file, fit to ~2e-8 of it (float32
# rounding), a face turned by 0.1 degree to ~1e-3 of it, one scaled by 1.0001 to ~1e-5.
EXACT_FIT = 1e-6
ALIGN_MAX_ROUNDS = 200


def to_model_frame(
    vertices: torch.Tensor, fm, max_rounds: int = ALIGN_MAX_ROUNDS
) -> tuple[torch.Tensor, Optional[Similarity]]:
    """(vertices in the model's frame (N, 3), the similarity applied or None). vertices: (N, 3)
    in the face model's topology, in any frame (other units, turned, moved). A mesh the model's
    codes reproduce as it is (`EXACT_FIT`) comes back unchanged with None.

    Any other mesh is aligned, and the result depends on its shape only, not on its frame: the
    same mesh scaled, turned or moved gets the same vertices back, and `drlab lego apply` the
    same style mapped back into its frame (exact up to float rounding). The scale is the one
    that maps the mesh onto the model's mean face (Umeyama): the model's shape codes express a
    uniform scale of the face themselves, so the scale cannot be read off the fit, and a
    scale kept at 1 for a face that is 10 % larger was measured to add 9-12 % of the style's
    size to its error (the code fits a larger face, whose style is not the scaled style). The
    rotation and translation are those that bring the mesh onto the model's own least-squares
    fit of it (its blendshapes), refitted until they stop changing (at most `max_rounds`):
    aligning onto the mean face alone leaves up to 2.3 degrees of turn in a face the model
    holds exactly. Before, a mesh within 10 degrees, 20 % of scale and a tenth of the face's
    size of the mean face was used as it was, and a face turned by 9.9 degrees got a style
    17 % of its size wrong."""
    T = fm.template.double()
    V = vertices.double()
    D = torch.cat([fm.shapedirs, fm.exprdirs], -1).double().reshape(-1, fm.n_shape + fm.n_expr)
    pinv = torch.linalg.pinv(D)

    def model_fit(X: torch.Tensor) -> torch.Tensor:  # the model's least-squares fit of X (N, 3)
        return T + (D @ (pinv @ (X - T).reshape(-1))).reshape(-1, 3)

    radius = float(((T - T.mean(0)) ** 2).sum(-1).mean().sqrt())
    if float((model_fit(V) - V).norm(dim=-1).mean()) <= EXACT_FIT * radius:
        return vertices, None
    scale = similarity_transform(V, T).scale
    sim = similarity_transform(V, T, scale=scale)
    for _ in range(max(0, int(max_rounds))):
        new = similarity_transform(V, model_fit(sim.apply(V)), scale=scale)
        moved = max(
            float((new.rotation - sim.rotation).abs().max()),
            float((new.translation - sim.translation).abs().max()) / radius,
        )
        sim = new
        if moved < 1e-12:
            break
    return sim.apply(V).to(vertices.dtype), sim


def load_template_mesh(path, fm, with_faces: bool = False):
    """Vertices (N, 3) float64 (the file's own values: float32 would round a face 1e4 units
    from the origin by 1e-3) of a user's mesh file in `fm`'s vertex order; a one-line
    `DrlabInputError` naming the file and the problem otherwise. The file's faces only have to
    be the model's triangles: in any order, each starting at any corner (as some exporters and
    quad round trips write them). with_faces: (vertices, the file's own faces (F, 3) int64),
    for writing a result in the user's face order (`drlab lego apply`)."""
    from drlab.framework.geometry.mesh import load_mesh

    m = load_mesh(path)
    if m.n_vertices != fm.n_vertices:
        raise DrlabInputError(
            f"{path}: {m.n_vertices} vertices, the face model has {fm.n_vertices} (not its "
            "topology: another mesh, or vertices merged, split or added by an export; keep the "
            "vertex order: trimesh process=False, no merge by distance or subdivision)"
        )
    problem = topology_problem(np.asarray(m.faces), fm.faces.numpy())
    if problem:
        raise DrlabInputError(f"{path}: {problem}")
    v = m.positions64()
    if not np.isfinite(v).all():
        raise DrlabInputError(f"{path}: non-finite vertex coordinates")
    far = stray_vertex(v, FACE_STRAY_RADII)
    if far is not None:
        k, ratio = far
        raise DrlabInputError(
            f"{path}: vertex {k + 1} (counting from 1) lies {ratio:.3g} times the face's median "
            f"radius from its centre (a face's own lie within {FACE_EXTENT_RADII:g}): a stray "
            "vertex, which would set the whole mesh's alignment; fix or remove it"
        )
    verts = torch.as_tensor(v, dtype=torch.float64)
    return (verts, np.asarray(m.faces, np.int64)) if with_faces else verts
