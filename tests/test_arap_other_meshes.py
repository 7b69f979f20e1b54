"""framework.arap (system="sorkine", cotangent, spokes, init="rest") against libigl's ARAP on
meshes the existing libigl test (a closed, regular icosphere) does not cover: the built-in face
(irregular, ~half the triangles obtuse, negative cotangent weights) and a face mask cut from it
(open outer boundary and eye holes), an icosphere with a cap removed (open boundary), a perturbed
grid stretched 20:1 along a diagonal (slivers with angles near 180 deg, large negative weights),
a mesh at scale 1000 with an offset, and two disconnected components with their own handles.

The reference is libigl's ARAP -- ``igl.cotmatrix``, ``igl.fit_rotations`` and
``igl.min_quad_with_fixed`` assembled exactly as ``igl::arap_solve`` does for the spokes energy
-- with the rotation fit in double precision. ``igl.arap_solve`` itself hard-codes
``fit_rotations(S, single_precision=true)`` (float32 polar SVD of globally normalised
covariances): on these meshes, where 1-rings are nearly flat or their covariances nearly rank 1,
that float32 fit alone moves the result by ~1e-4 of the bounding-box diagonal after one
iteration and by up to ~2e-2 after 50 (measured: the double-precision libigl pipeline differs
from ``arap_solve`` by exactly as much as drlab does). So the first test pins the reference to
``igl.arap_solve`` (the same pipeline with single-precision rotations reproduces it to <1e-6 of
the diagonal), and the comparisons with drlab then use the double-precision pipeline.
"""

import functools

import igl  # a required test dependency: no importorskip
import numpy as np
import pytest
import torch
import trimesh

from drlab.framework.errors import DrlabInputError
from drlab.framework.faces.builtin import builtin_face
from drlab.framework.geometry.arap import arap_deform

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCALE = 1000.0
OFFSET = np.array([1234.5, -678.9, 4321.0])


# ---------------------------------------------------------------- meshes
def _compact(V, F):
    used = np.unique(F)
    remap = -np.ones(len(V), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F], used


def _face_arrays():
    fm = builtin_face()
    V = fm.template.double().numpy()
    F = fm.faces.numpy().astype(np.int64)
    return V, F, fm.labels.numpy(), fm.label_names


def _face():
    """The built-in face (closed): back of the head and neck fixed, nose region moved."""
    V, F, lab, names = _face_arrays()
    nose = lab == names.index("nose")
    hid = np.nonzero((V[:, 2] < -0.3) | (V[:, 1] < -0.85) | nose)[0]
    H = V[hid].copy()
    H[nose[hid]] += [0.05, -0.03, 0.15]
    return V, F, hid, H


def _face_mask():
    """Front of the face with the back cut off and the eyes removed (outer boundary + 2 holes,
    all free); forehead band and chin/neck fixed, nose and lower lip moved."""
    V, F, lab, names = _face_arrays()
    eyes = lab == names.index("eyes")
    F = F[(V[F][:, :, 2].min(1) > -0.05) & ~eyes[F].any(1)]
    V, F, used = _compact(V, F)
    lab = lab[used]
    nose, lip = lab == names.index("nose"), lab == names.index("lower_lip")
    hid = np.nonzero((V[:, 1] > 0.55) | (V[:, 1] < -0.75) | nose | lip)[0]
    H = V[hid].copy()
    H[nose[hid]] += [0.03, -0.02, 0.12]
    H[lip[hid]] += [0.0, -0.08, 0.02]
    return V, F, hid, H


def _open_sphere(noise=0.01, sub=3, seed=0):
    """Icosphere with the cap z > 0.6 removed (open boundary, free); bottom fixed, a band below
    the boundary rotated 0.5 rad about z and shifted."""
    m = trimesh.creation.icosphere(subdivisions=sub)
    rng = np.random.default_rng(seed)
    V = m.vertices + noise * rng.standard_normal(m.vertices.shape)
    F = np.asarray(m.faces, dtype=np.int64)
    V, F, _ = _compact(V, F[V[F][:, :, 2].max(1) < 0.6])
    band = (V[:, 2] > 0.15) & (V[:, 2] < 0.3)
    hid = np.nonzero((V[:, 2] < -0.8) | band)[0]
    H = V[hid].copy()
    c, s = np.cos(0.5), np.sin(0.5)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    H[band[hid]] = H[band[hid]] @ rz.T + [0.2, 0.0, 0.1]
    return V, F, hid, H


