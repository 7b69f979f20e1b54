"""Built-in procedural face model: determinism, counts, labels, pivots, expressions, topology."""

import pickle
import sys
import types

import numpy as np
import pytest
import torch

from drlab.framework.errors import DrlabInputError, MeshError
from drlab.framework.faces.builtin import builtin_face
from drlab.framework.faces.flame import load_flame
from drlab.framework.faces.model import LABEL_NAMES, compute_pivots
from drlab.framework.geometry.mesh import normalize_unit_sphere, self_intersections


@pytest.fixture(scope="module")
def fm():
    return builtin_face()


def _face_normals(v, f):
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_deterministic_and_cached_copy(fm):
    other = builtin_face()
    for name in ("template", "shapedirs", "exprdirs", "faces", "labels", "uvs"):
        assert torch.equal(getattr(fm, name), getattr(other, name)), name
    # a fresh object each call: editing one does not poison the cache
    other.template += 1.0
    assert torch.equal(builtin_face().template, fm.template)


def test_counts_and_dtypes(fm):
    assert 3000 <= fm.n_vertices <= 6000
    assert fm.n_shape >= 20 and fm.n_expr >= 10
    assert fm.template.dtype == torch.float32 and fm.faces.dtype == torch.int64
    assert fm.shapedirs.shape == (fm.n_vertices, 3, fm.n_shape)
    assert fm.exprdirs.shape == (fm.n_vertices, 3, fm.n_expr)
    assert fm.uvs.shape == (fm.n_vertices, 2) and bool(((fm.uvs >= 0) & (fm.uvs <= 1)).all())
    assert list(fm.expression_names[:4]) == ["jaw_open", "smile", "brow_raise", "eye_close"]
    assert len(set(fm.expression_names)) == fm.n_expr and len(fm.shape_names) == fm.n_shape


def test_resolutions_for_benchmarks():
    assert 800 <= builtin_face(13).n_vertices <= 1300
    assert 14000 <= builtin_face(52).n_vertices <= 18000


def test_normalised_coordinates(fm):
    v = fm.template.numpy()
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(1.0, abs=1e-5)
    _, norm = normalize_unit_sphere(fm.mesh())
    assert np.allclose(norm.center, 0, atol=1e-5) and norm.scale == pytest.approx(1.0, abs=1e-5)
    # face toward +z: the nose pivot is the front-most feature, head taller than wide
    assert fm.pivots["nose"][2] > 0.6
    ext = v.max(0) - v.min(0)
    assert ext[1] > ext[0]


def test_labels_present_with_sensible_sizes(fm):
    counts = np.bincount(fm.labels.numpy(), minlength=len(LABEL_NAMES))
    assert fm.label_names == LABEL_NAMES
    n = fm.n_vertices
    assert counts[0] > 0.8 * n  # mostly skin
    for i in range(1, len(LABEL_NAMES)):
        assert 10 <= counts[i] <= 0.05 * n, (LABEL_NAMES[i], counts[i])
    v = fm.template.numpy()
    for name in LABEL_NAMES[1:]:
        m = fm.label_mask(name).numpy()
        assert (v[m, 2] > 0.3).all(), name  # on the front of the head
        if name in ("nose", "upper_lip", "lower_lip"):
            assert abs(v[m, 0].mean()) < 1e-3  # symmetric, on the midline


def test_pivots_near_lego_positions(fm):
    target = {
        "left_eye": (0.25, 0.2),
        "right_eye": (-0.25, 0.2),
        "nose": (0.0, 0.0),
        "mouth": (0.0, -0.25),
    }
    v = fm.template.numpy()
    for k, (x, y) in target.items():
        p = fm.pivots[k].numpy()
        assert abs(p[0] - x) < 0.1 and abs(p[1] - y) < 0.1, (k, p)
        # z is on the front surface: a vertex lies close to the pivot
        assert np.linalg.norm(v - p, axis=1).min() < 0.05, k
    # derived from the labels, not hard-coded: recomputing from the arrays gives the same values
    again = compute_pivots(v, fm.faces.numpy(), fm.labels.numpy())
    for k in target:
        assert np.allclose(again[k], fm.pivots[k].numpy(), atol=1e-5)
    # each pivot's (x, y) is its region's centroid: the eye labels split by side, the mouth
    # both lips together
    names = list(fm.label_names)
    lab = fm.labels.numpy()
    regions = {
        "left_eye": (lab == names.index("eyes")) & (v[:, 0] > 0),
        "right_eye": (lab == names.index("eyes")) & (v[:, 0] < 0),
        "nose": lab == names.index("nose"),
        "mouth": np.isin(lab, [names.index("upper_lip"), names.index("lower_lip")]),
    }
    for k, m in regions.items():
        np.testing.assert_allclose(fm.pivots[k].numpy()[:2], v[m, :2].mean(0), atol=1e-6)


