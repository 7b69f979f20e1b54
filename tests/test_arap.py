"""framework.arap: finite differences, an independent dense reference (KKT of NEO-3DF Alg. 1-2
and Sorkine-Alexa), libigl, rigid motions, factor caching."""

import numpy as np
import pytest
import torch
import trimesh

from drlab.framework.errors import DrlabInputError
from drlab.framework.geometry import arap
from drlab.framework.geometry.arap import (
    ArapSolver,
    arap_deform,
    factorization_count,
    polar_rotation,
)

COMBOS = [(s, l) for s in ("neo3df", "sorkine") for l in ("combinatorial", "cotangent")]


def _mesh(sub=2, noise=0.02, seed=0):
    m = trimesh.creation.icosphere(subdivisions=sub)
    g = torch.Generator().manual_seed(seed)
    V = torch.tensor(m.vertices, dtype=torch.float64)
    V = V + noise * torch.randn(V.shape, generator=g, dtype=torch.float64)
    F = torch.tensor(m.faces, dtype=torch.long)
    hid = torch.nonzero((V[:, 2] > 0.75) | (V[:, 2] < -0.75)).ravel()
    H = V[hid].clone()
    H[V[hid, 2] > 0] += torch.tensor([0.3, 0.05, -0.1], dtype=torch.float64)
    return V, F, hid, H


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


# ---------------------------------------------------------------- rotations
def _svd_rot(K):
    U, S, Vh = torch.linalg.svd(K)
    s = torch.sign(torch.linalg.det(U @ Vh)).detach()
    D = torch.ones(K.shape[0], 3, dtype=K.dtype)
    D[:, 2] = s
    return U @ torch.diag_embed(D) @ Vh


def test_polar_rotation_matches_svd_and_gradcheck():
    g = torch.Generator().manual_seed(1)
    K = torch.randn(300, 3, 3, generator=g, dtype=torch.float64)
    R = polar_rotation(K)
    assert torch.allclose(R, _svd_rot(K), atol=1e-10)
    assert torch.allclose(torch.linalg.det(R), torch.ones(300, dtype=torch.float64), atol=1e-12)
    Kg = K[:30].clone().requires_grad_()
    G = torch.randn(30, 3, 3, generator=g, dtype=torch.float64)
    (g1,) = torch.autograd.grad((polar_rotation(Kg) * G).sum(), Kg)
    (g2,) = torch.autograd.grad((_svd_rot(Kg) * G).sum(), Kg)
    assert torch.allclose(g1, g2, atol=1e-9)
    assert torch.autograd.gradcheck(polar_rotation, (K[:10].clone().requires_grad_(),))


def test_polar_rotation_repeated_singular_values_finite_gradient():
    # rank-2, isotropic in-plane covariance (a flat regular 1-ring): SVD backward is singular
    # (1/(s_i^2 - s_j^2)), the polar-factor backward (1/(s_i + s_j)) is not.
    g = torch.Generator().manual_seed(2)
    Q = torch.linalg.qr(torch.randn(8, 3, 3, generator=g, dtype=torch.float64))[0]
    K = (Q @ torch.diag(torch.tensor([2.0, 2.0, 0.0], dtype=torch.float64))).requires_grad_()
    G = torch.randn(8, 3, 3, generator=g, dtype=torch.float64)
    (gK,) = torch.autograd.grad((polar_rotation(K) * G).sum(), K)
    assert torch.isfinite(gK).all()
    d = torch.randn(8, 3, 3, generator=g, dtype=torch.float64)
    eps = 1e-6
    with torch.no_grad():
        fd = ((polar_rotation(K + eps * d) - polar_rotation(K - eps * d)) * G).sum() / (2 * eps)
    assert abs(float((gK * d).sum()) - float(fd)) < 1e-6 * max(1.0, abs(float(fd)))


