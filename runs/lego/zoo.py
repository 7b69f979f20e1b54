"""The LeGO style zoo: exemplar operators modelled on the paper's hand-made styles (seed A/E:
Bulldog makeup, Disney Dwarf, Exaggerated smile, Musical Cats, Orc, unicorn horn, without nose,
Pixar child), each an operation on an identity's OWN geometry, so that its ground truth exists
for any identity and expression of the face model.

Every operator takes the vertices V (N, 3) of one face (any identity, any expression) and
returns the stylised vertices. What is fixed is only what an artist's recipe fixes: which
vertices (by index, i.e. by the face model's labels and landmarks, chosen once on the template)
are sculpted, held or smoothed, and the recipe's numbers; every position, normal, centre and
frame the edit uses is measured on V itself. Sculpted edits are ARAP handle deformations
(`drlab.framework.geometry.arap.arap_deform`, Sorkine & Alexa, cotangent weights of V): the
handle vertices are moved, the vertices outside the edited patch are held, ARAP places the rest.
Removals are a smoothing brush: a bi-Laplacian fill of the patch from the identity's own
surrounding surface.

| name | kind | recipe |
|---|---|---|
| unicorn_horn | additive | forehead landmark + 1-ring pulled 0.2 along its own normal |
| cat_ears | additive | two crown landmarks + 1-rings pulled 0.16 up-and-out (Musical Cats) |
| orc_brow | additive | eyebrow vertices pushed 0.04 along their own normals (Orc brow ridge) |
| no_nose | removal | nose patch filled from the identity's own cheeks (without nose) |
| flat_lips | removal | lip patch 85% of the way to the fill from its own surroundings |
| pixar_child | proportion | eyes x1.3 about their own centres, nose x0.7 about its own base |
| long_chin | proportion | chin moved down by 40% of its own mouth-to-chin vector (Dwarf) |
| big_smile | expression | mouth corners moved 0.035 up, 0.02 out, 0.01 back in their own frame |
| caricature | mean-relative | V + 0.8 w (V - V_mean) (styles.py; the old built-in) |

None of these is designed around LeGO's parametrisation; `caricature` (and the old `nose_chin`,
`babyface`) have exactly the functional form of the closed-form `modulation` baseline
(V + m(x) (V - V_mean)), the others do not.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from drlab.framework.geometry.normals import vertex_normals

# ----------------------------------------------------------------------------------- topology


@dataclass(eq=False)
class Topology:
    """Index sets of the face model, chosen once on the template (numpy int64 arrays)."""

    n: int
    faces: np.ndarray
    edges: np.ndarray  # (E, 2) unique undirected edges
    template: np.ndarray  # (N, 3) float64
    labels: np.ndarray
    label_names: tuple

    def label(self, name: str) -> np.ndarray:
        return np.nonzero(self.labels == self.label_names.index(name))[0]

    def nearest(self, point: Sequence[float], front: bool = True) -> int:
        """Template vertex nearest to `point` (x, y[, z]); with only (x, y) the front-most."""
        p = np.asarray(point, dtype=np.float64)
        T = self.template
        if p.size == 2:
            d = np.linalg.norm(T[:, :2] - p, axis=1) - (0.5 * T[:, 2] if front else 0.0)
            d = np.where(T[:, 2] > 0 if front else True, d, np.inf)
            return int(np.argmin(d))
        return int(np.argmin(np.linalg.norm(T - p, axis=1)))

    def ring(self, idx: np.ndarray, k: int = 1) -> np.ndarray:
        """idx and its k-ring neighbours (sorted unique indices)."""
        cur = np.unique(np.asarray(idx, dtype=np.int64))
        a, b = self.edges[:, 0], self.edges[:, 1]
        for _ in range(k):
            m = np.isin(a, cur) | np.isin(b, cur)
            cur = np.unique(np.concatenate([cur, a[m], b[m]]))
        return cur

    def within(self, idx: np.ndarray, radius: float) -> np.ndarray:
        """Vertices within template distance `radius` of any vertex of idx."""
        from scipy.spatial import cKDTree

        tree = cKDTree(self.template[np.asarray(idx)])
        d, _ = tree.query(self.template)
        return np.nonzero(d <= radius)[0]


def topology(fm) -> Topology:
    """The `Topology` of a face model (cached per model arrays)."""
    return _topology_cached(_TopoKey(fm))


class _TopoKey:
    def __init__(self, fm):
        self.fm = fm
        self.key = (fm.n_vertices, int(fm.faces.shape[0]), fm.name, float(fm.template.sum()))

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return self.key == other.key


@functools.lru_cache(maxsize=4)
def _topology_cached(k: _TopoKey) -> Topology:
    fm = k.fm
    f = fm.faces.cpu().numpy().astype(np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return Topology(
        n=fm.n_vertices,
        faces=f,
        edges=np.unique(e, axis=0),
        template=fm.template.detach().cpu().numpy().astype(np.float64),
        labels=fm.labels.cpu().numpy(),
        label_names=tuple(fm.label_names),
    )


def _normals(V: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return vertex_normals(torch.from_numpy(V), torch.from_numpy(faces)).numpy()


# ----------------------------------------------------------------------------------- edits


def arap_handles(
    V: np.ndarray, topo: Topology, moved: np.ndarray, moved_pos: np.ndarray, free: np.ndarray
) -> np.ndarray:
    """ARAP handle edit of V (N,3): `moved` vertices go to `moved_pos`, the `free` patch is
    solved, every other vertex is held. Cotangent weights of V (Sorkine & Alexa, 4 iterations).
    """
    from drlab.framework.geometry.arap import arap_deform

    free = np.setdiff1d(free, moved)
    held = np.setdiff1d(np.arange(topo.n), free)
    pos = V[held].copy()
    pos[np.searchsorted(held, moved)] = moved_pos
    out = arap_deform(
        torch.from_numpy(V),
        torch.from_numpy(topo.faces),
        torch.from_numpy(held),
        torch.from_numpy(pos),
        iters=4,
        laplacian="cotangent",
        system="sorkine",
        min_weight=1e-4,
        differentiate_weights=False,
    )
    return out.detach().numpy()


@functools.lru_cache(maxsize=16)
def _fill_solver(topo_key: int, n: int, edges_bytes: bytes, free_bytes: bytes):
    edges = np.frombuffer(edges_bytes, dtype=np.int64).reshape(-1, 2)
    free = np.frombuffer(free_bytes, dtype=np.int64)
    a, b = edges[:, 0], edges[:, 1]
    w = np.ones(len(edges))
    A = sp.coo_matrix((np.r_[w, w], (np.r_[a, b], np.r_[b, a])), shape=(n, n)).tocsr()
    L = sp.diags(np.asarray(A.sum(1)).ravel()) - A
    M = (L @ L).tocsr()
    held = np.setdiff1d(np.arange(n), free)
    solve = spla.factorized(M[free][:, free].tocsc())
    return solve, M[free][:, held].tocsr(), held


def bilaplacian_fill(V: np.ndarray, topo: Topology, patch: np.ndarray) -> np.ndarray:
    """The smoothing-brush removal: vertices of `patch` replaced by the bi-Laplacian (thin-plate)
    surface spanned by the identity's own surrounding vertices (uniform Laplacian of the
    mesh graph), (N,3) -> (N,3)."""
    patch = np.unique(np.asarray(patch, dtype=np.int64))
    solve, Mfh, held = _fill_solver(
        id(topo), topo.n, topo.edges.tobytes(), np.ascontiguousarray(patch).tobytes()
    )
    out = V.copy()
    rhs = -(Mfh @ V[held])
    out[patch] = np.stack([solve(rhs[:, c]) for c in range(3)], 1)
    return out


# ------------------------------------------------------------------------------- landmarks


@dataclass(eq=False)
class Landmarks:
    """Template vertex indices the recipes refer to."""

    forehead: int
    crown: tuple  # (left, right)
    mouth_corners: tuple  # (left (+x), right)
    chin: int
    nose: np.ndarray
    eyes: tuple  # (left idx array, right idx array)
    brows: np.ndarray
    lips: np.ndarray
    lip_mid: np.ndarray


def landmarks(topo: Topology) -> Landmarks:
    T = topo.template
    lips = np.union1d(topo.label("upper_lip"), topo.label("lower_lip"))
    lip_x = T[lips, 0]
    eyes = topo.label("eyes")
    return Landmarks(
        forehead=topo.nearest((0.0, 0.52)),
        crown=(topo.nearest((0.33, 0.80, 0.25)), topo.nearest((-0.33, 0.80, 0.25))),
        mouth_corners=(int(lips[np.argmax(lip_x)]), int(lips[np.argmin(lip_x)])),
        chin=topo.nearest((0.0, -0.47)),
        nose=topo.label("nose"),
        eyes=(eyes[T[eyes, 0] > 0], eyes[T[eyes, 0] < 0]),
        brows=topo.label("eyebrows"),
        lips=lips,
        lip_mid=lips[np.abs(lip_x) < 0.035],
    )


# --------------------------------------------------------------------------------- recipes


def unicorn_horn(V, topo, lm, height=0.2, radius=0.14):
    """Unicorn horn: the forehead landmark and its 1-ring pulled `height` along the identity's own
    normal there; the patch within `radius` (template distance) solved by ARAP."""
    tip = topo.ring([lm.forehead], 1)
    n = _normals(V, topo.faces)[lm.forehead]
    free = topo.within([lm.forehead], radius)
    return arap_handles(V, topo, tip, V[tip] + height * n, free)


def cat_ears(V, topo, lm, height=0.16, radius=0.16):
    """Musical Cats ears: two crown landmarks + 1-rings pulled `height` along their own normals
    tilted outward; patches within `radius` solved by ARAP."""
    N = _normals(V, topo.faces)
    across = V[lm.eyes[0]].mean(0) - V[lm.eyes[1]].mean(0)  # the face's own left-right axis
    across = across / np.linalg.norm(across)
    moved, pos, free = [], [], []
    for side, c in zip((1.0, -1.0), lm.crown):
        tip = topo.ring([c], 1)
        d = N[c] + 0.35 * side * across
        d = d / np.linalg.norm(d)
        moved.append(tip)
        pos.append(V[tip] + height * d)
        free.append(topo.within([c], radius))
    return arap_handles(V, topo, np.concatenate(moved), np.concatenate(pos), np.concatenate(free))


def orc_brow(V, topo, lm, height=0.04, radius=0.09):
    """Orc brow ridge: the eyebrow vertices pushed `height` along their own normals; the band
    within `radius` solved by ARAP."""
    N = _normals(V, topo.faces)
    b = lm.brows
    free = topo.within(b, radius)
    return arap_handles(V, topo, b, V[b] + height * N[b], free)


def no_nose(V, topo, lm, margin=0.035):
    """Without nose: the nose (label + `margin`) replaced by the bi-Laplacian fill spanned by the
    identity's own surrounding cheeks."""
    return bilaplacian_fill(V, topo, topo.within(lm.nose, margin))


