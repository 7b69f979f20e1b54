"""Whether a mesh's faces are a model's triangles: the same triangles over the same vertices in
any face order and from any starting corner (as exporters and quad round trips write them), and
if not, how they differ. Used where a user's mesh must be in a face model's topology
(`drlab lego apply`, LeGO exemplar pairs, `drlab render` of a mesh of the built-in face)."""

from __future__ import annotations

import numpy as np


def oriented_rows(faces) -> np.ndarray:
    """(F, 3) triangles, each rotated to start at its smallest index (orientation kept), rows
    sorted: equal for two triangle lists that differ only in face order and starting corner."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    k = f.argmin(axis=1)
    rot = f[np.arange(len(f))[:, None], (k[:, None] + np.arange(3)) % 3]
    return rot[np.lexsort(rot.T[::-1])]


def topology_problem(faces, model_faces) -> str:
    """'' when `faces` (F, 3) are the model's triangles `model_faces` (F_m, 3) over the same
    vertices (any face order, any starting corner), else one sentence saying how they differ:
    the count, the winding (flipped normals or a mirroring export) or the triangles (a
    re-triangulation or vertices renumbered)."""
    if faces.shape == model_faces.shape and np.array_equal(faces, model_faces):
        return ""
    if len(faces) != len(model_faces):
        return (
            f"{len(faces)} triangles, the face model has {len(model_faces)}: faces were added, "
            "removed or split (it must keep the model's topology)"
        )
    mine, model = oriented_rows(faces), oriented_rows(model_faces)
    if np.array_equal(mine, model):
        return ""
    if np.array_equal(oriented_rows(faces[:, ::-1]), model):
        return (
            "every face is wound the other way round (flipped normals, a mirroring export or "
            "renumbered vertices)"
        )
    unsorted = [tuple(r) for r in np.sort(faces, axis=1).tolist()]
    model_sets = [tuple(r) for r in np.sort(model_faces, axis=1).tolist()]
    known = set(model_sets)
    n_bad = sum(r not in known for r in unsorted)
    if n_bad:
        return (
            f"{n_bad} of {len(faces)} triangles are not the face model's (re-triangulated, or "
            "the vertices renumbered by the export): the vertex order must be the model's"
        )
    # every triangle is one of the model's: some twice (and others missing), or some turned over
    n_dup = len(unsorted) - len(set(unsorted))
    if n_dup:
        gone = [r for r in model_sets if r not in set(unsorted)]
        return (
            f"{n_dup} triangle(s) appear twice and {len(gone)} of the face model's are missing "
            f"(the first: vertices {', '.join(str(i + 1) for i in gone[0])}, counting from 1): "
            "the mesh must hold each of the model's triangles once"
        )
    wound = {tuple(r) for r in oriented_rows(model_faces).tolist()}
    n_flip = sum(tuple(r) not in wound for r in oriented_rows(faces).tolist())
    return (
        f"{n_flip} of {len(faces)} triangles are wound the other way round from the face "
        "model's (flipped in an editor?): their normals point inwards"
    )


def winding_flips(faces) -> np.ndarray:
    """(F,) bool: the faces to turn over (swap two corners) so that every two faces sharing a
    manifold edge (exactly two faces) traverse it in opposite directions, i.e. a consistent
    winding; each connected piece keeps the winding of the majority of its faces, so a
    consistently wound mesh (inward or outward) gives all False.

    faces: (F, 3) int triangles. Vectorised: the relative flip of two faces is the parity of
    the inconsistent edges on any path between them (one value on an orientable piece), read
    as the parity of a shortest-path length with weights 2 (consistent edge) and 1
    (inconsistent), so one Dijkstra run over the face graph finds every flip. Non-manifold
    edges (three or more faces) are not followed; on a non-orientable piece (a Moebius strip)
    some pair stays inconsistent."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra

    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n_f = len(f)
    if n_f == 0:
        return np.zeros(0, bool)
    he = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)  # (3F, 2)
    face_of = np.repeat(np.arange(n_f), 3)
    key = np.sort(he, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    new = np.ones(len(ks), bool)
    new[1:] = (ks[1:] != ks[:-1]).any(1)
    group = np.cumsum(new) - 1  # (3F,) undirected edge id of each sorted half-edge
    count = np.bincount(group)
    first = np.flatnonzero(new)
    pair = first[count == 2]  # manifold edges: sorted positions pair, pair + 1
    h1, h2 = order[pair], order[pair + 1]
    g1, g2 = face_of[h1], face_of[h2]
    keep = g1 != g2
    h1, h2, g1, g2 = h1[keep], h2[keep], g1[keep], g2[keep]
    if len(g1) == 0:
        return np.zeros(n_f, bool)
    consistent = he[h1, 0] == he[h2, 1]  # opposite directions
    w = np.where(consistent, 2.0, 1.0)
    adj = coo_matrix((np.r_[w, w], (np.r_[g1, g2], np.r_[g2, g1])), shape=(n_f, n_f)).tocsr()
    adj.sum_duplicates()  # two faces sharing two edges: weights add (parity of the sum)
    n_comp, comp = connected_components(adj, directed=False)
    roots = np.unique(comp, return_index=True)[1]  # the first face of each piece
    dist = dijkstra(adj, directed=False, indices=roots, min_only=True)
    flip = (np.rint(dist).astype(np.int64) % 2) == 1
    # each piece keeps its majority winding
    flipped = np.bincount(comp, weights=flip, minlength=n_comp)
    size = np.bincount(comp, minlength=n_comp)
    invert = flipped * 2 > size
    return flip ^ invert[comp]


def consistently_wound(faces) -> np.ndarray:
    """(F, 3) int64 `faces` with the faces of `winding_flips` turned over (corners 1 and 2
    swapped, so corner 0 stays first); the same array when nothing flips."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    flip = winding_flips(f)
    if not flip.any():
        return f
    out = f.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out
