"""Per-face labels and the render groups of the projective segments path
(`framework/geometry/labels.py`), checked by their defining properties."""

import numpy as np
import pytest

from drlab.framework.faces.builtin import builtin_face
from drlab.framework.geometry.labels import face_labels, label_groups


def _check_groups(groups, faces, vertex_labels, n_labels, size):
    """Every label that owns a face in exactly one group; at most `size` labels per group; no
    two labels of a group share a vertex (their faces' corners)."""
    fl = face_labels(vertex_labels, faces)
    present = sorted({int(k) for k in fl})
    flat = [k for g in groups for k in g]
    assert sorted(flat) == present and len(flat) == len(set(flat))
    corners = {k: set(np.unique(faces[fl == k]).tolist()) for k in present}
    for g in groups:
        assert 1 <= len(g) <= size, groups
        for i, a in enumerate(g):
            for b in g[i + 1 :]:
                assert not corners[a] & corners[b], (a, b, groups)


def test_face_labels_take_the_majority_of_the_corners():
    vl = np.array([0, 0, 1, 1, 2, 2])
    f = np.array([[0, 1, 2], [2, 3, 0], [0, 2, 4], [4, 5, 3]])
    # (0, 0, 1) -> 0; (1, 1, 0) -> 1; three-way tie -> the first corner's; (2, 2, 1) -> 2
    assert face_labels(vl, f).tolist() == [0, 1, 0, 2]


@pytest.mark.parametrize("size", [1, 2, 3])
def test_label_groups_of_many_separate_islands(size):
    """Seven labelled triangles that share no vertex: groups of exactly `size` (the last one
    smaller), never more."""
    faces = np.arange(21).reshape(7, 3)
    vl = np.repeat(np.arange(7), 3)
    groups = label_groups(faces, vl, 7, size=size)
    _check_groups(groups, faces, vl, 7, size)
    lens = sorted((len(g) for g in groups), reverse=True)
    assert len(groups) == -(-7 // size) and lens[:-1] == [size] * (len(groups) - 1), groups


def test_label_groups_of_the_builtin_face():
    fm = builtin_face(16)
    faces, vl = fm.faces.numpy(), fm.labels.numpy()
    groups = label_groups(faces, vl, len(fm.label_names), size=3)
    _check_groups(groups, faces, vl, len(fm.label_names), 3)
    # a label with no face of its own is in no group
    vl2 = vl.copy()
    vl2[vl2 == fm.label_names.index("nose")] = 0
    groups2 = label_groups(faces, vl2, len(fm.label_names), size=3)
    assert fm.label_names.index("nose") not in [k for g in groups2 for k in g]
    _check_groups(groups2, faces, vl2, len(fm.label_names), 3)
