"""ARAP's local step (covariances, rotation fit, rotated right-hand side) and its backward as
fused Dr.Jit kernels over edges and vertices (see `arap._LocalStep` for the maths).

Forward, three kernels: per edge the weighted outer products scattered into the per-vertex
covariances K; per vertex the rotation fit (`polar3.fit_components`); per edge the rotated
rest edges scattered into the right-hand side. Backward, three kernels of the same shape. Every
array is float64 and every per-call value enters as an array (no literals), so each kernel is
compiled once per process. `available()` is False where Dr.Jit has no CPU backend (the caller
then runs the torch version).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Optional

import torch

from drlab.framework.geometry import polar3


def available() -> bool:
    dr, _ = polar3._module(torch.device("cpu"))
    return dr is not None


def _cols(m, t: torch.Tensor):
    """(K, c) torch float64 -> c Dr.Jit Float64 column arrays."""
    tt = t.detach().to(torch.float64).t().contiguous()
    return [m.Float64(tt[i]) for i in range(tt.shape[0])]


def _to_torch(dr, arrays, rows: int) -> torch.Tensor:
    """Evaluate Dr.Jit column arrays and stack them into a (rows, len(arrays)) torch tensor."""
    dr.eval(*arrays)
    dr.sync_thread()
    return torch.stack([a.torch() for a in arrays], 1).reshape(rows, len(arrays))


def _gather_rows(dr, m, flat, idx, width: int):
    """Components of rows `idx` of a flat (rows x width) Dr.Jit array."""
    return [dr.gather(m.Float64, flat, width * idx + c) for c in range(width)]


def _scatter_rows(dr, target, values, idx, width: int, sign: float = 1.0) -> None:
    for c, v in enumerate(values):
        dr.scatter_reduce(dr.ReduceOp.Add, target, v if sign > 0 else -v, width * idx + c)


class LocalState:
    """What the backward needs: Dr.Jit arrays of the edge ends, X, e, w, c and R, V, sig."""


@contextmanager
def _one_thread(dr):
    """Dr.Jit's CPU kernels on one thread inside the block: their scatter-adds (the covariances,
    the right-hand side and the gradients) then add in one order, so identical calls give the
    same bits (on 2 threads 8 identical calls gave up to 8 different gradients, 5e-14 apart,
    which a fit can amplify). The bench's ratios were measured this way (`drlab bench arap`)."""
    old = dr.thread_count()
    dr.set_thread_count(1)
    try:
        yield
    finally:
        dr.set_thread_count(old)


def forward(solver, X: torch.Tensor, e: torch.Tensor, w: torch.Tensor, neo: bool, V0=None):
    """(rhs (N,3), V (N,3,3), state) of the local step; X (N,3), e (E,3), w (E,) float64."""
    dr, _ = polar3._module(torch.device("cpu"))
    with _one_thread(dr):
        return _forward(solver, X, e, w, neo, V0)


def _forward(solver, X: torch.Tensor, e: torch.Tensor, w: torch.Tensor, neo: bool, V0=None):
    dr, m = polar3._module(torch.device("cpu"))
    F = m.Float64
    n = solver.n
    ia, ib = _edge_index(solver, m)
    st = LocalState()
    st.n, st.neo, st.ia, st.ib = n, neo, ia, ib
    st.xf = F(X.detach().to(torch.float64).reshape(-1).contiguous())
    st.e = _cols(m, e)
    st.w = F(w.detach().to(torch.float64).contiguous())
    st.c = st.w * st.w if neo else st.w
    xa, xb = _gather_rows(dr, m, st.xf, ia, 3), _gather_rows(dr, m, st.xf, ib, 3)
    ed = [p - q for p, q in zip(xa, xb)]
    K = dr.zeros(F, 9 * n)
    for i in range(3):
        ci = st.c * ed[i]
        for j in range(3):
            v = ci * st.e[j]
            dr.scatter_reduce(dr.ReduceOp.Add, K, v, 9 * ia + 3 * i + j)
            dr.scatter_reduce(dr.ReduceOp.Add, K, v, 9 * ib + 3 * i + j)
    dr.eval(K)
    ivert = dr.arange(m.UInt32, n)
    k = [[dr.gather(F, K, 9 * ivert + 3 * i + j) for j in range(3)] for i in range(3)]
    w0 = None
    if V0 is not None:
        vt = V0.detach().reshape(n, 9).t().contiguous()
        w0 = [[F(vt[3 * i + j]) for j in range(3)] for i in range(3)]
    R, V, sig = polar3.fit_components(dr, m, k, w0)
    st.R = [R[i][j] for i in range(3) for j in range(3)]
    st.V = [V[i][j] for i in range(3) for j in range(3)]
    st.sig = sig
    dr.eval(*st.R, *st.V, *st.sig)
    # per edge: 0.5 (R_a + R_b) (w e), + at a, - at b
    S = _pair_sum(dr, m, st.R, ia, ib)
    q = [st.w * x for x in st.e]
    Sq = [0.5 * (S[3 * i] * q[0] + S[3 * i + 1] * q[1] + S[3 * i + 2] * q[2]) for i in range(3)]
    rhs = dr.zeros(F, 3 * n)
    _scatter_rows(dr, rhs, Sq, ia, 3)
    _scatter_rows(dr, rhs, Sq, ib, 3, -1.0)
    out = _to_torch(dr, [rhs], 3 * n).reshape(n, 3)
    Vt = _to_torch(dr, st.V, n).reshape(n, 3, 3)
    return out.to(X.dtype), Vt.to(X.dtype), st