def _region_mean(fm, v, name, extra=None):
    m = fm.label_mask(name).numpy()
    if extra is not None:
        m = m & extra
    return v[m].mean(0)


def test_jaw_open_opens_mouth(fm):
    t = fm.template.numpy()
    v = fm.vertices(psi=fm.expression(jaw_open=1.0)).numpy()
    gap0 = _region_mean(fm, t, "upper_lip")[1] - _region_mean(fm, t, "lower_lip")[1]
    gap1 = _region_mean(fm, v, "upper_lip")[1] - _region_mean(fm, v, "lower_lip")[1]
    assert gap1 - gap0 > 0.03
    # the upper lip and the eyes stay put
    up = fm.label_mask("upper_lip").numpy()
    assert np.abs(v[fm.label_mask("eyes").numpy()] - t[fm.label_mask("eyes").numpy()]).max() < 1e-6
    assert np.abs(v[up] - t[up]).mean() < 0.01


def test_smile_raises_mouth_corners(fm):
    t = fm.template.numpy()
    v = fm.vertices(psi=fm.expression(smile=1.0)).numpy()
    lips = (fm.label_mask("upper_lip") | fm.label_mask("lower_lip")).numpy()
    xs = np.abs(t[:, 0])
    corners = lips & (xs > np.quantile(xs[lips], 0.8))
    centre = lips & (xs < 0.03)
    dy_corner = (v[corners, 1] - t[corners, 1]).mean()
    dy_centre = (v[centre, 1] - t[centre, 1]).mean()
    assert dy_corner > 0.01 and dy_corner > 2 * dy_centre
    assert (np.sign(t[corners, 0]) * (v[corners, 0] - t[corners, 0])).mean() > 0  # outward


def test_eye_close_and_brow_raise(fm):
    t = fm.template.numpy()
    eyes = fm.label_mask("eyes").numpy()
    centre_y = t[eyes, 1].mean()
    upper = eyes & (t[:, 1] > centre_y + 0.01)
    v = fm.vertices(psi=fm.expression(eye_close=1.0)).numpy()
    assert (v[upper, 1] - t[upper, 1]).mean() < -0.01
    v = fm.vertices(psi=fm.expression(brow_raise=1.0)).numpy()
    brows = fm.label_mask("eyebrows").numpy()
    assert (v[brows, 1] - t[brows, 1]).mean() > 0.01
    assert (
        np.abs(v[fm.label_mask("lower_lip").numpy()] - t[fm.label_mask("lower_lip").numpy()]).max()
        < 1e-3
    )


def test_linearity_padding_and_batching(fm):
    g = torch.Generator().manual_seed(0)
    b1, p1 = fm.sample_codes(1, generator=g)
    b2, p2 = fm.sample_codes(1, generator=g)
    T = fm.template
    lhs = fm.vertices(b1[0] + b2[0], p1[0] + p2[0]) - T
    rhs = (fm.vertices(b1[0], p1[0]) - T) + (fm.vertices(b2[0], p2[0]) - T)
    assert torch.allclose(lhs, rhs, atol=1e-5)
    # short codes are zero-padded
    short = torch.tensor([0.7, -0.3])
    full = torch.zeros(fm.n_shape)
    full[:2] = short
    assert torch.allclose(fm.vertices(short), fm.vertices(full))
    # batching: (B,K) -> (B,N,3), row b equals the single-code result
    beta, psi = fm.sample_codes(3, generator=g, scale=0.8)
    vb = fm.vertices(beta, psi)
    assert vb.shape == (3, fm.n_vertices, 3)
    for i in range(3):
        assert torch.allclose(vb[i], fm.vertices(beta[i], psi[i]), atol=1e-6)
    with pytest.raises(ValueError):
        fm.vertices(torch.zeros(fm.n_shape + 1))
    # differentiable in the codes
    beta = torch.zeros(fm.n_shape, requires_grad=True)
    fm.vertices(beta).sum().backward()
    assert torch.allclose(beta.grad, fm.shapedirs.double().sum((0, 1)).float(), atol=1e-3)


def test_self_intersection_detector_sees_a_real_one(fm):
    # independent sanity check of the detector used below: a negative jaw_open pushes the
    # lower lip up through the upper lip (documented), the detector must see that
    v = fm.vertices(psi=fm.expression(jaw_open=-1.5)).numpy()
    assert len(self_intersections(v, fm.faces.numpy())) > 0
    assert len(self_intersections(fm.template.numpy(), fm.faces.numpy())) == 0


def test_manifold_outward_no_degenerate(fm):
    mesh = fm.mesh()
    tm = mesh.to_trimesh()
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0.5  # outward orientation: positive signed volume
    assert mesh.face_areas().min() > 1e-6
    # no vertex shared by too many faces (clean cube-sphere valence)
    assert np.bincount(mesh.faces.ravel()).max() <= 8