# ---------------------------------------------------------------- gradients
@pytest.mark.parametrize("system,lap", COMBOS)
def test_gradients_match_finite_differences(system, lap):
    V, F, hid, H = _mesh()
    g = torch.Generator().manual_seed(3)
    Wt = torch.randn(V.shape, generator=g, dtype=torch.float64)

    def f(P, Hp):
        return (arap_deform(P, F, hid, Hp, iters=2, laplacian=lap, system=system) * Wt).sum()

    P = V.clone().requires_grad_()
    Hp = H.clone().requires_grad_()
    gP, gH = torch.autograd.grad(f(P, Hp), (P, Hp))
    eps = 1e-6
    with torch.no_grad():
        for _ in range(2):
            dP = torch.randn(V.shape, generator=g, dtype=torch.float64)
            dH = torch.randn(H.shape, generator=g, dtype=torch.float64)
            fdP = (f(V + eps * dP, H) - f(V - eps * dP, H)) / (2 * eps)
            fdH = (f(V, H + eps * dH) - f(V, H - eps * dH)) / (2 * eps)
            assert abs(float((gP * dP).sum() - fdP)) < 1e-6 * max(1.0, abs(float(fdP)))
            assert abs(float((gH * dH).sum() - fdH)) < 1e-6 * max(1.0, abs(float(fdH)))