def flat_lips(V, topo, lm, amount=0.85, margin=0.03):
    """Flattened lips: the lip patch moved `amount` of the way to the fill from its own
    surroundings."""
    F = bilaplacian_fill(V, topo, topo.within(lm.lips, margin))
    return V + amount * (F - V)


def _scaled(V, idx, centre, s):
    return centre + s * (V[idx] - centre)


def pixar_child(V, topo, lm, eye_scale=1.3, nose_scale=0.7):
    """Pixar child: each eye scaled `eye_scale` about its own centroid, the nose `nose_scale` about
    its own base (the centroid of the ring around it); ARAP in between."""
    moved, pos, free = [], [], []
    for eye in lm.eyes:
        c = V[eye].mean(0)
        moved.append(eye)
        pos.append(_scaled(V, eye, c, eye_scale))
        free.append(topo.within(eye, 0.08))
    core = lm.nose
    ring = np.setdiff1d(topo.ring(core, 1), core)
    base = V[ring].mean(0)  # the nose's own base: the centroid of the ring around it
    moved.append(core)
    pos.append(_scaled(V, core, base, nose_scale))
    free.append(topo.within(core, 0.06))
    return arap_handles(V, topo, np.concatenate(moved), np.concatenate(pos), np.concatenate(free))


def long_chin(V, topo, lm, amount=0.4, radius=0.07):
    """Long chin (Disney Dwarf): the chin patch moved by `amount` of the identity's own
    mouth-to-chin vector; the lower face below the mouth solved by ARAP."""
    core = topo.within([lm.chin], radius)
    mouth = V[lm.lip_mid].mean(0)
    shift = amount * (V[lm.chin] - mouth)
    T = topo.template
    mouth_y = float(T[lm.lip_mid, 1].mean())
    region = np.nonzero(
        (T[:, 1] < mouth_y - 0.04) & (np.linalg.norm(T - T[lm.chin], axis=1) < 0.4)
    )[0]
    return arap_handles(V, topo, core, V[core] + shift, region)


