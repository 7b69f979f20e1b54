"""Differentiable sparse As-Rigid-As-Possible (ARAP) deformation as a torch function.

    arap_deform(vertices, faces, handle_idx, handle_pos, iters=2,
                laplacian="cotangent" | "combinatorial", system="neo3df" | "sorkine")
        -> (N, 3) deformed vertices

Two global systems (both with handles as hard constraints, eliminated from the system):

* ``system="neo3df"`` -- NEO-3DF supplementary, Algorithms 1-2. KKT system
  ``A = [[L^T L, C^T], [C, 0]]``; because ``C`` only selects handle vertices, the KKT solution
  equals the elimination ``(L^T L)_ff x_f = r_f - (L^T L)_fh H`` (exactly, not approximately),
  which is SPD and solved with a sparse Cholesky factor (no dense inverse, no pinv).
  Iteration 0 uses ``r = L^T L P``; iterations 1..iters use ``r = L D`` with
  ``D_i = sum_j 0.5 w_ij (R_i + R_j)(p_i - p_j)``. The rotations come from the covariance of the
  Laplace-weighted rest / deformed 1-ring edges, ``K_i = sum_j (L_ij e'_ij)(L_ij e_ij)^T``
  (i.e. the seed's ``Omega'^T Omega``, weight ``w_ij^2``), ``R_i = U S' V^T`` with
  ``S' = diag(1, 1, sign(det(U V^T)))``. Note: Algorithm 2 as printed multiplies the already
  weighted Omega by ``0.5 L_ij`` again (``w^2`` in D); we use a single ``w_ij`` in D as the
  public code and the first-iteration rhs (``L^T L P = L (L P)``) imply, so that ``R = I``
  reproduces iteration 0. For the combinatorial Laplacian (the seed's choice) both readings agree.
  ``iters`` re-estimations => ``iters + 1`` solves (Algorithm 1 loops ``iter = 0..n_iter``).
* ``system="sorkine"`` -- Sorkine & Alexa 2007, spokes energy. Global step ``L P' = b`` on the
  free vertices, ``b_i = sum_j w_ij/2 (R_i + R_j)(p_i - p_j)``, covariance weight ``w_ij``.
  Initial guess ``init="laplacian"`` (default: one solve with ``R = I``, i.e. ``b = L P``) or
  ``init="rest"`` (rest positions with the handles moved, no solve, libigl's usual guess);
  then ``iters`` local/global iterations.

Laplacians: ``"combinatorial"`` (``w_ij = 1``, ``L = Deg - Adj``) or ``"cotangent"``
(``w_ij = (cot a_ij + cot b_ij) / 2`` over the two corners opposite edge ij, each corner's
cotangent from its own triangle; obtuse angles give negative cotangents which are kept, as in
libigl's cotmatrix, unless ``min_weight`` clamps them; the cross-product norm is clamped at a tiny
positive value for degenerate triangles).

What is differentiated (all by exact adjoints, nothing detached):
  * handle_pos, through every solve;
  * the rest vertices, through the right-hand sides, the edge vectors, the rotations
    (custom polar-decomposition backward, stable for repeated singular values) and -- for
    cotangent weights -- through the weights, including the system matrix itself
    (``dL/dw`` terms of the adjoint). Pass ``differentiate_weights=False`` to treat the
    cotangent weights as constants like the seed does.

First-order gradients only (the custom backwards are not themselves differentiable).

Rotation fit: a cyclic-Jacobi eigen-solver of K^T K (warm-started from the previous
iteration's V) gives the same R as ``torch.linalg.svd`` + the seed's sign fix to ~1e-13; it
runs as ONE fused Dr.Jit kernel over the (N,3,3) batch (`polar3.rotation_fit`; a vectorised
torch version stopping at round-off is the fallback where Dr.Jit has no backend for the
tensors' device). Its backward is the closed-form polar-factor derivative (finite where SVD's
backward is not: repeated singular values, e.g. the isotropic 1-rings of a regular or flat
mesh).

Sparse throughout: scipy.sparse assembly, cholespy (CHOLMOD) factor of the SPD free block,
cached per (topology, handle set, laplacian, system) in :class:`ArapSolver` and, for
cotangent weights, per weight vector (i.e. per rest shape). The backward solves reuse the same
factor (the matrix is symmetric). ``arap_deform`` keeps a small LRU cache of solvers.
"""

from __future__ import annotations

