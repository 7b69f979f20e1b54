"""Each recipe of the LeGO style zoo (`runs/lego/zoo.py`) does what its table row says, measured
in the face's own frame by this test (its own normals from trimesh, its own axes): the zoo is
the ground truth of every held-out LeGO number, so a sign or scale slip in a recipe would move
every table without failing anything else."""

import numpy as np
import pytest
import torch
import trimesh
from reference_caster import unit

from drlab.framework.faces.builtin import builtin_face
from drlab.runs.lego.zoo import RECIPES, apply_recipe, landmarks_of, topology


@pytest.fixture(scope="module")
def face():
    """(fm, V (N, 3) float64 of a random identity with an expression, its unit area-weighted
    vertex normals (trimesh), the landmarks)."""
    fm = builtin_face(16)
    g = torch.Generator().manual_seed(4)
    V = fm.vertices(torch.randn(fm.n_shape, generator=g), fm.expression(smile=0.3, jaw_open=0.2))
    Vn = V.double().numpy()
    f = fm.faces.numpy()
    m = trimesh.Trimesh(Vn, f, process=False)
    N = unit(
        trimesh.geometry.mean_vertex_normals(len(Vn), f, m.face_normals * m.area_faces[:, None])
    )
    return fm, V, Vn, N, landmarks_of(topology(fm))


def _moved(fm, V, name):
    return apply_recipe(name, fm, V).double().numpy() - V.double().numpy()


def test_every_recipe_is_checked_here():
    assert set(RECIPES) == {
        "unicorn_horn", "cat_ears", "orc_brow", "no_nose", "flat_lips", "pixar_child",
        "long_chin", "big_smile",
    }  # fmt: skip


def test_unicorn_horn_and_orc_brow_push_along_the_faces_own_normals(face):
    fm, V, Vn, N, lm = face
    d = _moved(fm, V, "unicorn_horn")
    np.testing.assert_allclose(d[lm.forehead], 0.2 * N[lm.forehead], atol=1e-5)
    d = _moved(fm, V, "orc_brow")
    np.testing.assert_allclose(d[lm.brows], 0.04 * N[lm.brows], atol=1e-5)


def test_cat_ears_rise_along_the_normal_tilted_outward(face):
    fm, V, Vn, N, lm = face
    d = _moved(fm, V, "cat_ears")
    across = unit(Vn[lm.eyes[0]].mean(0) - Vn[lm.eyes[1]].mean(0))  # toward the +x eye
    for side, c in zip((1.0, -1.0), lm.crown):
        want = 0.16 * unit(N[c] + 0.35 * side * across)
        np.testing.assert_allclose(d[c], want, atol=1e-5)
        assert side * d[c] @ across > 0.04  # each ear leans away from the other


def test_big_smile_moves_the_corners_up_out_and_back(face):
    fm, V, Vn, N, lm = face
    d = _moved(fm, V, "big_smile")
    left, right = lm.mouth_corners
    across = unit(Vn[left] - Vn[right])
    up = 0.5 * (Vn[lm.eyes[0]].mean(0) + Vn[lm.eyes[1]].mean(0)) - Vn[lm.lip_mid].mean(0)
    up = unit(up - (up @ across) * across)  # the eyes-from-mouth axis across the corners
    for side, c in ((1.0, left), (-1.0, right)):
        np.testing.assert_allclose(d[c], 0.02 * side * across + 0.035 * up - 0.01 * N[c], atol=1e-5)
    np.testing.assert_allclose(d[lm.lip_mid], 0.0, atol=1e-6)  # the midline is held


def test_long_chin_moves_the_chin_by_its_own_mouth_to_chin_vector(face):
    fm, V, Vn, N, lm = face
    d = _moved(fm, V, "long_chin")
    want = 0.4 * (Vn[lm.chin] - Vn[lm.lip_mid].mean(0))
    np.testing.assert_allclose(d[lm.chin], want, atol=1e-5)
    assert want[1] < -0.05  # down the face


def test_pixar_child_scales_eyes_about_their_centres_and_the_nose_about_its_base(face):
    fm, V, Vn, N, lm = face
    out = Vn + _moved(fm, V, "pixar_child")
    for eye in lm.eyes:
        c = Vn[eye].mean(0)
        np.testing.assert_allclose(out[eye], c + 1.3 * (Vn[eye] - c), atol=1e-5)
    ring = np.setdiff1d(topology(fm).ring(lm.nose, 1), lm.nose)
    base = Vn[ring].mean(0)  # the ring itself is free: the base is measured before the edit
    np.testing.assert_allclose(out[lm.nose], base + 0.7 * (Vn[lm.nose] - base), atol=1e-5)


def _laplacian_norm(V, faces, idx):
    """Mean length of the umbrella Laplacian (mean of the 1-ring minus the vertex) over idx."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    n = len(V)
    s, deg = np.zeros_like(V), np.zeros(n)
    for a, b in ((e[:, 0], e[:, 1]), (e[:, 1], e[:, 0])):
        np.add.at(s, a, V[b])
        np.add.at(deg, a, 1.0)
    return float(np.linalg.norm(s[idx] / deg[idx, None] - V[idx], axis=1).mean())


def test_removals_take_the_feature_away(face):
    """no_nose: the nose tip goes back into the face by most of the nose's height and the nose's
    curvature (umbrella Laplacian) falls by half or more; flat_lips: the lips' curvature drops
    (85 % of the way toward a fill that is itself curved)."""
    fm, V, Vn, N, lm = face
    f = fm.faces.numpy()
    d = _moved(fm, V, "no_nose")
    tip = lm.nose[np.argmax(Vn[lm.nose] @ N[lm.nose].mean(0))]
    assert d[tip] @ N[tip] < -0.08, d[tip] @ N[tip]
    # (measured 0.36: the bi-Laplacian fill is smooth, not flat)
    assert _laplacian_norm(Vn + d, f, lm.nose) < 0.5 * _laplacian_norm(Vn, f, lm.nose)
    out = Vn + _moved(fm, V, "flat_lips")
    before, after = _laplacian_norm(Vn, f, lm.lips), _laplacian_norm(out, f, lm.lips)
    assert after < 0.7 * before, (before, after)  # measured 0.53 (the fill is curved too)


def test_topology_rings_are_every_vertex_sharing_a_face():
    """`Topology.ring(idx, k)`: idx and every vertex reachable over k edges, counted from the
    faces themselves (both directions of every edge), for a landmark and for a region."""
    fm = builtin_face(16)
    topo = topology(fm)
    f = fm.faces.numpy()

    def ring_by_faces(idx, k):
        cur = set(int(i) for i in idx)
        for _ in range(k):
            cur |= {int(j) for tri in f if cur & set(tri.tolist()) for j in tri}
        return sorted(cur)

    lm = landmarks_of(topo)
    for idx, k in (([lm.forehead], 1), ([lm.chin], 2), (lm.nose[:5], 1)):
        assert topo.ring(idx, k).tolist() == ring_by_faces(idx, k), (idx, k)
    assert len(topo.ring([lm.forehead], 1)) >= 5  # a vertex and its neighbours, all around
