"""The render terms' per-block dot products straight from the embedding's filter responses, in
Dr.Jit kernels (per level: one forward, one backward per response tensor that needs a
gradient).

`losses.render_term_dots` needs, per block b (one (view, level) of the embedding), the dot
products `losses._PAIRS` of the differences `losses._DIFFS` of five unit CReLU embeddings
e_m = [relu(y_m); relu(-y_m)] / |y_m| (y_m the block's filter responses of mesh m). Written in
torch, that is a CReLU pass per mesh (writing 2x the responses), five difference vectors and
seven dot products over them, and a backward of the same size: ~30 passes over 14 MB vectors,
memory-bound on a CPU (55 ms of a 260 ms LeGO step on 2 cores). Here each entry of the
responses is read once: the kernel forms the differences of the unit CReLU components in
registers and accumulates every dot product over K consecutive entries of a block per thread
(one packet load per mesh); torch sums those partials, one call per level. Nothing of the
CReLU embedding is ever written.

Accuracy: the differences are formed elementwise, as in `losses._RenderTermDots` (a dot product
of two nearly equal meshes' differences is accurate to float32 rounding of the difference
itself, which the Gram matrix of the five embeddings, |a|^2 - 2 a.b + |b|^2, would not be).

The gradient (for a mesh m that needs one) is elementwise given per-block coefficients: with
H_m = dL/de_m = sum_n B_mn e_n (B from the rows' gradients), the CReLU's derivative and the
unit norm's projection give

    dL/dy_m = sum_{n != m} B_mn / (s_m s_n) * y_n * [y_m y_n > 0] + (B_mm - e_m.H_m) / s_m^2 * y_m

(s the block norms, clamped at 1e-8 as in `losses._UnitCRelu`; [.] 0 at a kink, where relu's
derivative is taken as 0). e_m.H_m is a combination of the block dot products e_m.D_q, which
follow from the rows: e_u.(e_u - e_v) = (|e_u|^2 - |e_v|^2 + |D|^2) / 2, and for an m outside
D_q through a difference D_k that links m to one of D_q's meshes, whose row (k, q) the forward
also computes (`extra_pairs`).

Used by `losses.render_term_dots` when the five embeddings come from `GeometricEmbedding.many`
(they carry their responses) and the Mitsuba variant is a JIT one on the tensors' device;
otherwise the torch path runs (tests/test_lego_losses.py compares the two).
"""

from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import torch

from drlab.framework.render.backend import array_xf

#: entries of a block each thread of the forward kernel reduces (8: measured fastest of 4-32 on
#: 2 AVX2 cores; 16 spills registers)
_PER_THREAD = 8


def available(tensors: Sequence[torch.Tensor]) -> bool:
    """True when the kernels can run on these float32 tensors: a JIT Mitsuba variant is set
    (`framework.render.backend.init`) whose device is theirs (LLVM: CPU, CUDA: a GPU)."""
    try:
        import mitsuba as mi

        variant = mi.variant()
    except Exception:  # mitsuba missing or no variant chosen yet
        return False
    if not variant or not all(t.dtype == torch.float32 for t in tensors):
        return False
    cuda = variant.startswith("cuda")
    if not (cuda or variant.startswith("llvm")):
        return False
    return all(t.is_cuda == cuda for t in tensors)


def _incidence(diffs: Sequence[Tuple[int, int]], m: int, q: int) -> int:
    """+1 / -1 / 0: the sign with which e_m enters difference q (e_u - e_v)."""
    u, v = diffs[q]
    return 1 if m == u else -1 if m == v else 0


def _coupled(pairs: Sequence[Tuple[int, int]], m_diffs: set) -> set:
    """Differences q whose gradient coefficient A_mq can be non-zero: those paired with a
    difference containing m."""
    out = set()
    for i, j in pairs:
        if i in m_diffs:
            out.add(j)
        if j in m_diffs:
            out.add(i)
    return out


def _link(diffs, m: int, q: int):
    """(k, sign, w): a difference k = (m, w) or (w, m) with w in difference q, so that
    e_m = sign * D_k + e_w (None if m is in q itself or no difference links them)."""
    u, v = diffs[q]
    for k, (a, c) in enumerate(diffs):
        if m == a and c in (u, v):
            return k, 1.0, c
        if m == c and a in (u, v):
            return k, -1.0, a
    return None