def backward(st: LocalState, g_rhs: torch.Tensor, rotations: bool = True):
    """(gX (N,3) or None, ge (E,3), gw (E,)) for dL/d(rhs) = g_rhs (N,3); `rotations=False`
    treats R as constant (testing the public NEO-3DF code's behaviour)."""
    dr, _ = polar3._module(torch.device("cpu"))
    with _one_thread(dr):
        return _backward(st, g_rhs, rotations)


def _backward(st: LocalState, g_rhs: torch.Tensor, rotations: bool = True):
    dr, m = polar3._module(torch.device("cpu"))
    F = m.Float64
    n, ia, ib = st.n, st.ia, st.ib
    gf = F(g_rhs.detach().to(torch.float64).reshape(-1).contiguous())
    gd = [p - q for p, q in zip(_gather_rows(dr, m, gf, ia, 3), _gather_rows(dr, m, gf, ib, 3))]
    S = _pair_sum(dr, m, st.R, ia, ib)
    # rhs = 0.5 S q at a (minus at b): dq = 0.5 S^T gd, dS = 0.5 gd q^T
    gq = [0.5 * (S[j] * gd[0] + S[3 + j] * gd[1] + S[6 + j] * gd[2]) for j in range(3)]
    ge = [st.w * x for x in gq]
    gw = st.e[0] * gq[0] + st.e[1] * gq[1] + st.e[2] * gq[2]
    if not rotations:
        return None, _to_torch(dr, ge, -1), _to_torch(dr, [gw], -1)[:, 0]
    q = [st.w * x for x in st.e]
    gR = dr.zeros(F, 9 * n)
    for i in range(3):
        hg = 0.5 * gd[i]
        for j in range(3):
            v = hg * q[j]
            dr.scatter_reduce(dr.ReduceOp.Add, gR, v, 9 * ia + 3 * i + j)
            dr.scatter_reduce(dr.ReduceOp.Add, gR, v, 9 * ib + 3 * i + j)
    dr.eval(gR, *ge, gw)
    ivert = dr.arange(m.UInt32, n)
    G = [[dr.gather(F, gR, 9 * ivert + 3 * i + j) for j in range(3)] for i in range(3)]
    Rm = [[st.R[3 * i + j] for j in range(3)] for i in range(3)]
    Vm = [[st.V[3 * i + j] for j in range(3)] for i in range(3)]
    gK = polar3.backward_components(dr, m, Rm, Vm, st.sig, G)
    gKc = [gK[i][j] for i in range(3) for j in range(3)]
    dr.eval(*gKc)
    gKe = _pair_sum(dr, m, gKc, ia, ib)
    xa, xb = _gather_rows(dr, m, st.xf, ia, 3), _gather_rows(dr, m, st.xf, ib, 3)
    ed = [p - q for p, q in zip(xa, xb)]
    # K += c ed e^T at a and b: d(ed) = c gKe e, de = c gKe^T ed, dc = ed^T gKe e
    gKe_e = [sum(gKe[3 * i + j] * st.e[j] for j in range(3)) for i in range(3)]
    gc = ed[0] * gKe_e[0] + ed[1] * gKe_e[1] + ed[2] * gKe_e[2]
    ged = [st.c * x for x in gKe_e]
    ge = [ge[j] + st.c * sum(gKe[3 * i + j] * ed[i] for i in range(3)) for j in range(3)]
    gw = gw + (2.0 * st.w * gc if st.neo else gc)
    gX = dr.zeros(F, 3 * n)
    _scatter_rows(dr, gX, ged, ia, 3)
    _scatter_rows(dr, gX, ged, ib, 3, -1.0)
    dr.eval(gX, *ge, gw)
    dr.sync_thread()
    return (
        _to_torch(dr, [gX], 3 * n).reshape(n, 3),
        _to_torch(dr, ge, -1),
        _to_torch(dr, [gw], -1)[:, 0],
    )


def _pair_sum(dr, m, comps, ia, ib):
    """Per edge, the sum of the two end vertices' values of each (evaluated) component array."""
    return [dr.gather(m.Float64, c, ia) + dr.gather(m.Float64, c, ib) for c in comps]


def _edge_index(solver, m):
    """The solver's edge ends as Dr.Jit UInt32 arrays (cached on the solver)."""
    cache: Optional[tuple] = getattr(solver, "_dr_edges", None)
    if cache is None:
        e = solver.edges.to(torch.int32)
        cache = (m.UInt32(m.Int32(e[:, 0].contiguous())), m.UInt32(m.Int32(e[:, 1].contiguous())))
        solver._dr_edges = cache
    return cache
