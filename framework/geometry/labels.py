"""Per-vertex labels of a mesh turned into per-face labels, sub-meshes and render groups."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


def face_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Label of each face (F,): the majority label of its three vertices (the first vertex's on a
    three-way tie), so every face belongs to exactly one segment."""
    lab = np.asarray(vertex_labels)[np.asarray(faces)]
    a, b, c = lab[:, 0], lab[:, 1], lab[:, 2]
    return np.where((b == c) & (a != b), b, a)


def label_groups(
    faces: np.ndarray, vertex_labels: np.ndarray, n_labels: int, size: int = 3
) -> list[list[int]]:
    """Greedy grouping of the labels that own faces into sets of <= `size` pairwise NON-adjacent
    labels (no shared vertex), so each set renders in one pass (one RGB channel per label)
    without seams between two emitting sub-meshes."""
    faces = np.asarray(faces)
    fl = face_labels(vertex_labels, faces)
    present = [k for k in range(n_labels) if (fl == k).any()]
    touch = np.zeros((n_labels, int(faces.max()) + 1), bool)
    for k in present:
        touch[k, np.unique(faces[fl == k])] = True
    adjacent = (touch.astype(np.int32) @ touch.T.astype(np.int32)) > 0
    groups: list[list[int]] = []
    for k in sorted(present, key=lambda k: -adjacent[k].sum()):
        for g in groups:
            if len(g) < size and not any(adjacent[k, j] for j in g):
                g.append(k)
                break
        else:
            groups.append([k])
    return groups


@dataclass
class SubMesh:
    """The faces of one label as their own mesh."""

    name: str
    vertex_index: np.ndarray  # (n,) indices into the full vertex array
    faces: np.ndarray  # (f, 3) re-indexed into vertex_index


def split_by_label(
    faces: np.ndarray, vertex_labels: np.ndarray, n_labels: int
) -> list[Optional[SubMesh]]:
    """One sub-mesh per label (None for labels without faces); border vertices are duplicated."""
    fl = face_labels(vertex_labels, faces)
    out: list[Optional[SubMesh]] = []
    for k in range(n_labels):
        fk = np.asarray(faces)[fl == k]
        if len(fk) == 0:
            out.append(None)
            continue
        used, inv = np.unique(fk.ravel(), return_inverse=True)
        out.append(SubMesh(f"seg{k}", used.astype(np.int64), inv.reshape(-1, 3).astype(np.int64)))
    return out