def extra_pairs(diffs, pairs, meshes: Sequence[int]) -> Tuple[Tuple[int, int], ...]:
    """Rows (k, q) beyond `pairs` that the backward of these meshes needs (e_m.D_q for the
    differences q that m's gradient reads but m is not in)."""
    known = {tuple(sorted(p)) for p in pairs}
    out: list = []
    for m in meshes:
        m_diffs = {k for k in range(len(diffs)) if _incidence(diffs, m, k)}
        for q in sorted(_coupled(pairs, m_diffs)):
            if _incidence(diffs, m, q):
                continue
            link = _link(diffs, m, q)
            if link is None:
                raise ValueError(f"response_dots: mesh {m} has no difference linking it to {q}")
            key = tuple(sorted((link[0], q)))
            if key not in known:
                known.add(key)
                out.append(key)
    return tuple(out)


def difference_coefficients(g: torch.Tensor, pairs) -> dict:
    """{(k, q): (n_blocks,)} with dL/dD_k = sum_q W[(k, q)] D_q per block, for rows
    r_p = D_i . D_j (`pairs`) whose gradient is g (P, n_blocks): the other factor of each
    product, twice the factor itself on the diagonal."""
    W: dict = {}
    for p, (i, j) in enumerate(pairs):
        for k, q in ((i, j), (j, i)) if i != j else ((i, i),):
            w = g[p] * (2.0 if i == j else 1.0)
            W[(k, q)] = W[(k, q)] + w if (k, q) in W else w
    return W


def _drjit_types():
    import mitsuba as mi

    return mi.Float, mi.UInt32, mi.TensorXf


def _flat_array(t: torch.Tensor):
    """A Dr.Jit Float over the memory of a contiguous float32 tensor (zero-copy)."""
    Float, _, TensorXf = _drjit_types()
    return Float(TensorXf(t.reshape(-1)).array)


def _rows_kernel(ys: List[torch.Tensor], inv_s: List[torch.Tensor], n: int, diffs, pairs):
    """(P, V) block dot products of the unit-CReLU differences for one level.

    ys: five (V * n,) responses (blocks of n consecutive entries); inv_s: five (V,) inverse
    block norms; pairs: P (i, j) pairs of `diffs`."""
    import drjit as dr

    from drlab.framework.render.torch_bridge import new_scope

    Float, UInt32, _ = _drjit_types()
    V = inv_s[0].shape[0]
    K = next(k for k in (_PER_THREAD, 4, 2, 1) if n % k == 0)
    # thread t reduces the K consecutive entries t * K ... t * K + K - 1 (of block t // per):
    # one packet load of K floats per mesh, 2.3x faster than K gathers (measured, 8 entries
    # of 5 meshes' level-0 responses: 5.9 against 10.3 ms on a loaded machine)
    per = n // K
    T = V * per
    new_scope()  # no reuse of variables over torch memory that torch may since have reused
    Y = [_flat_array(y) for y in ys]
    IS = [_flat_array(s.contiguous()) for s in inv_s]
    tid = dr.arange(UInt32, T)
    b = tid // dr.opaque(UInt32, per)  # opaque: one kernel for every level and resolution
    scale = [dr.gather(Float, s, b) for s in IS]
    packets = [_packet(y, tid, K, T) for y in Y]
    acc = [Float(0.0) for _ in pairs]
    for k in range(K):
        u = [packets[m][k] * scale[m] for m in range(len(Y))]
        pos = [dr.maximum(a, 0.0) for a in u]
        neg = [dr.minimum(a, 0.0) for a in u]  # -relu(-a): its products are relu(-a)'s
        d = [(pos[a] - pos[c], neg[a] - neg[c]) for a, c in diffs]
        acc = [
            dr.fma(d[i][0], d[j][0], dr.fma(d[i][1], d[j][1], acc[r]))
            for r, (i, j) in enumerate(pairs)
        ]
    # the partials of every row side by side, (T, P), written by one scatter of the P values
    # per thread (separate scatters into one buffer would be P kernels), summed per block by
    # one torch call (P calls on the rows apart: 2 ms more a step; Dr.Jit's block_sum per row
    # measured 2x slower than torch)
    part = dr.empty(Float, T * len(acc))
    _packet_store(part, acc, tid)
    dr.eval(part)
    out = part.torch().view(V, per, len(acc)).sum(1).t().contiguous()
    new_scope()
    return out