@pytest.mark.parametrize("system", ["neo3df", "sorkine"])
def test_rotations_are_not_detached(system):
    V, F, hid, H = _mesh()
    Wt = torch.randn(V.shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    grads = []
    for detach in (False, True):
        s = ArapSolver(F, len(V), hid, "combinatorial", system)
        s._detach_rotations = detach
        Hp = H.clone().requires_grad_()
        (s.deform(V, Hp, iters=2) * Wt).sum().backward()
        grads.append(Hp.grad)
    rel = (grads[0] - grads[1]).norm() / grads[0].norm()
    assert rel > 1e-2  # the rotations carry a substantial part of the gradient


# ---------------------------------------------------------------- independent dense reference
def _dense_reference(V, F, hid, H, iters, lap, system):
    """Loop-based dense re-implementation of Algorithm 1-2 (KKT solved densely) / Sorkine."""
    V = V.numpy()
    H = H.numpy()
    n = len(V)
    W = np.zeros((n, n))
    for f in F.numpy():
        for k in range(3):
            i, j, o = f[(k + 1) % 3], f[(k + 2) % 3], f[k]
            if lap == "combinatorial":
                W[i, j] = W[j, i] = 1.0
            else:
                u, v = V[i] - V[o], V[j] - V[o]
                c = u @ v / np.linalg.norm(np.cross(u, v))
                W[i, j] += 0.5 * c
                W[j, i] += 0.5 * c
    L = np.diag(W.sum(1)) - W
    hid = hid.numpy()
    free = np.setdiff1d(np.arange(n), hid)
    C = np.zeros((len(hid), n))
    C[np.arange(len(hid)), hid] = 1.0
    nb = [np.nonzero(W[i])[0] for i in range(n)]

    def solve(D):
        if system == "neo3df":
            A = np.block([[L.T @ L, C.T], [C, np.zeros((len(hid), len(hid)))]])
            return np.linalg.solve(A, np.vstack([L @ D, H]))[:n]
        X = np.zeros((n, 3))
        X[hid] = H
        X[free] = np.linalg.solve(L[np.ix_(free, free)], D[free] - L[np.ix_(free, hid)] @ H)
        return X

    X = solve(L @ V)  # iteration 0: rhs L^T L P (neo3df), L P (sorkine, init 'laplacian')
    for _ in range(iters):
        Rs = []
        for i in range(n):
            js = nb[i]
            if system == "neo3df":  # seed: Omega = L_ij e, K = Omega'^T Omega
                B = (V[i] - V[js]) * (-W[i, js])[:, None]
                Bp = (X[i] - X[js]) * (-W[i, js])[:, None]
                K = Bp.T @ B
            else:
                K = ((X[i] - X[js]) * W[i, js][:, None]).T @ (V[i] - V[js])
            U, S, Vt = np.linalg.svd(K)
            s = np.sign(np.linalg.det(U @ Vt))
            Rs.append(U @ np.diag([1, 1, s]) @ Vt)
        D = np.zeros((n, 3))
        for i in range(n):
            for j in nb[i]:
                D[i] += 0.5 * W[i, j] * (Rs[i] + Rs[j]) @ (V[i] - V[j])
        X = solve(D)
    return X


@pytest.mark.parametrize("system,lap", COMBOS)
def test_matches_dense_kkt_reference(system, lap):
    V, F, hid, H = _mesh(sub=1, noise=0.03)
    X = arap_deform(V, F, hid, H, iters=2, laplacian=lap, system=system).numpy()
    Xr = _dense_reference(V, F, hid, H, 2, lap, system)
    assert np.abs(X - Xr).max() < 1e-9


# ---------------------------------------------------------------- libigl
def test_converges_to_libigl_sorkine_cotangent_spokes():
    import igl  # a test dependency: missing, the test fails instead of skipping

    V, F, hid, H = _mesh(sub=3, noise=0.0)
    Vn, Fn, b, Hn = V.numpy(), F.numpy(), hid.numpy().astype(np.int32), H.numpy()
    diag = np.linalg.norm(Vn.max(0) - Vn.min(0))
    U0 = Vn.copy()
    U0[b] = Hn
    for iters, tol in ((1, 1e-4), (60, 1e-3)):
        data = igl.ARAPData()
        data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
        data.max_iter = iters
        igl.arap_precomputation(Vn, Fn, 3, b, data)
        Ui = igl.arap_solve(Hn, data, U0)
        X = arap_deform(
            V, F, hid, H, iters=iters, laplacian="cotangent", system="sorkine", init="rest"
        ).numpy()
        assert np.abs(X - Ui).max() / diag < tol
        assert np.abs(X - Vn).max() > 0.1  # it did deform


# ---------------------------------------------------------------- invariants
@pytest.mark.parametrize("system,lap", COMBOS)
def test_handles_exact_and_rigid_motion(system, lap):
    V, F, hid, _ = _mesh(sub=2, noise=0.02)
    diag = float((V.max(0).values - V.min(0).values).norm())
    t = torch.tensor([0.4, -0.2, 0.7], dtype=torch.float64)
    X = arap_deform(V, F, hid, V[hid] + t, iters=2, laplacian=lap, system=system)
    assert torch.equal(X[hid], V[hid] + t)
    assert (X - (V + t)).abs().max() < 1e-10  # translation: exact at any iteration
    R = torch.tensor(_rot([1, 2, 3], 0.5))
    Hr = V[hid] @ R.T + t
    X = arap_deform(V, F, hid, Hr, iters=60, laplacian=lap, system=system)
    assert torch.equal(X[hid], Hr)
    assert (X - (V @ R.T + t)).abs().max() / diag < 1e-3


def test_factor_reuse_and_cache():
    arap.clear_cache()
    V, F, hid, H = _mesh(sub=2)
    n0 = factorization_count()
    arap_deform(V, F, hid, H, iters=2, laplacian="combinatorial", system="neo3df")
    assert factorization_count() == n0 + 1  # one factor for all 3 solves
    P = V.clone().requires_grad_()
    X = arap_deform(P, F, hid, H * 1.1, iters=2, laplacian="combinatorial", system="neo3df")
    X.sum().backward()  # backward reuses it too
    assert factorization_count() == n0 + 1
    arap_deform(V, F, hid, H, iters=2, laplacian="cotangent", system="sorkine")
    arap_deform(V, F, hid, H + 0.1, iters=3, laplacian="cotangent", system="sorkine")
    assert factorization_count() == n0 + 2
    # cotangent weights depend on the rest shape: a new rest shape needs a new factor
    arap_deform(V * 1.01 + 0.01 * V**2, F, hid, H, laplacian="cotangent", system="sorkine")
    assert factorization_count() == n0 + 3
    arap.clear_cache()


def test_input_errors():
    V, F, hid, H = _mesh(sub=1)
    with pytest.raises(DrlabInputError):
        arap_deform(V, F, torch.cat([hid, hid[:1]]), torch.cat([H, H[:1]]))
    with pytest.raises(DrlabInputError):
        arap_deform(V, F, hid, H[:-1])
    with pytest.raises(DrlabInputError):
        arap_deform(V, F, hid, H, system="nope")


# ---------------------------------------------------------------- fused vs torch local step
@pytest.mark.parametrize("system,lap", COMBOS)
def test_fused_local_step_matches_torch_fallback(system, lap, monkeypatch):
    """The Dr.Jit kernels (covariances, rotation fit, rhs and their backward) and the torch
    fallback give the same deformation and gradients (the FD tests above run the fused path)."""
    V, F, hid, H = _mesh(sub=2, noise=0.02)
    Wt = torch.randn(V.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    out = []
    for fused in (True, False):
        monkeypatch.setattr(arap, "_FUSED_ROTATIONS", fused)
        P = V.clone().requires_grad_()
        Hp = H.clone().requires_grad_()
        X = ArapSolver(F, len(V), hid, lap, system).deform(P, Hp, iters=3)
        (X * Wt).sum().backward()
        out.append((X.detach(), P.grad, Hp.grad))
    for a, b in zip(*out):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max())), float(
            (a - b).abs().max()
        )