import atexit
import hashlib
import weakref
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import torch

from drlab.framework.errors import DrlabInputError
from drlab.framework.geometry import arap_local
from drlab.framework.geometry.polar3 import rotation_backward, rotation_fit

__all__ = [
    "ArapSolver",
    "arap_deform",
    "cotangent_weights",
    "polar_rotation",
    "factorization_count",
    "clear_cache",
]

_FACTORIZATIONS = 0
_LAST_SWEEPS = 0  # Jacobi sweeps used by the last rotation fit (diagnostics)
# the rotation fit as one fused Dr.Jit kernel (`polar3.rotation_fit`); False: the torch Jacobi
_FUSED_ROTATIONS = True


def factorization_count() -> int:
    """Total number of sparse factorisations done by this module (for cache tests/benches)."""
    return _FACTORIZATIONS


# ----------------------------------------------------------------------------------------
# Rotations: batched special-orthogonal polar factor with a stable backward
# ----------------------------------------------------------------------------------------


def _mm3(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Batched 3x3 @ 3x3 (bmm measured fastest on CPU for these shapes)."""
    return A @ B


def _mv3(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Batched 3x3 @ 3-vector (einsum measured faster than bmm / broadcast-sum)."""
    return torch.einsum("nab,nb->na", A, x)


def _jacobi_eigh3(A: torch.Tensor, sweeps: int):
    """Eigen-decomposition of symmetric (N,3,3) A by vectorised cyclic Jacobi (smallest
    rotation, t = tan(phi) form; quadratic convergence).

    Returns eigenvalues (N,3) and eigenvectors V (N,3,3) (columns), unsorted."""
    n = A.shape[0]
    At = A.reshape(n, 9).t().contiguous()  # 9 contiguous component rows
    a = [[At[3 * i + j] for j in range(3)] for i in range(3)]
    one = torch.ones(n, dtype=A.dtype, device=A.device)
    zero = torch.zeros_like(one)
    tiny = torch.finfo(A.dtype).tiny
    # V columns as (3, N) slabs: vc[p][k] = V[k, p]; updates build new tensors
    vc = [torch.zeros(3, n, dtype=A.dtype, device=A.device) for _ in range(3)]
    for p in range(3):
        vc[p][p] = 1.0
    scale = (a[0][0].abs() + a[1][1].abs() + a[2][2].abs()).clamp_min(tiny)  # per matrix
    tol = 0.1 * torch.finfo(A.dtype).eps
    global _LAST_SWEEPS
    _LAST_SWEEPS = sweeps
    for sweep in range(sweeps):
        if sweep >= 1:  # converged (quadratic convergence): stop early
            off = ((a[0][1].abs() + a[0][2].abs() + a[1][2].abs()) / scale).amax()
            if float(off) <= tol:
                _LAST_SWEEPS = sweep
                break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p][q]
            r = 3 - p - q
            small = apq.abs() <= tiny
            theta = (a[q][q] - a[p][p]) / torch.where(small, one, 2.0 * apq)
            t = torch.sign(theta) / (theta.abs() + torch.sqrt(theta * theta + 1.0))
            t = torch.where(theta == 0, one, t)
            t = torch.where(small, zero, t)
            c = torch.rsqrt(t * t + 1.0)
            s = t * c
            tapq = t * apq
            app = a[p][p] - tapq
            aqq = a[q][q] + tapq
            arp = c * a[r][p] - s * a[r][q]
            arq = s * a[r][p] + c * a[r][q]
            a[p][p], a[q][q] = app, aqq
            a[p][q] = a[q][p] = zero
            a[r][p] = a[p][r] = arp
            a[r][q] = a[q][r] = arq
            vp, vq = vc[p], vc[q]
            vc[p] = c * vp - s * vq
            vc[q] = s * vp + c * vq
    evals = torch.stack([a[0][0], a[1][1], a[2][2]], dim=-1)
    V = torch.stack(vc, dim=0).permute(2, 1, 0)  # (N, k, p) = V[k, p]
    return evals, V