def _packet(y, index, K: int, T: int) -> list:
    """The K consecutive floats y[K * i ... K * i + K - 1] for every i of `index` (T,): one
    packet load per lane (K a power of two; 1: a plain gather)."""
    import drjit as dr

    if K == 1:
        return [dr.gather(type(y), y, index)]
    p = dr.gather(array_xf(y), y, index, shape=(K, T))
    return [p[k] for k in range(K)]


def _grad_kernel(
    ys: List[torch.Tensor], rows: Dict[int, List[int]], coefs: Dict[int, dict], n: int, M: int
) -> torch.Tensor:
    """(M * V * n,) dL/dy of one response tensor at one level (M rows of V * n entries, the
    layout of the group's responses), in one Dr.Jit kernel: row r holds the sum over its meshes
    m (`rows[r]`) of

        sum_k coefs[m][k][b] * y_k * [y_m y_k > 0] over k != m, plus coefs[m][m][b] * y_m

    (coefs[m]: {k: (V,) float32}, b an entry's block); rows not in `rows` are 0. ys: the five
    meshes' (V * n,) responses.

    Each thread writes K consecutive entries of one row with one packet store, so the kernel's
    output is the gradient tensor itself: two scatters into one buffer would be two kernels
    (Dr.Jit evaluates a scatter's target before the next), and per-row outputs would need a
    concatenation."""
    import drjit as dr

    from drlab.framework.render.torch_bridge import new_scope

    Float, UInt32, _ = _drjit_types()
    N = ys[0].numel()
    K = next(k for k in (_PER_THREAD, 4, 2, 1) if n % k == 0)
    per_row, per_block = N // K, n // K
    T = M * per_row
    new_scope()  # no reuse of variables over torch memory that torch may since have reused
    used = sorted({k for ms in rows.values() for m in ms for k in coefs[m]})
    Y = {k: _flat_array(ys[k]) for k in used}
    C = {m: {k: _flat_array(c.contiguous()) for k, c in coefs[m].items()} for m in coefs}
    tid = dr.arange(UInt32, T)
    r = tid // dr.opaque(UInt32, per_row)  # the thread's row, and its packet within the row
    j = tid - r * dr.opaque(UInt32, per_row)
    b = j // dr.opaque(UInt32, per_block)
    y = {k: _packet(Y[k], j, K, T) for k in used}
    c = {m: {k: dr.gather(Float, a, b) for k, a in C[m].items()} for m in C}
    vals = []  # entry e of every thread's packet
    for e in range(K):
        val = Float(0.0)
        for row, ms in rows.items():
            f = Float(0.0)
            for m in ms:
                ym = y[m][e]
                f = dr.fma(ym, c[m][m], f)
                for k in c[m]:
                    if k != m:
                        yk = y[k][e]
                        f = dr.fma(dr.select(ym * yk > 0.0, yk, 0.0), c[m][k], f)
            val = dr.select(r == row, f, val)
        vals.append(val)
    buf = dr.empty(Float, M * N)  # every entry written: T threads x K
    _packet_store(buf, vals, tid)
    dr.eval(buf)
    grad = buf.torch()  # a view of the kernel's output, which it keeps alive (DLPack)
    new_scope()
    return grad


def _packet_store(buf, values: list, index) -> None:
    """buf[K * i + e] = values[e][i] for every i of `index` (K = len(values)), in one scatter
    (a packet store per lane where K is a power of two)."""
    import drjit as dr

    dr.scatter(buf, values[0] if len(values) == 1 else array_xf(buf)(*values), index)