def big_smile(V, topo, lm, out=0.02, up=0.035, back=0.01):
    """Exaggerated smile: the mouth corners (+1-rings) moved up / out / back in the face's own
    frame (its corner-to-corner axis, its eyes-to-mouth axis, its normals), the lip midline held;
    the mouth patch solved by ARAP."""
    N = _normals(V, topo.faces)
    left, right = lm.mouth_corners
    across = V[left] - V[right]
    across = across / np.linalg.norm(across)
    eye_mid = 0.5 * (V[lm.eyes[0]].mean(0) + V[lm.eyes[1]].mean(0))
    vert = eye_mid - V[lm.lip_mid].mean(0)
    vert = vert - (vert @ across) * across
    vert = vert / np.linalg.norm(vert)
    moved, pos = [], []
    for c, side in ((left, 1.0), (right, -1.0)):
        idx = topo.ring([c], 1)
        moved.append(idx)
        pos.append(V[idx] + side * out * across + up * vert - back * N[c])
    moved.append(lm.lip_mid)
    pos.append(V[lm.lip_mid])
    T = topo.template
    free = np.nonzero(np.linalg.norm(T - T[lm.lip_mid].mean(0), axis=1) < 0.2)[0]
    return arap_handles(V, topo, np.concatenate(moved), np.concatenate(pos), free)


RECIPES = {
    "unicorn_horn": ("additive", unicorn_horn),
    "cat_ears": ("additive", cat_ears),
    "orc_brow": ("additive", orc_brow),
    "no_nose": ("removal", no_nose),
    "flat_lips": ("removal", flat_lips),
    "pixar_child": ("proportion", pixar_child),
    "long_chin": ("proportion", long_chin),
    "big_smile": ("expression", big_smile),
}


def apply_recipe(name: str, fm, V: torch.Tensor) -> torch.Tensor:
    """Apply recipe `name` to vertices (N,3) or (B,N,3) of `fm`'s topology (one mesh at a time;
    float64 internally, float32 out; not differentiable: ground truth and exemplars only)."""
    _, fn = RECIPES[name]
    topo = topology(fm)
    lm = landmarks_of(topo)
    Vn = V.detach().cpu().double().numpy()
    flat = Vn.reshape(-1, topo.n, 3)
    out = np.stack([fn(v, topo, lm) for v in flat]).reshape(Vn.shape)
    return torch.from_numpy(out).to(V.dtype)


@functools.lru_cache(maxsize=4)
def landmarks_of(topo: Topology) -> Landmarks:
    """`landmarks(topo)`, cached per topology object."""
    return landmarks(topo)