def _polar_forward(K: torch.Tensor, sweeps: int | None = None, V0: torch.Tensor | None = None):
    """R (rotation), V (right-handed right singular vectors), sig (signed singular values)
    such that K = U diag(sig) V^T, R = U V^T, det U = det V = 1 (the seed's sign fix:
    R = U_svd diag(1, 1, sign det(U_svd V_svd^T)) V_svd^T). Computed in K's dtype."""
    if sweeps is None and _FUSED_ROTATIONS:
        fused = rotation_fit(K, V0)  # one Dr.Jit kernel (None: no backend for the device)
        if fused is not None:
            return fused
    if sweeps is None:
        sweeps = 5  # cyclic Jacobi converges quadratically: <= 4 sweeps reach round-off
        # (stops early once the off-diagonal is at round-off)
    KtK = _mm3(K.transpose(1, 2), K)
    if V0 is not None:  # warm start: diagonalise V0^T (K^T K) V0 (nearly diagonal already)
        evals, V = _jacobi_eigh3(_mm3(V0.transpose(1, 2), _mm3(KtK, V0)), sweeps=sweeps)
        V = _mm3(V0, V)
    else:
        evals, V = _jacobi_eigh3(KtK, sweeps=sweeps)
    order = torch.argsort(evals, dim=-1, descending=True)
    V = torch.gather(V, 2, order[:, None, :].expand(-1, 3, -1))
    v1, v2 = V[:, :, 0], V[:, :, 1]
    v3 = torch.cross(v1, v2, dim=-1)  # right-handed V (det V = +1)
    V = torch.stack([v1, v2, v3], dim=-1)
    KVt = _mm3(K, V).transpose(1, 2).contiguous()  # rows: sigma_i u_i = K v_i
    k1, k2 = KVt[:, 0], KVt[:, 1]
    eps = torch.finfo(K.dtype).tiny
    n1 = (k1 * k1).sum(-1, keepdim=True).sqrt()
    u1 = k1 / n1.clamp_min(eps)
    if bool((n1 <= eps).any()):  # K = 0 (no weighted edges): R = I
        u1 = torch.where(n1 <= eps, V[:, :, 0], u1)
        k2 = torch.where(n1 <= eps, V[:, :, 1], k2)
    w2 = k2 - (u1 * k2).sum(-1, keepdim=True) * u1
    n2 = (w2 * w2).sum(-1, keepdim=True).sqrt()
    bad = n2 <= (1e-6 if K.dtype == torch.float32 else 1e-12) * n1
    if bool(bad.any()):  # (near) rank-1 covariance: any perpendicular
        ax = torch.zeros_like(u1)
        ax.scatter_(1, u1.abs().argmin(dim=-1, keepdim=True), 1.0)
        perp = torch.cross(u1, ax, dim=-1)
        perp = perp / perp.norm(dim=-1, keepdim=True).clamp_min(eps)
        u2 = torch.where(bad, perp, w2 / n2.clamp_min(eps))
    else:
        u2 = w2 / n2
    u3 = torch.cross(u1, u2, dim=-1)
    Ut = torch.stack([u1, u2, u3], dim=1)  # rows u_i
    R = _mm3(Ut.transpose(1, 2), V.transpose(1, 2))  # U V^T
    sig = (Ut * KVt).sum(dim=-1)  # u_i . K v_i (last may be negative)
    return R, V, sig


class _PolarRotation(torch.autograd.Function):
    """R = argmax_{R in SO(3)} tr(R^T K), batched. Backward: dR = R V (X~ / (s_i + s_j)) V^T,
    which only blows up when two signed singular values cancel (not for repeated ones)."""

    @staticmethod
    def forward(ctx, K, V0=None):
        R, V, sig = _polar_forward(K.detach(), V0=V0)
        ctx.save_for_backward(R, V, sig)
        ctx.mark_non_differentiable(V)
        return R, V

    @staticmethod
    def backward(ctx, G, _gV=None):
        R, V, sig = ctx.saved_tensors
        return _polar_backward(R, V, sig, G), None


def _polar_backward(R, V, sig, G):
    """dL/dK for dL/dR = G of R = polar(K) (see `_PolarRotation`); fused Dr.Jit when it can."""
    if _FUSED_ROTATIONS:
        gK = rotation_backward(R, V, sig, G)
        if gK is not None:
            return gK
    Vt = V.transpose(1, 2)
    M = _mm3(_mm3(Vt, R.transpose(1, 2)), _mm3(G, V))
    den = sig[:, :, None] + sig[:, None, :]
    tol = 1e-12 * sig.abs().amax(dim=-1).clamp_min(1e-30)[:, None, None]
    den = torch.where(den.abs() < tol, torch.where(den < 0, -tol, tol), den)
    Q = (M - M.transpose(1, 2)) / den
    return _mm3(_mm3(R, V), _mm3(Q, Vt))


