"""Batched 3x3 special-orthogonal polar factor as ONE fused Dr.Jit kernel (ARAP's local step).

    rotation_fit(K (N, 3, 3) float64 torch, V0=None) -> (R, V, sig) torch, or None

R = U V^T with K = U diag(sig) V^T, det U = det V = +1 (the last signed singular value takes
the sign of det K: R = U_svd diag(1, 1, sign det(U_svd V_svd^T)) V_svd^T), V the right singular
vectors (columns) sorted by decreasing singular value. The algorithm is the one of
`arap._polar_forward` (cyclic Jacobi on K^T K with the smallest-rotation t = tan(phi) form,
optionally warm-started from V0, then U from K V by Gram-Schmidt), written on per-component
Dr.Jit arrays so that every sweep, the sort and the Gram-Schmidt step run in one pass over the
N matrices instead of ~200 torch passes. A fixed number of sweeps replaces the early stop
(converged pairs rotate by exactly 0). Float64 throughout; no literal depends on the input, so
the kernel is compiled once per process (and cached on disk by Dr.Jit).

Returns None when no Dr.Jit backend matches the tensor's device (the caller falls back to
torch).
"""

from __future__ import annotations

from typing import Optional

import torch

SWEEPS = 6  # cyclic Jacobi converges quadratically: 4-5 sweeps reach round-off


def _module(device: torch.device):
    """The Dr.Jit array module for `device` (drjit.llvm / drjit.cuda), or (None, None)."""
    try:
        from drlab.framework.render import backend

        dr = backend.drjit_only()
    except Exception:  # no usable Dr.Jit (e.g. no libLLVM): torch fallback
        return None, None
    if device.type == "cuda" and dr.has_backend(dr.JitBackend.CUDA):
        import drjit.cuda as m

        return dr, m
    if device.type == "cpu" and dr.has_backend(dr.JitBackend.LLVM):
        import drjit.llvm as m

        return dr, m
    return None, None


def _jacobi(dr, m, a, vc, sweeps: int):
    """Cyclic Jacobi on the symmetric 3x3 `a` (a[i][j] arrays); `vc[p][k]` = V[k, p] is
    updated in place. Returns the eigenvalues (diagonal)."""
    F = m.Float64
    tiny = 2.2250738585072014e-308
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            r = 3 - p - q
            apq = a[p][q]
            small = dr.abs(apq) <= tiny
            theta = (a[q][q] - a[p][p]) / dr.select(small, F(1.0), 2.0 * apq)
            t = dr.sign(theta) / (dr.abs(theta) + dr.sqrt(theta * theta + 1.0))
            t = dr.select(theta == 0, F(1.0), t)
            t = dr.select(small, F(0.0), t)
            c = dr.rsqrt(t * t + 1.0)
            s = t * c
            tapq = t * apq
            app, aqq = a[p][p] - tapq, a[q][q] + tapq
            arp = c * a[r][p] - s * a[r][q]
            arq = s * a[r][p] + c * a[r][q]
            a[p][p], a[q][q] = app, aqq
            a[p][q] = a[q][p] = F(0.0)
            a[r][p] = a[p][r] = arp
            a[r][q] = a[q][r] = arq
            vp, vq = vc[p], vc[q]
            vc[p] = [c * x - s * y for x, y in zip(vp, vq)]
            vc[q] = [s * x + c * y for x, y in zip(vp, vq)]
    return [a[0][0], a[1][1], a[2][2]]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def fit_components(dr, m, k, w0=None, sweeps: int = SWEEPS):
    """The fused fit on 3x3 lists of Dr.Jit Float64 arrays: K (`k[i][j]`), optional warm
    start V0 (`w0[i][j]` = V0[i, j]). Returns (R, V, sig): R[i][j], V[i][j] (columns = right
    singular vectors) and the 3 signed singular values, all unevaluated."""
    F = m.Float64
    # K^T K, symmetric
    kk = [[sum(k[r][i] * k[r][j] for r in range(3)) for j in range(3)] for i in range(3)]
    one, zero = F(1.0), F(0.0)
    if w0 is not None:
        # diagonalise V0^T (K^T K) V0, then V = V0 V'
        t1 = [[sum(kk[i][r] * w0[r][j] for r in range(3)) for j in range(3)] for i in range(3)]
        a = [[sum(w0[r][i] * t1[r][j] for r in range(3)) for j in range(3)] for i in range(3)]
    else:
        a = kk
    vc = [[one if kk_ == p else zero for kk_ in range(3)] for p in range(3)]
    ev = _jacobi(dr, m, [row[:] for row in a], vc, sweeps)
    if w0 is not None:  # columns of V0 V': (V0 V')[k, p] = sum_r V0[k, r] vc[p][r]
        vc = [[sum(w0[kr][r] * vc[p][r] for r in range(3)) for kr in range(3)] for p in range(3)]
    # sort columns by decreasing eigenvalue (compare-swap network)
    cols = list(zip(ev, vc))

    def cswap(i, j):
        (ei, vi), (ej, vj) = cols[i], cols[j]
        sw = ej > ei
        cols[i] = (dr.select(sw, ej, ei), [dr.select(sw, y, x) for x, y in zip(vi, vj)])
        cols[j] = (dr.select(sw, ei, ej), [dr.select(sw, x, y) for x, y in zip(vi, vj)])

    cswap(0, 1)
    cswap(0, 2)
    cswap(1, 2)
    v1, v2 = cols[0][1], cols[1][1]
    v3 = _cross(v1, v2)  # right-handed V
    Vc = [v1, v2, v3]
    kv = [[_dot(k[r], Vc[i]) for r in range(3)] for i in range(3)]  # kv[i] = K v_i
    tiny = 2.2250738585072014e-308
    k1, k2 = kv[0], kv[1]
    n1 = dr.sqrt(_dot(k1, k1))
    zero_k = n1 <= tiny  # K = 0 (no weighted edges): R = I
    inv1 = 1.0 / dr.maximum(n1, tiny)
    u1 = [dr.select(zero_k, v, x * inv1) for x, v in zip(k1, v1)]
    k2 = [dr.select(zero_k, v, x) for x, v in zip(k2, v2)]
    d = _dot(u1, k2)
    w2 = [x - d * u for x, u in zip(k2, u1)]
    n2 = dr.sqrt(_dot(w2, w2))
    bad = n2 <= 1e-12 * n1
    # (near) rank-1 covariance: any perpendicular, from the axis where |u1| is smallest
    au = [dr.abs(x) for x in u1]
    e0 = (au[0] <= au[1]) & (au[0] <= au[2])
    e1 = (~e0) & (au[1] <= au[2])
    ax = [dr.select(e0, one, zero), dr.select(e1, one, zero), dr.select(e0 | e1, zero, one)]
    perp = _cross(u1, ax)
    pn = 1.0 / dr.maximum(dr.sqrt(_dot(perp, perp)), tiny)
    inv2 = 1.0 / dr.maximum(n2, tiny)
    u2 = [dr.select(bad, p * pn, x * inv2) for p, x in zip(perp, w2)]
    u3 = _cross(u1, u2)
    U = [u1, u2, u3]
    R = [[sum(U[c][i] * Vc[c][j] for c in range(3)) for j in range(3)] for i in range(3)]
    sig = [_dot(U[i], kv[i]) for i in range(3)]
    V = [[Vc[j][i] for j in range(3)] for i in range(3)]
    return R, V, sig


