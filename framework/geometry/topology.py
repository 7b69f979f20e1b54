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
    unsorted = np.sort(faces, axis=1)
    known = {tuple(r) for r in np.sort(model_faces, axis=1).tolist()}
    n_bad = sum(tuple(r) not in known for r in unsorted.tolist())
    return (
        f"{n_bad} of {len(faces)} triangles are not the face model's (re-triangulated, or the "
        "vertices renumbered by the export): the vertex order must be the model's"
    )