def polar_rotation(K: torch.Tensor, V0: torch.Tensor | None = None, return_v: bool = False):
    """(N,3,3) covariances -> (N,3,3) rotations U diag(1,1,sign det(UV^T)) V^T of K = U S V^T.

    ``V0`` (N,3,3), optional: right singular vectors of a nearby K (warm start, e.g. the
    previous ARAP iteration's); ``return_v`` also returns this call's V (no gradient)."""
    R, V = _PolarRotation.apply(K, V0)
    return (R, V) if return_v else R


class _LocalStep(torch.autograd.Function):
    """ARAP's local step and right-hand side as one function with a hand-written backward.

    apply(X (N,3), e (E,3) rest edges p_a - p_b, w (E,) weights, solver, V0) -> (b (N,3), V)

    K_i = sum_{edges k at i} c_k (x_a - x_b)(p_a - p_b)^T (c = w, or w^2 for neo3df),
    R_i = polar(K_i), b_i = sum_j 0.5 w_ij (R_i + R_j)(p_i - p_j). V (N,3,3) are the right
    singular vectors (a warm start for the next iteration, no gradient). Gradients flow to X, e
    and w (first order)."""

    @staticmethod
    def forward(ctx, X, e, w, solver, V0=None):
        neo = solver.system == "neo3df"
        ctx.solver, ctx.neo = solver, neo
        # the fused kernel turns a NaN into a finite number (measured: one NaN rest coordinate
        # gave an all-finite result 0.4-0.66 off); a non-finite input takes the torch path,
        # which carries it into the result, where the caller's finite checks see it
        finite = all(bool(torch.isfinite(t).all()) for t in (X, e, w))
        if _FUSED_ROTATIONS and finite and X.dtype == torch.float64 and arap_local.available():
            rhs, V, ctx.state = arap_local.forward(solver, X, e, w, neo, V0)
            ctx.mark_non_differentiable(V)
            return rhs, V
        ctx.state = None
        a, b = solver.edges[:, 0], solver.edges[:, 1]
        cw = w * w if neo else w
        ed = X[a] - X[b]
        outer = ((cw[:, None] * ed)[:, :, None] * e[:, None, :]).reshape(-1, 9)
        n = solver.n
        K = torch.zeros(n, 9, dtype=X.dtype).index_add_(0, a, outer).index_add_(0, b, outer)
        R, V, sig = _polar_forward(K.reshape(-1, 3, 3), V0=V0)
        q = w[:, None] * e
        S = R[a] + R[b]  # (E,3,3)
        Sq = 0.5 * _mv3(S, q)
        rhs = torch.zeros(n, 3, dtype=X.dtype).index_add_(0, a, Sq).index_add_(0, b, -Sq)
        ctx.save_for_backward(ed, e, w, cw, q, R, V, sig, S)
        ctx.mark_non_differentiable(V)
        return rhs, V

    @staticmethod
    def backward(ctx, g_rhs, _gV=None):
        solver = ctx.solver
        if ctx.state is not None:
            gX, ge, gw = arap_local.backward(ctx.state, g_rhs, not solver._detach_rotations)
            return gX, ge.to(g_rhs.dtype), gw.to(g_rhs.dtype), None, None
        ed, e, w, cw, q, R, V, sig, S = ctx.saved_tensors
        a, b = solver.edges[:, 0], solver.edges[:, 1]
        n = solver.n
        gd = g_rhs[a] - g_rhs[b]  # (E,3)
        gq = 0.5 * _mv3(S.transpose(1, 2), gd)
        ge = w[:, None] * gq
        gw = (e * gq).sum(-1)
        gX = None
        if not solver._detach_rotations:  # testing only: the public NEO-3DF code's behaviour
            gS = (0.5 * gd[:, :, None] * q[:, None, :]).reshape(-1, 9)
            gR = torch.zeros(n, 9, dtype=gd.dtype).index_add_(0, a, gS).index_add_(0, b, gS)
            gK = _polar_backward(R, V, sig, gR.reshape(-1, 3, 3))
            gKe = gK[a] + gK[b]  # (E,3,3)
            gKe_e = _mv3(gKe, e)
            gcw = (ed * gKe_e).sum(-1)
            ged = cw[:, None] * gKe_e
            ge = ge + cw[:, None] * _mv3(gKe.transpose(1, 2), ed)
            gw = gw + (2 * w * gcw if ctx.neo else gcw)
            gX = torch.zeros(n, 3, dtype=gd.dtype).index_add_(0, a, ged).index_add_(0, b, -ged)
        return gX, ge, gw, None, None