def test_every_vertex_a_handle_gives_the_handles():
    """Nothing is left to solve: the handles come back exactly (CHOLMOD failed on the empty
    system with a raw RuntimeError)."""
    m = trimesh.creation.icosphere(1)
    v = torch.tensor(m.vertices)
    h = v * 1.5
    x = arap.arap_deform(v, torch.tensor(m.faces), torch.arange(len(v)), h)
    assert torch.equal(x, h)


@pytest.mark.parametrize("system, laplacian", COMBOS)
def test_a_nan_rest_vertex_gives_nan_not_finite_garbage(system, laplacian):
    """One NaN rest coordinate: the result has NaN (the caller's finite checks see it). The
    fused local-step kernel turned it into finite numbers, 0.4-0.66 off on a unit sphere."""
    V, F, hid, H = _mesh()
    free = int(np.setdiff1d(np.arange(len(V)), hid.numpy())[0])
    V[free, 1] = float("nan")
    X = arap_deform(V, F, hid, H, iters=2, laplacian=laplacian, system=system)
    assert torch.isnan(X).any()


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"handle_idx": "float"}, "handle_idx must be whole vertex indices"),
        ({"handle_idx": "mask"}, "got a boolean mask"),
        ({"faces": "half"}, "faces must be whole vertex indices"),
        ({"iters": 2.5}, "iters must be an integer"),
        ({"vertices": "numpy"}, "vertices must be a floating-point torch tensor"),
    ],
)
def test_index_and_type_errors_are_clear(kw, words):
    """Fractional handles (20.7 was used as 20) and faces, a boolean mask, iters 2.5 and numpy
    vertices (raw TypeErrors) are one-line DrlabInputErrors."""
    V, F, hid, H = _mesh(sub=1)
    args = {"vertices": V, "faces": F, "handle_idx": hid, "handle_pos": H, "iters": 1}
    if kw.get("handle_idx") == "float":
        args["handle_idx"] = hid.double() + 0.3
    elif kw.get("handle_idx") == "mask":
        m = torch.zeros(len(V), dtype=torch.bool)
        m[hid] = True
        args["handle_idx"] = m
    elif kw.get("faces") == "half":
        args["faces"] = F.double() + 0.5
    elif kw.get("vertices") == "numpy":
        args["vertices"] = V.numpy()
    else:
        args.update(kw)
    with pytest.raises(DrlabInputError, match=words):
        arap_deform(**args)


