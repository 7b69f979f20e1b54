"""Face and vertex normals (`framework/geometry/normals.py`) against independent references:
trimesh's area-weighted vertex normals on an irregular mesh, and hand-computed sums."""

import numpy as np
import pytest
import torch
import trimesh

from drlab.framework.geometry.normals import face_normals, vertex_normals


def _fan():
    """One vertex (index 0) shared by a large triangle and three thin ones, all tilted
    differently: area weighting and uniform weighting give normals 10+ degrees apart."""
    v = np.array(
        [[0, 0, 0], [4, 0, 1.5], [0, 4, 0], [-0.3, 0.1, 0.4], [-0.3, -0.2, 0.6], [0.1, -0.3, 0.5]],
        dtype=np.float64,
    )
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    return v, f


def _by_hand(v, f):
    """sum over a vertex's faces of cross(b - a, c - a) (twice the area times the unit
    normal), normalised: the area-weighted vertex normal, one face at a time."""
    n = np.zeros_like(v)
    for a, b, c in f:
        fn = np.cross(v[b] - v[a], v[c] - v[a])
        n[[a, b, c]] += fn
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_vertex_normals_are_area_weighted():
    v, f = _fan()
    ours = vertex_normals(torch.tensor(v), torch.tensor(f)).numpy()
    np.testing.assert_allclose(ours, _by_hand(v, f), atol=1e-12)
    # trimesh's vertex normals (its own sparse incidence sum), fed area-scaled face normals
    m = trimesh.Trimesh(v, f, process=False)

    def unit(n):
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    ref = unit(
        trimesh.geometry.mean_vertex_normals(len(v), f, m.face_normals * m.area_faces[:, None])
    )
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    # the weighting matters on this fan: unit face normals (uniform weights) are >10 deg off
    uniform = unit(trimesh.geometry.mean_vertex_normals(len(v), f, m.face_normals))
    assert np.degrees(np.arccos(np.clip(uniform[0] @ ours[0], -1, 1))) > 10


def test_face_normals_match_trimesh_and_batch_over_leading_dims():
    v, f = _fan()
    m = trimesh.Trimesh(v, f, process=False)
    fn = face_normals(torch.tensor(v), torch.tensor(f)).numpy()
    np.testing.assert_allclose(fn, m.face_normals, atol=1e-12)
    batch = torch.stack([torch.tensor(v), 2.0 * torch.tensor(v)])
    vn = vertex_normals(batch, torch.tensor(f))
    assert vn.shape == (2, len(v), 3)
    np.testing.assert_allclose(vn[0].numpy(), vn[1].numpy(), atol=1e-12)  # scale-free


def test_isolated_vertex_gets_a_zero_normal_and_no_nan():
    v, f = _fan()
    v = np.vstack([v, [[9.0, 9.0, 9.0]]])
    vn = vertex_normals(torch.tensor(v), torch.tensor(f))
    assert torch.isfinite(vn).all() and vn[-1].abs().max() == 0
    assert vn[:-1].norm(dim=-1) == pytest.approx(torch.ones(len(v) - 1), abs=1e-12)