# ----------------------------------------------------------------------------------------
# Laplacian helpers (vectorised over edges)
# ----------------------------------------------------------------------------------------


def _lap_apply(w: torch.Tensor, edges: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(L x) with L_ii = sum_j w_ij, L_ij = -w_ij; w (E,), edges (E,2), x (N,3)."""
    a, b = edges[:, 0], edges[:, 1]
    d = w[:, None] * (x[a] - x[b])
    out = torch.zeros_like(x, dtype=torch.result_type(d, x))
    out = out.index_add(0, a, d)
    return out.index_add(0, b, -d)


def cotangent_weights(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    face_edge: torch.Tensor,
    n_edges: int,
    min_weight: float | None = None,
) -> torch.Tensor:
    """Per-edge cotangent weights w_ij = (cot alpha + cot beta)/2, differentiable in vertices.

    vertices (N,3), faces (F,3) long, face_edge (F,3): index of the edge opposite corner k.
    Each corner's angle uses its own triangle (corners 0, 1, 2 all distinct)."""
    p = vertices[faces]  # (F,3,3)
    d = torch.roll(p, -1, dims=1) - p  # d_k = p_{k+1} - p_k
    # corner k: a = d_k, b = p_{k+2} - p_k = -d_{k+2}; |a x b| = twice the area, same for all k
    dots = -(d * torch.roll(d, 1, dims=1)).sum(-1)  # a . b = -d_k . d_{k-1} = -d_k . d_{k+2}
    cr = torch.linalg.norm(torch.cross(d[:, 0], d[:, 1], dim=-1), dim=-1)
    scale = (d[:, 0] * d[:, 0]).sum(-1).detach().mean() + 1e-300
    cot = dots / cr.clamp_min(1e-14 * scale)[:, None]  # (F,3)
    w = torch.zeros(n_edges, dtype=vertices.dtype, device=vertices.device)
    w = w.index_add(0, face_edge.reshape(-1), 0.5 * cot.reshape(-1))
    if min_weight is not None:
        w = w.clamp_min(min_weight)
    return w


# ----------------------------------------------------------------------------------------
# Sparse factor + adjoint solve
# ----------------------------------------------------------------------------------------

_LIVE_FACTORS: "weakref.WeakSet" = weakref.WeakSet()


class _Factor:
    """Cholesky factor of the free block of M (M = L or L^2) plus the coupling blocks."""

    def __init__(
        self,
        w: np.ndarray,
        edges: np.ndarray,
        n: int,
        free: np.ndarray,
        handles: np.ndarray,
        squared: bool,
    ):
        global _FACTORIZATIONS
        import cholespy

        _LIVE_FACTORS.add(self)
        a, b = edges[:, 0], edges[:, 1]
        off = sp.coo_matrix(
            (np.concatenate([-w, -w]), (np.concatenate([a, b]), np.concatenate([b, a]))),
            shape=(n, n),
        ).tocsr()
        diag = np.asarray(-off.sum(axis=1)).ravel()
        L = (off + sp.diags(diag)).tocsr()
        self.L = L
        M = (L @ L).tocsr() if squared else L
        Mff = M[free][:, free].tocoo()
        self.Mfh = M[free][:, handles].tocsr()
        self.Mhf = M[handles][:, free].tocsr()
        self.n_free = len(free)
        try:
            self.chol = cholespy.CholeskySolverD(
                self.n_free,
                Mff.row.astype(np.int32),
                Mff.col.astype(np.int32),
                Mff.data.astype(np.float64),
                cholespy.MatrixType.COO,
            )
        except ValueError as exc:  # (a component without a handle is refused before this)
            if "positive definite" not in str(exc):
                raise
            big = float(np.abs(w).max()) if len(w) else 0.0
            raise DrlabInputError(
                "arap: the system is not positive definite in floating point (largest |weight| "
                f"{big:.3g}): near-collapsed triangles give cotangent weights ~1/their area; "
                "fix the mesh, or pass min_weight=/laplacian='combinatorial' or system='sorkine'"
            ) from None
        _FACTORIZATIONS += 1

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        rhs = np.ascontiguousarray(rhs, dtype=np.float64)
        x = np.zeros_like(rhs)
        self.chol.solve(rhs, x)
        return x


class _HandleSolve(torch.autograd.Function):
    """x = argmin with (M x)_f = r_f, x_h = h, M = L(w) (sorkine) or L(w)^2 (neo3df)."""

    @staticmethod
    def forward(ctx, w, r, h, solver):
        fac = solver._factor(w)
        free, hid = solver.free, solver.handles
        r64 = r.detach().double().cpu().numpy()
        h64 = h.detach().double().cpu().numpy()
        rhs = r64[free] - fac.Mfh @ h64
        xf = fac.solve(rhs)
        x = np.empty((solver.n, 3))
        x[free] = xf
        x[hid] = h64
        xt = torch.from_numpy(x).to(r.dtype)
        ctx.solver, ctx.fac = solver, fac
        ctx.save_for_backward(xt)
        ctx.w_grad = bool(ctx.needs_input_grad[0])
        return xt

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        solver, fac = ctx.solver, ctx.fac
        free, hid = solver.free, solver.handles
        g64 = g.detach().double().cpu().numpy()
        lam_f = fac.solve(g64[free])
        lam = np.zeros((solver.n, 3))
        lam[free] = lam_f
        grad_r = torch.from_numpy(lam).to(g.dtype)
        grad_h = torch.from_numpy(g64[hid] - fac.Mhf @ lam_f).to(g.dtype)
        grad_w = None
        if ctx.w_grad:
            e = solver.edges_np
            x64 = x.double().numpy()
            dl = lam[e[:, 0]] - lam[e[:, 1]]
            dx = x64[e[:, 0]] - x64[e[:, 1]]
            if solver.system == "sorkine":
                gw = -(dl * dx).sum(-1)
            else:  # M = L L:  -lam^T (dL L + L dL) x
                y = fac.L @ x64
                mu = fac.L @ lam
                gw = -(
                    (dl * (y[e[:, 0]] - y[e[:, 1]])).sum(-1)
                    + ((mu[e[:, 0]] - mu[e[:, 1]]) * dx).sum(-1)
                )
            grad_w = torch.from_numpy(gw).to(g.dtype)
        return grad_w, grad_r, grad_h, None


# ----------------------------------------------------------------------------------------
# Solver object
# ----------------------------------------------------------------------------------------


def _indices(x, what: str) -> np.ndarray:
    """`x` (a tensor or array of vertex indices) as int64, refusing booleans (a mask is not a
    list of indices) and fractional values (20.7 was truncated to 20 without a word)."""
    a = np.asarray(torch.as_tensor(x).detach().cpu().numpy())
    if a.dtype == bool:
        raise DrlabInputError(f"arap: {what} must be vertex indices, got a boolean mask")
    if a.dtype.kind == "f":
        if not np.isfinite(a).all() or (a != np.round(a)).any():
            raise DrlabInputError(
                f"arap: {what} must be whole vertex indices, got fractional values"
            )
    elif a.dtype.kind not in "iu":
        raise DrlabInputError(f"arap: {what} must be vertex indices, got dtype {a.dtype}")
    return a.astype(np.int64)


def _check_components_have_handles(edges: np.ndarray, n: int, handles: np.ndarray) -> None:
    """DrlabInputError when a connected component of the mesh (edges (E,2), n vertices) holds
    no handle: its position is undetermined (a singular system; the sparse factorisation said
    only "Matrix is not positive definite"). A vertex in no face is a component of its own."""
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, comp = connected_components(graph, directed=False)
    held = np.zeros(count, dtype=bool)
    held[comp[handles]] = True
    if held.all():
        return
    loose = np.nonzero(~held)[0]
    first = int(np.nonzero(comp == loose[0])[0][0])  # a vertex of the first such component
    size = int((comp == loose[0]).sum())
    what = "a vertex in no face" if size == 1 else f"{size} vertices"
    raise DrlabInputError(
        f"arap: {len(loose)} of the mesh's {count} connected components have no handle vertex "
        f"(e.g. the one holding vertex {first}, {what}): their position is undetermined; "
        "give each component a handle"
    )


class ArapSolver:
    """Precomputed topology and cached sparse factor(s) for one (mesh, handles, options).

    faces (F,3) long, n_vertices N, handle_idx (H,) long unique. Call :meth:`deform`."""

    def __init__(
        self,
        faces,
        n_vertices: int,
        handle_idx,
        laplacian: str = "cotangent",
        system: str = "neo3df",
        init: str = "laplacian",
        min_weight: float | None = None,
        differentiate_weights: bool = True,
        max_cached_factors: int = 2,
    ):
        if laplacian not in ("cotangent", "combinatorial"):
            raise DrlabInputError(
                f"arap: laplacian must be 'cotangent' or 'combinatorial', got {laplacian!r}"
            )
        if system not in ("neo3df", "sorkine"):
            raise DrlabInputError(f"arap: system must be 'neo3df' or 'sorkine', got {system!r}")
        if init not in ("laplacian", "rest"):
            raise DrlabInputError(f"arap: init must be 'laplacian' or 'rest', got {init!r}")
        f = _indices(faces, "faces")
        if f.ndim != 2 or f.shape[1] != 3 or f.size == 0:
            raise DrlabInputError(f"arap: faces must be (F,3), got {f.shape}")
        n = int(n_vertices)
        if f.min() < 0 or f.max() >= n:
            raise DrlabInputError("arap: face index out of range")
        # A face with a repeated corner ([i, i, j]) has no area and no rotation to fit; kept, it
        # made a self-loop "edge" (i, i) whose clamped ~1e14 cotangent cancelled in the diagonal
        # with catastrophic round-off (the result moved by 4 % of the mesh's size).
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        if f.size == 0:
            raise DrlabInputError("arap: every face repeats a corner index (no triangle left)")
        hidx = _indices(handle_idx, "handle_idx").ravel()
        if hidx.size == 0:
            raise DrlabInputError("arap: at least one handle vertex is required")
        if hidx.min() < 0 or hidx.max() >= n:
            raise DrlabInputError("arap: handle index out of range")
        if np.unique(hidx).size != hidx.size:
            raise DrlabInputError("arap: handle indices must be unique")
        self.n, self.laplacian, self.system, self.init = n, laplacian, system, init
        self.min_weight, self.differentiate_weights = min_weight, differentiate_weights
        # undirected edges; face_edge[f, k] = edge opposite corner k
        he = np.stack([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], axis=1).reshape(-1, 2)
        he = np.sort(he, axis=1)
        edges, inv = np.unique(he, axis=0, return_inverse=True)
        self.edges_np = edges
        _check_components_have_handles(edges, n, hidx)
        self.face_edge = torch.from_numpy(inv.reshape(-1, 3).astype(np.int64))
        self.faces = torch.from_numpy(f)
        self.edges = torch.from_numpy(edges)
        self.src = torch.cat([self.edges[:, 0], self.edges[:, 1]])  # directed edges i->j
        self.dst = torch.cat([self.edges[:, 1], self.edges[:, 0]])
        mask = np.ones(n, dtype=bool)
        mask[hidx] = False
        self.free = np.nonzero(mask)[0]
        self.handles = hidx
        self.handles_t = torch.from_numpy(hidx)
        self._factors: OrderedDict = OrderedDict()
        self._max_factors = max_cached_factors
        self.n_factorizations = 0
        self._detach_rotations = False

    # -- weights / factor ------------------------------------------------------------------
    def weights(self, vertices: torch.Tensor) -> torch.Tensor:
        if self.laplacian == "combinatorial":
            return torch.ones(len(self.edges_np), dtype=vertices.dtype)
        w = cotangent_weights(
            vertices, self.faces, self.face_edge, len(self.edges_np), self.min_weight
        )
        return w if self.differentiate_weights else w.detach()

    def _factor(self, w: torch.Tensor) -> _Factor:
        w64 = np.ascontiguousarray(w.detach().double().cpu().numpy())
        key = hashlib.sha1(w64.tobytes()).hexdigest() if self.laplacian == "cotangent" else "const"
        fac = self._factors.get(key)
        if fac is None:
            fac = _Factor(
                w64, self.edges_np, self.n, self.free, self.handles, self.system == "neo3df"
            )
            self.n_factorizations += 1
            self._factors[key] = fac
            while len(self._factors) > self._max_factors:
                self._factors.popitem(last=False)
        else:
            self._factors.move_to_end(key)
        return fac

    # -- ARAP steps ------------------------------------------------------------------------
    def _rotated_rhs(self, X, e, w, V0=None):
        """b_i = sum_j 0.5 w_ij (R_i + R_j)(p_i - p_j) with R from the (weighted) covariance;
        returns (b, V) (`_LocalStep`)."""
        return _LocalStep.apply(X, e, w, self, V0)

    def deform(
        self, vertices: torch.Tensor, handle_pos: torch.Tensor, iters: int = 2
    ) -> torch.Tensor:
        if not isinstance(vertices, torch.Tensor) or not vertices.is_floating_point():
            raise DrlabInputError(
                "arap: vertices must be a floating-point torch tensor (N,3), got "
                f"{type(vertices).__name__} {getattr(vertices, 'dtype', '')}"
            )
        if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)):
            raise DrlabInputError(f"arap: iters must be an integer, got {iters!r}")
        P = vertices
        H = torch.as_tensor(handle_pos, dtype=P.dtype)
        if P.ndim != 2 or P.shape != (self.n, 3):
            raise DrlabInputError(f"arap: vertices must be ({self.n},3), got {tuple(P.shape)}")
        if H.shape != (len(self.handles), 3):
            raise DrlabInputError(
                f"arap: handle_pos must be ({len(self.handles)},3), got {tuple(H.shape)}"
            )
        if iters < 0:
            raise DrlabInputError("arap: iters must be >= 0")
        if self.free.size == 0:  # every vertex a handle: nothing to solve (and CHOLMOD fails
            return P.index_put((self.handles_t,), H)  # on an empty system)
        w = self.weights(P)
        LP = _lap_apply(w, self.edges, P)
        neo = self.system == "neo3df"
        if neo or self.init == "laplacian":
            r = _lap_apply(w, self.edges, LP) if neo else LP
            X = _HandleSolve.apply(w, r, H, self)
        else:
            X = P.index_put((self.handles_t,), H)
        if iters > 0:
            e = P[self.edges[:, 0]] - P[self.edges[:, 1]]  # rest edges p_a - p_b, (E,3)
        V0 = None
        for _ in range(iters):
            b, V0 = self._rotated_rhs(X, e, w, V0=V0)
            r = _lap_apply(w, self.edges, b) if neo else b
            X = _HandleSolve.apply(w, r, H, self)
        return X