def test_a_nearly_collapsed_edge_is_a_clear_error():
    """Cotangent weights of ~1e12 (an interior vertex of a rippled 9 x 9 grid moved to 1e-12
    of an edge's length from its neighbour) leave the squared system indefinite in floating
    point: a DrlabInputError saying why and what to do (it was cholespy's raw "Matrix is not
    positive definite!"); system="sorkine" solves it."""
    rng = np.random.default_rng(0)
    xs, ys = np.cumsum(rng.uniform(0.2, 1.5, 9)), np.cumsum(rng.uniform(0.2, 1.5, 9))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), 0.1 * np.sin(X.ravel()) * np.cos(Y.ravel())], 1)
    F = []
    for i in range(8):
        for j in range(8):
            a = i * 9 + j
            F += [[a, a + 9, a + 1], [a + 1, a + 9, a + 10]]
    V[40] = V[41] + 1e-12 * (V[40] - V[41])
    hid = np.r_[np.arange(9), np.arange(72, 81)]
    H = V[hid].copy()
    H[9:] += [0.5, 0, 1.0]
    args = [torch.from_numpy(V), torch.tensor(F), torch.from_numpy(hid), torch.from_numpy(H)]
    with pytest.raises(
        DrlabInputError, match="not positive definite in floating point.*min_weight"
    ):
        arap_deform(*args, iters=2)
    assert torch.isfinite(arap_deform(*args, iters=2, system="sorkine")).all()


def test_identical_calls_give_identical_bits():
    """The fused local step's scatter-adds run on one thread: identical calls (forward and
    backward) give the same bits (on 2 threads up to 6 distinct outputs and 8 distinct
    gradients in 8 calls, 5e-14 apart)."""
    V, F, hid, H = _mesh(sub=5)
    G = torch.randn(V.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    seen = set()
    for _ in range(6):
        v = V.clone().requires_grad_(True)
        X = arap_deform(v, F, hid, H, iters=3, laplacian="combinatorial", system="sorkine")
        (X * G).sum().backward()
        seen.add((X.detach().numpy().tobytes(), v.grad.numpy().tobytes()))
    assert len(seen) == 1


@pytest.mark.parametrize("system,lap", COMBOS)
def test_faces_with_a_repeated_corner_change_nothing(system, lap):
    """A face [i, i, j] has no area: the result is the mesh's without it (it had moved the
    cotangent result by 4 % of the radius through a self-loop edge's clamped weight)."""
    V, F, hid, H = _mesh()
    X = arap_deform(V, F, hid, H, iters=2, system=system, laplacian=lap)
    bad = torch.tensor([[0, 0, 1], [5, 7, 5]], dtype=torch.long)
    Y = arap_deform(V, torch.cat([F, bad]), hid, H, iters=2, system=system, laplacian=lap)
    assert torch.allclose(X, Y, atol=1e-10, rtol=0)
    with pytest.raises(DrlabInputError, match="every face repeats a corner"):
        arap_deform(V, bad, hid, H)


def test_min_weight_clamps_cotangent_weights_from_below():
    """`min_weight` raises every cotangent weight below it to it and leaves the rest as libigl's
    cotmatrix has them (w_ij = L_ij, i != j); a mesh with obtuse triangles has negative weights, and
    ARAP with min_weight still solves (an SPD system) and meets its handles."""
    import igl

    from drlab.framework.geometry.arap import cotangent_weights

    V, F, hid, H = _mesh(sub=2, noise=0.08, seed=3)
    solver = ArapSolver(F, len(V), hid, min_weight=0.05)
    args = (V, solver.faces, solver.face_edge, len(solver.edges_np))
    w = cotangent_weights(*args)
    wc = cotangent_weights(*args, min_weight=0.05)
    assert int((w < 0).sum()) > 0 and int((w < 0.05).sum()) > int((w < 0).sum())
    L = igl.cotmatrix(V.numpy(), F.numpy())
    e = solver.edges_np
    ref = np.asarray(L[e[:, 0], e[:, 1]]).ravel()  # (igl: negative semi-definite)
    np.testing.assert_allclose(w.numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(wc.numpy(), np.maximum(ref, 0.05), atol=1e-10)
    out = arap_deform(V, F, hid, H, iters=3, min_weight=0.05)
    assert torch.isfinite(out).all() and torch.allclose(out[hid], H, atol=1e-8)