class ResponseDots(torch.autograd.Function):
    """(len(pairs), n_blocks) block dot products of `diffs` of the unit CReLU embeddings of
    five meshes, from their filter responses.

    plan: (roles, levels, diffs, pairs): roles[m] = (tensor group g, row r): mesh m is row r of
    the responses group g; levels[l] = (V_l, n_l) views and entries per block of level l;
    tensors: group g's response tensors for every level, g-major: tensors[g * L + l] of shape
    (M_g * V_l, ...) (M_g meshes' views, mesh-major, each view's n_l entries contiguous). Blocks
    come out in the order (level, view), the order of `GeometricEmbedding.many`'s blocks."""

    @staticmethod
    def forward(ctx, plan, *tensors):
        roles, levels, diffs, pairs = plan
        L = len(levels)
        grad_meshes = [
            m
            for m, (g, _) in enumerate(roles)
            if any(ctx.needs_input_grad[1 + g * L + l] for l in range(L))
        ]
        rows_all = tuple(pairs) + extra_pairs(diffs, pairs, grad_meshes)
        out, s_all, n2_all = [], [], []
        for l, (V, n) in enumerate(levels):
            ys, inv, ss, n2 = [], [], [], []
            # every block's norm, one reduction per response tensor: (M_g, V)
            norms = [
                torch.linalg.vector_norm(tensors[g * L + l].reshape(-1, n), dim=1).view(-1, V)
                for g in range(len(tensors) // L)
            ]
            for g, r in roles:
                y = tensors[g * L + l].reshape(-1, V * n)[r]
                norm = norms[g][r]
                s = norm.clamp_min(1e-8)
                ys.append(y)
                inv.append(1.0 / s)
                ss.append(s)
                n2.append((norm / s).square())  # |e_m|^2: 1, or less for a blank block
            out.append(_rows_kernel(ys, inv, n, diffs, rows_all))
            s_all.append(torch.stack(ss))
            n2_all.append(torch.stack(n2))
        rows = torch.cat(out, 1)
        ctx.plan, ctx.rows_all, ctx.grad_meshes = plan, rows_all, grad_meshes
        ctx.save_for_backward(rows, torch.cat(s_all, 1), torch.cat(n2_all, 1), *tensors)
        return rows[: len(pairs)].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable  # (the kernels have no derivative of their own)
    def backward(ctx, g):
        from drlab.framework.render.torch_bridge import new_scope

        roles, levels, diffs, pairs = ctx.plan
        rows, s, n2, *tensors = ctx.saved_tensors
        L = len(levels)
        coefs = _coefficients(g.double(), rows.double(), s.double(), n2.double(), ctx, diffs, pairs)
        # per response tensor (group gi, level l): its rows' meshes that need a gradient
        targets: dict = {}
        for m in coefs:
            gi, r = roles[m]
            targets.setdefault(gi, {}).setdefault(r, []).append(m)
        grads: list = [None] * len(tensors)
        for gi, rows_m in targets.items():
            off = 0
            for l, (V, n) in enumerate(levels):
                t = tensors[gi * L + l]
                ys = [tensors[g2 * L + l].reshape(-1, V * n)[r2] for g2, r2 in roles]
                c = {
                    m: {k: v[0, off : off + V].float() for k, v in coefs[m].items()}
                    for ms in rows_m.values()
                    for m in ms
                }
                grads[gi * L + l] = _grad_kernel(ys, rows_m, c, n, t.shape[0] // V).view(t.shape)
                off += V
        new_scope()
        return (None, *grads)


def _coefficients(g, rows, s, n2, ctx, diffs, pairs) -> Dict[int, Dict[int, torch.Tensor]]:
    """Per differentiable mesh m: {n: (1, n_blocks) float64} the kernel's coefficients of y_n
    (see the module doc), from the rows' gradient g (P, n_blocks) and the forward's rows, block
    norms s (5, n_blocks) and |e|^2 n2 (5, n_blocks)."""
    index = {tuple(sorted(p)): i for i, p in enumerate(ctx.rows_all)}

    def row(i, j):
        return rows[index[tuple(sorted((i, j)))]]

    W = difference_coefficients(g, pairs)

    def e_dot_d(m, q):
        """e_m . D_q per block."""
        u, v = diffs[q]
        if m == u:
            return (n2[u] - n2[v] + row(q, q)) / 2.0
        if m == v:
            return -(n2[v] - n2[u] + row(q, q)) / 2.0
        k, sign, w = _link(diffs, m, q)
        return sign * row(k, q) + e_dot_d(w, q)

    out = {}
    for m in ctx.grad_meshes:
        A: dict = {}  # dL/de_m = sum_q A[q] D_q
        for (k, q), w in W.items():
            sg = _incidence(diffs, m, k)
            if sg:
                A[q] = A[q] + sg * w if q in A else sg * w
        B: dict = {}  # dL/de_m = sum_n B[n] e_n
        eH = torch.zeros_like(s[0])
        for q, a in A.items():
            for n_ in diffs[q]:
                sg = _incidence(diffs, n_, q)
                B[n_] = B[n_] + sg * a if n_ in B else sg * a
            eH = eH + a * e_dot_d(m, q)
        C = {n_: b / (s[m] * s[n_]) for n_, b in B.items() if n_ != m}
        C[m] = ((B[m] if m in B else 0.0) - eH) / s[m].square()
        out[m] = {k: v[None] for k, v in C.items()}
    return out