def test_moderate_codes_keep_orientation(fm):
    """At |beta| <= 2 (random codes and all-+-2 extremes) and moderate expressions: no edge crosses
    a face (exact self-intersection test), no face flips relative to the template, volume stays
    positive, the nose stays in front of the eyes."""
    f = fm.faces.numpy()
    n0 = _face_normals(fm.template.numpy().astype(np.float64), f)
    g = torch.Generator().manual_seed(1)
    beta, psi = fm.sample_codes(6, generator=g, scale=1.0, expr_scale=0.5)
    beta = beta.clamp(-2, 2)
    extremes = [torch.full((fm.n_shape,), 2.0), torch.full((fm.n_shape,), -2.0)]
    codes = [(beta[i], psi[i]) for i in range(6)] + [(e, None) for e in extremes]
    codes += [(None, fm.expression(jaw_open=1.5)), (None, fm.expression(smile=1.5, eye_close=1.0))]
    for b, p in codes:
        v = fm.vertices(b, p).numpy().astype(np.float64)
        n = _face_normals(v, f)
        assert (np.sum(n * n0, axis=1) > 0.0).all()
        tm = fm.mesh(b, p).to_trimesh()
        assert tm.volume > 0.5
        assert len(self_intersections(v, f)) == 0
        nose = fm.label_mask("nose").numpy()
        assert v[nose, 2].max() > v[fm.label_mask("eyes").numpy(), 2].max() + 0.1


def test_mesh_and_to(fm):
    m = fm.mesh(psi=fm.expression(jaw_open=0.5))
    assert m.labels.shape == (fm.n_vertices,) and m.label_names == LABEL_NAMES
    assert m.uvs.shape == (fm.n_vertices, 2)
    f64 = fm.to(dtype=torch.float64)
    assert f64.template.dtype == torch.float64 and f64.faces.dtype == torch.int64
    assert f64.pivots["nose"].dtype == torch.float64


# ----------------------------------------------------------------------------------------------
# FLAME-layout loader
# ----------------------------------------------------------------------------------------------


def _tiny_flame(n_shape=4, n_expr=3):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(ico.vertices, dtype=np.float64) * 0.1  # metres, like FLAME
    f = np.asarray(ico.faces, dtype=np.uint32)
    rng = np.random.default_rng(0)
    sd = rng.normal(scale=1e-3, size=(len(v), 3, n_shape + n_expr))
    return v, f, sd


@pytest.fixture
def fake_chumpy():
    """Modules chumpy / chumpy.ch whose Ch pickles like chumpy's (state dict, array in 'x')."""
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch", "chumpy.reordering")}
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")
    reordering = types.ModuleType("chumpy.reordering")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)
            self._parents = {}
            self._cache = {"r": None}
            self._dirty_vars = set()
            self.dterms = ()

        def __getstate__(self):  # what chumpy does: drop the weakref dicts, keep the rest
            state = dict(self.__dict__)
            del state["_parents"]
            del state["_cache"]
            return state

        def __setstate__(self, d):
            self.__dict__.update(d)

    class Select(Ch):  # a chumpy.reordering class holding its array too
        pass

    for cls, module in ((Ch, ch), (Select, reordering)):
        cls.__module__ = module.__name__
        cls.__qualname__ = cls.__name__
        setattr(module, cls.__name__, cls)
    chumpy.ch, chumpy.Ch, chumpy.reordering = ch, Ch, reordering
    sys.modules.update({"chumpy": chumpy, "chumpy.ch": ch, "chumpy.reordering": reordering})
    try:
        yield types.SimpleNamespace(Ch=Ch, Select=Select)
    finally:
        for k, mod in saved.items():
            if mod is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = mod


