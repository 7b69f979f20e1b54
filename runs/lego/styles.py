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
from drlab.framework.geometry.alignment import Similarity, similarity_transform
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
        ident, sim = to_model_frame(out[0], fm)
        styl = out[1] if sim is None else sim.apply(out[1])
        return ExemplarPair(ident, styl, name=Path(stylized_path).stem, alignment=sim)


# an exemplar pair whose difference a similarity (a move, turn or scale of the whole head)
# explains but for this fraction of it is warned about (the zoo's styles leave 1.1-2.4 of it)
WHOLE_HEAD_FRACTION = 0.2


def pair_problem(identity: torch.Tensor, stylized: torch.Tensor) -> str:
    """'' or why an exemplar pair (N, 3) + (N, 3) cannot be learned from: identical meshes have
    no style (D_T would equal D_S and every output its input)."""
    if bool((identity == stylized).all()):
        return "the stylised mesh equals the identity mesh: there is no style to learn"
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


# A mesh whose best similarity onto the mean face is within these bounds is taken to be in the
# model's frame and used as it is: the model's own identities and expressions need up to 6.4 %
# scale, 2.3 degrees and 0.021 translation (100 sampled identities with and without expression),
# and aligning those would remove part of the identity the codes must fit.
IN_FRAME_SCALE = 0.2  # |s - 1|
IN_FRAME_DEGREES = 10.0
IN_FRAME_TRANSLATION = 0.1  # in units of the mean face's RMS radius


def to_model_frame(
    vertices: torch.Tensor, fm, rounds: int = 5
) -> tuple[torch.Tensor, Optional[Similarity]]:
    """(vertices in the model's frame (N, 3), the similarity applied or None). vertices: (N, 3)
    in the face model's topology, in any frame. Meshes already in the frame (see the bounds
    above) come back unchanged with None.

    Others are aligned onto the model's mean face, then `rounds` times onto the model's own
    least-squares fit of the aligned mesh (its blendshapes, the shape and expression the codes
    will express): aligning to the mean alone would turn a long or wide face towards the mean
    and leave that difference out of the code, so a mesh and a scaled copy would not get the
    same code. The similarity is re-fitted from the original vertices each round."""
    T = fm.template.double()
    V = vertices.double()
    sim = similarity_transform(V, T)
    radius = float(((T - T.mean(0)) ** 2).sum(-1).mean().sqrt())
    if (
        abs(sim.scale - 1.0) <= IN_FRAME_SCALE
        and sim.rotation_degrees <= IN_FRAME_DEGREES
        and float(sim.translation.norm()) <= IN_FRAME_TRANSLATION * radius
    ):
        return vertices, None
    D = torch.cat([fm.shapedirs, fm.exprdirs], -1).double().reshape(-1, fm.n_shape + fm.n_expr)
    for _ in range(max(0, int(rounds))):
        code = torch.linalg.lstsq(D, (sim.apply(V) - T).reshape(-1, 1)).solution
        sim = similarity_transform(V, T + (D @ code).reshape(-1, 3))
    return sim.apply(V).to(vertices.dtype), sim


def load_template_mesh(path, fm, with_faces: bool = False):
    """Vertices (N, 3) float32 of a user's mesh file in `fm`'s vertex order; a one-line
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
    verts = torch.as_tensor(v, dtype=torch.float32)
    return (verts, np.asarray(m.faces, np.int64)) if with_faces else verts