def _slivers(n=24, seed=1):
    """Jittered n x n grid, random diagonals, stretched 20:1 along the (1,1) direction (the
    triangles split along it get angles near 180 deg), on a height field; one end fixed, the
    other lifted."""
    rng = np.random.default_rng(seed)
    u, v = (
        a.ravel() for a in np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    )
    P = np.stack([u, v], 1) + 0.25 / (n - 1) * rng.uniform(-1, 1, (n * n, 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    flip = (rng.random((n - 1, n - 1)) < 0.5).ravel()
    t1 = np.where(
        flip[:, None],
        np.stack([a, b, c], -1).reshape(-1, 3),
        np.stack([a, b, d], -1).reshape(-1, 3),
    )
    t2 = np.where(
        flip[:, None],
        np.stack([a, c, d], -1).reshape(-1, 3),
        np.stack([b, c, d], -1).reshape(-1, 3),
    )
    F = np.concatenate([t1, t2]).astype(np.int64)
    r = np.sqrt(0.5) * np.array([[1.0, -1.0], [1.0, 1.0]])
    P = P @ (r @ np.diag([20.0, 1.0]) @ r.T).T
    V = np.column_stack([P, 0.3 * np.sin(3 * u) * np.cos(2 * v)])
    s = u + v
    hid = np.nonzero((s < 0.15) | (s > 1.85))[0]
    H = V[hid].copy()
    H[s[hid] > 1] += [0.0, 0.0, 3.0]
    return V, F, hid, H


def _scaled_unit():
    return _open_sphere(noise=0.02, sub=2, seed=3)


def _scaled():
    V, F, hid, H = _scaled_unit()
    return V * SCALE + OFFSET, F, hid, H * SCALE + OFFSET


def _component_a():
    return _open_sphere(noise=0.01, sub=2, seed=5)


def _component_b():
    m = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(7)
    V = 0.7 * m.vertices + 0.01 * rng.standard_normal(m.vertices.shape) + [3.0, 0.0, 0.0]
    hid = np.nonzero(np.abs(V[:, 1]) > 0.55)[0]
    H = V[hid].copy()
    H[V[hid, 1] > 0] += [0.0, 0.3, 0.2]
    return V, np.asarray(m.faces, dtype=np.int64), hid, H


def _two_components():
    (Va, Fa, ha, Ha), (Vb, Fb, hb, Hb) = _component_a(), _component_b()
    n = len(Va)
    return (
        np.vstack([Va, Vb]),
        np.vstack([Fa, Fb + n]),
        np.concatenate([ha, hb + n]),
        np.vstack([Ha, Hb]),
    )


BUILDERS = {
    "face": _face,
    "face_mask": _face_mask,
    "open_sphere": _open_sphere,
    "slivers": _slivers,
    "scaled": _scaled,
    "two_components": _two_components,
}


@functools.lru_cache(maxsize=None)
def _case(name):
    return BUILDERS[name]()


def _diag(V):
    return float(np.linalg.norm(V.max(0) - V.min(0)))


# ---------------------------------------------------------------- solvers
def _drlab(V, F, hid, H, iters):
    return arap_deform(
        torch.from_numpy(V),
        torch.from_numpy(F),
        torch.from_numpy(hid),
        torch.from_numpy(H),
        iters=iters,
        laplacian="cotangent",
        system="sorkine",
        init="rest",
    ).numpy()


def _igl_arap_solve(V, F, hid, H, iters):
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
    data.max_iter = iters
    igl.arap_precomputation(V, F, 3, hid.astype(np.int32), data)
    U0 = V.copy()
    U0[hid] = H
    return igl.arap_solve(H, data, U0)


def _igl_reference(V, F, hid, H, iters, single_precision=False):
    """igl::arap_solve's spokes iteration from libigl's pieces: cotmatrix weights w_ij, per-vertex
    covariance sum_j w_ij (x_i - x_j)(p_i - p_j)^T normalised by its global max (as arap_solve
    does), igl.fit_rotations, rhs b_i = sum_j w_ij/2 (R_i + R_j)(p_i - p_j), and
    igl.min_quad_with_fixed(-L, -b) with the handles known. U0 = rest with the handles moved."""
    n = len(V)
    L = igl.cotmatrix(V, F)
    Lc = L.tocoo()
    off = Lc.row != Lc.col
    i, j, w = Lc.row[off], Lc.col[off], Lc.data[off]  # directed i->j, L_ij = w_ij
    Q = (-L).tocsc()
    e = V[i] - V[j]
    X = V.copy()
    X[hid] = H
    for _ in range(iters):
        K = np.zeros((n, 3, 3))
        np.add.at(K, i, w[:, None, None] * (X[i] - X[j])[:, :, None] * e[:, None, :])
        # fit_rotations reads block r from rows c*n + r and returns polar(block)^T: pass K^T
        S = np.transpose(K, (2, 0, 1)).reshape(3 * n, 3)
        S = S / np.abs(S).max()
        R = igl.fit_rotations(S, single_precision).reshape(3, n, 3).transpose(1, 0, 2)
        b = np.zeros((n, 3))
        np.add.at(b, i, 0.5 * w[:, None] * np.einsum("nab,nb->na", R[i] + R[j], e))
        X = igl.min_quad_with_fixed(Q, -b, hid.astype(np.int64), H)
    return X


CASES = list(BUILDERS)


# ---------------------------------------------------------------- the reference is libigl's ARAP
@pytest.mark.parametrize("name", CASES)
def test_reference_reproduces_igl_arap_solve(name):
    """With single-precision rotations the assembled reference is igl.arap_solve (measured
    <= 1.2e-9 of the diagonal); with double precision it differs from it by libigl's float32
    rotation error only, which is what drlab's deviation from arap_solve consists of."""
    V, F, hid, H = _case(name)
    diag = _diag(V)
    Ui = _igl_arap_solve(V, F, hid, H, 1)
    assert np.abs(_igl_reference(V, F, hid, H, 1, single_precision=True) - Ui).max() / diag < 1e-6


# ---------------------------------------------------------------- drlab against libigl
@pytest.mark.parametrize("iters,tol", [(1, 1e-8), (50, 1e-7)])
@pytest.mark.parametrize("name", CASES)
def test_matches_libigl(name, iters, tol):
    V, F, hid, H = _case(name)
    diag = _diag(V)
    X = _drlab(V, F, hid, H, iters)
    Xr = _igl_reference(V, F, hid, H, iters)
    dev = np.abs(X - Xr).max() / diag
    assert dev < tol, f"{name}: max |drlab - libigl| / diag = {dev:.3e} after {iters} iterations"
    assert np.array_equal(X[hid], H)  # handles exact
    assert np.abs(X - V).max() / diag > 0.02  # it did deform
    if iters > 1:  # ... and the iterations did something beyond the first solve
        assert np.abs(X - _drlab(V, F, hid, H, 1)).max() / diag > 1e-3


def test_scale_and_translation_equivariant():
    V, F, hid, H = _scaled_unit()
    diag = _diag(V)
    for iters in (1, 50):
        X = _drlab(V, F, hid, H, iters)
        Xs = _drlab(V * SCALE + OFFSET, F, hid, H * SCALE + OFFSET, iters)
        assert np.abs(Xs - (X * SCALE + OFFSET)).max() / (SCALE * diag) < 1e-10


def test_components_are_independent():
    (Va, Fa, ha, Ha), (Vb, Fb, hb, Hb) = _component_a(), _component_b()
    V, F, hid, H = _case("two_components")
    X = _drlab(V, F, hid, H, 50)
    n = len(Va)
    assert np.abs(X[:n] - _drlab(Va, Fa, ha, Ha, 50)).max() / _diag(Va) < 1e-10
    assert np.abs(X[n:] - _drlab(Vb, Fb, hb, Hb, 50)).max() / _diag(Vb) < 1e-10


def test_component_without_handles_is_an_error_not_garbage():
    """A component with no handle leaves the free block singular; drlab says so in one line
    naming the component (the sparse factorisation said "Matrix is not positive definite!")."""
    V, F, hid, H = _case("two_components")
    n_a = len(_component_a()[0])
    a = hid < n_a
    with pytest.raises(
        DrlabInputError,
        match=rf"1 of the mesh's 2 connected components have no handle vertex "
        rf"\(e\.g\. the one holding vertex {n_a},",
    ):
        _drlab(V, F, hid[a], H[a], 2)
    Vx = np.concatenate([V, [[5.0, 5.0, 5.0]]])  # a vertex in no face, not a handle
    with pytest.raises(DrlabInputError, match=rf"vertex {len(V)}, a vertex in no face"):
        _drlab(Vx, F, hid, H, 2)


# ---------------------------------------------------------------- gradients
@pytest.mark.parametrize("name", ["face", "slivers"])
def test_handle_gradient_matches_finite_differences(name):
    V, F, hid, H = _case(name)
    g = torch.Generator().manual_seed(11)
    Wt = torch.randn(V.shape, generator=g, dtype=torch.float64)
    Vt, Ft, ht = torch.from_numpy(V), torch.from_numpy(F), torch.from_numpy(hid)
    scale = float(np.abs(H - V[hid]).max())

    def f(Hp):
        X = arap_deform(
            Vt, Ft, ht, Hp, iters=4, laplacian="cotangent", system="sorkine", init="rest"
        )
        return (X * Wt).sum()

    Hp = torch.from_numpy(H).clone().requires_grad_()
    (gH,) = torch.autograd.grad(f(Hp), Hp)
    eps = 1e-6 * scale
    ad, fd = [], []
    with torch.no_grad():
        for _ in range(4):
            d = torch.randn(H.shape, generator=g, dtype=torch.float64)
            Ht = torch.from_numpy(H)
            fd.append(float((f(Ht + eps * d) - f(Ht - eps * d)) / (2 * eps)))
            ad.append(float((gH * d).sum()))
    ad, fd = np.array(ad), np.array(fd)
    slope = float(ad @ fd / (fd @ fd))
    assert 0.95 <= slope <= 1.05, (slope, ad, fd)
    assert np.abs(ad - fd).max() < 1e-4 * np.abs(fd).max(), (ad, fd)