def rotation_fit(K: torch.Tensor, V0: Optional[torch.Tensor] = None, sweeps: int = SWEEPS):
    """(R (N,3,3), V (N,3,3), sig (N,3)) of K (N,3,3) float64 (see module doc), or None."""
    if K.dtype != torch.float64:
        return None
    dr, m = _module(K.device)
    if dr is None:
        return None
    n = K.shape[0]
    k = _load(m, K)
    w0 = None if V0 is None else _load(m, V0)
    R, V, sig = fit_components(dr, m, k, w0, sweeps)
    outs = [R[i][j] for i in range(3) for j in range(3)]
    outs += [V[i][j] for i in range(3) for j in range(3)]
    outs += sig
    dr.eval(*outs)
    dr.sync_thread()
    t = torch.stack([o.torch() for o in outs]).to(K.device)  # (21, N)
    return t[:9].t().reshape(n, 3, 3), t[9:18].t().reshape(n, 3, 3), t[18:].t().contiguous()


def _mm(A, B):
    return [[sum(A[i][r] * B[r][j] for r in range(3)) for j in range(3)] for i in range(3)]


def _tr(A):
    return [[A[j][i] for j in range(3)] for i in range(3)]


def _load(m, T: torch.Tensor):
    """(N, 3, 3) torch -> 3x3 list of Dr.Jit Float64 component arrays (zero-copy views)."""
    t = T.detach().reshape(T.shape[0], 9).t().contiguous()
    return [[m.Float64(t[3 * i + j]) for j in range(3)] for i in range(3)]


def _store(dr, A, n: int, device) -> torch.Tensor:
    outs = [A[i][j] for i in range(3) for j in range(3)]
    dr.eval(*outs)
    dr.sync_thread()
    return torch.stack([o.torch() for o in outs]).to(device).t().reshape(n, 3, 3)


def backward_components(dr, m, R, V, s, G):
    """dL/dK as a 3x3 list of Dr.Jit arrays for dL/dR = G (3x3 lists R, V, G; 3 signed
    singular values s): R V (X~ / (s_i + s_j)) V^T, X~ = M - M^T, M = V^T R^T G V."""
    Vt = _tr(V)
    M = _mm(_mm(Vt, _tr(R)), _mm(G, V))
    smax = dr.maximum(dr.maximum(dr.abs(s[0]), dr.abs(s[1])), dr.abs(s[2]))
    tol = 1e-12 * dr.maximum(smax, 1e-30)
    Q = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(3):
            den = s[i] + s[j]
            den = dr.select(dr.abs(den) < tol, dr.select(den < 0, -tol, tol), den)
            Q[i][j] = (M[i][j] - M[j][i]) / den
    return _mm(_mm(R, V), _mm(Q, Vt))


def rotation_backward(R, V, sig, G):
    """dL/dK (N,3,3) of R = polar(K) for dL/dR = G (N,3,3): R V (X~ / (s_i + s_j)) V^T with
    X~ = M - M^T, M = V^T R^T G V (the closed-form polar-factor derivative, finite for repeated
    singular values), as one fused Dr.Jit kernel; None when no backend fits (see module doc)."""
    if G.dtype != torch.float64:
        return None
    dr, m = _module(G.device)
    if dr is None:
        return None
    st = sig.detach().t().contiguous()
    s = [m.Float64(st[i]) for i in range(3)]
    gK = backward_components(dr, m, _load(m, R), _load(m, V), s, _load(m, G))
    return _store(dr, gK, G.shape[0], G.device).to(G.dtype)