def test_flame_pkl_with_chumpy_objects_loads_without_chumpy(tmp_path, fake_chumpy):
    import scipy.sparse as sp

    v, f, sd = _tiny_flame(n_shape=4, n_expr=3)
    model = {
        "v_template": fake_chumpy.Ch(v),
        "shapedirs": fake_chumpy.Ch(sd),
        "posedirs": fake_chumpy.Select(np.zeros((len(v), 3, 9))),
        "f": f,
        "J_regressor": sp.csc_matrix(np.eye(5, len(v))),
        "weights": fake_chumpy.Ch(np.ones((len(v), 5)) / 5),
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps(model, protocol=2))
    # the loader must not need chumpy: remove the fake modules before loading
    for k in ("chumpy", "chumpy.ch", "chumpy.reordering"):
        sys.modules.pop(k, None)
    fm = load_flame(path, n_shape=4, normalize=False)  # the file's units, to compare
    assert "chumpy" not in sys.modules
    assert fm.n_vertices == len(v) and fm.n_shape == 4 and fm.n_expr == 3
    assert np.allclose(fm.template.numpy(), v, atol=1e-7)
    assert np.allclose(fm.shapedirs.numpy(), sd[:, :, :4], atol=1e-9)
    assert np.allclose(fm.exprdirs.numpy(), sd[:, :, 4:], atol=1e-9)
    assert np.array_equal(fm.faces.numpy(), f.astype(np.int64))
    assert (fm.labels == 0).all() and set(fm.pivots) == {"left_eye", "right_eye", "nose", "mouth"}
    # the model evaluates like the built-in one
    beta = torch.tensor([1.0, 0, 0, 0])
    assert torch.allclose(fm.vertices(beta) - fm.template, fm.shapedirs[:, :, 0], atol=1e-7)
    # configurable split and normalisation
    fm2 = load_flame(path, n_shape=2, normalize=True)
    assert fm2.n_shape == 2 and fm2.n_expr == 5
    assert np.linalg.norm(fm2.template.numpy(), axis=1).max() == pytest.approx(1.0, abs=1e-5)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_flame_pkl_refuses_arbitrary_globals(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(
        MeshError, match=r"evil\.pkl.*refusing to unpickle global '(posix|os)\.system'"
    ):
        load_flame(path)
    path.write_bytes(pickle.dumps({"x": eval}, protocol=2))
    with pytest.raises(DrlabInputError, match=r"(__builtin__|builtins)\.eval"):
        load_flame(path)


def test_flame_npz_labels_pivots_and_broken_files(tmp_path):
    v, f, sd = _tiny_flame()
    labels = (v[:, 2] > 0.05).astype(np.int64) * 3
    piv = np.arange(12, dtype=np.float64).reshape(4, 3) * 0.01
    path = tmp_path / "model.npz"
    np.savez(path, v_template=v, shapedirs=sd, f=f.astype(np.int32), labels=labels, pivots=piv)
    fm = load_flame(path, n_shape=5, normalize=False)  # pivots in the file's units
    assert fm.n_shape == 5 and fm.n_expr == 2
    assert np.array_equal(fm.labels.numpy(), labels)
    assert np.allclose(fm.pivots["nose"].numpy(), piv[2])
    # side-car labels file and separate exprdirs
    path2 = tmp_path / "other.npz"
    np.savez(path2, v_template=v, shapedirs=sd[:, :, :2], exprdirs=sd[:, :, 2:], f=f)
    np.savez(tmp_path / "other_labels.npz", labels=labels)
    fm2 = load_flame(path2)
    assert fm2.n_shape == 2 and fm2.n_expr == 5 and np.array_equal(fm2.labels.numpy(), labels)
    # broken inputs: one-line MeshError naming the file
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(pickle.dumps({"v_template": v, "shapedirs": sd, "f": f}, protocol=2)[:200])
    with pytest.raises(MeshError, match=r"broken\.pkl.*(truncated|unreadable)") as e:
        load_flame(bad)
    assert "\n" not in str(e.value)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file at all")
    with pytest.raises(MeshError, match=r"garbage\.npz"):
        load_flame(garbage)
    nokey = tmp_path / "nokey.npz"
    np.savez(nokey, v_template=v, f=f)
    with pytest.raises(MeshError, match="missing key 'shapedirs'"):
        load_flame(nokey)
    oob = tmp_path / "oob.npz"
    np.savez(oob, v_template=v, shapedirs=sd, f=f.astype(np.int64) + len(v))
    with pytest.raises(MeshError, match="out of range"):
        load_flame(oob)
    with pytest.raises(MeshError, match="not found"):
        load_flame(tmp_path / "absent.pkl")


def test_builtin_uvs_put_the_seam_at_the_back_of_the_head():
    """The built-in face's u runs around the head from its back (u = 0 / 1) through the front
    (u = 0.5 at the front-most vertex, growing with x), v up with y: no face of the front
    straddles the seam, so a texture on the face has no cut."""
    from drlab.framework.faces.builtin import builtin_face

    fm = builtin_face(16)
    T, uv, f = fm.template.numpy(), fm.uvs.numpy(), fm.faces.numpy()
    tip = int(np.argmax(T[:, 2]))
    assert abs(uv[tip, 0] - 0.5) < 0.02
    front = T[:, 2] > 0.2
    x, u = T[front, 0], uv[front, 0]
    assert np.corrcoef(x, u)[0, 1] > 0.95
    assert np.corrcoef(T[:, 1], uv[:, 1])[0, 1] > 0.95
    front_faces = front[f].all(1)
    span = uv[f[front_faces], 0].max(1) - uv[f[front_faces], 0].min(1)
    assert span.max() < 0.1