_SOLVERS: OrderedDict = OrderedDict()
_MAX_SOLVERS = 8


def clear_cache() -> None:
    """Drop the cached solvers (and their factors)."""
    _SOLVERS.clear()


def _release_factors() -> None:
    """At exit, free every CHOLMOD factor still alive, including those held by autograd graphs
    that outlive the cache (nanobind reports instances alive at interpreter shutdown as leaks)."""
    clear_cache()
    for fac in list(_LIVE_FACTORS):
        fac.chol = None


atexit.register(_release_factors)


def _digest(t, what: str) -> str:
    """A cache key of index array `t` (checked as `_indices`: 20.7 is not 20)."""
    a = np.ascontiguousarray(_indices(t, what))
    return hashlib.sha1(a.tobytes()).hexdigest() + str(a.shape)


def arap_deform(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    handle_idx: torch.Tensor,
    handle_pos: torch.Tensor,
    iters: int = 2,
    laplacian: str = "cotangent",
    system: str = "neo3df",
    init: str = "laplacian",
    min_weight: float | None = None,
    differentiate_weights: bool = True,
) -> torch.Tensor:
    """Differentiable ARAP. vertices (N,3) rest shape, faces (F,3) long, handle_idx (H,) long,
    handle_pos (H,3) target handle positions -> (N,3) deformed vertices (handles exact).

    Gradients flow to ``vertices`` and ``handle_pos``. The solver (topology, factor) is cached
    by a hash of faces / handle_idx / options; see :class:`ArapSolver` for explicit reuse."""
    key = (
        int(vertices.shape[0]),
        _digest(faces, "faces"),
        _digest(handle_idx, "handle_idx"),
        laplacian,
        system,
        init,
        min_weight,
        differentiate_weights,
    )
    solver = _SOLVERS.get(key)
    if solver is None:
        solver = ArapSolver(
            faces,
            vertices.shape[0],
            handle_idx,
            laplacian,
            system,
            init,
            min_weight,
            differentiate_weights,
        )
        _SOLVERS[key] = solver
        while len(_SOLVERS) > _MAX_SOLVERS:
            _SOLVERS.popitem(last=False)
    else:
        _SOLVERS.move_to_end(key)
    return solver.deform(vertices, handle_pos, iters)
