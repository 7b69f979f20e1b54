"""Surface deformation networks D_S / D_T of LeGO (seed section B.1).

A SIREN MLP maps a point x of the template surface to x + d(x); every SIREN weight tensor is
predicted by a hypernetwork from the code z = [z_s; z_e] (identity, expression):

    D(x; z_s, z_e) = x + SIREN_{theta(z)}(x),    theta_l(z) = theta_l0 + g * A_l f(z) + a_l,

with f(z) = [relu(H c); c], c = [enc_s(z_s); enc_e(z_e); z_s; z_e] (two small ReLU encoders, as
the reference's shape / expression encoders, a ReLU hidden layer H, and the raw codes), one
linear head (A_l, a_l) per SIREN tensor (weight and bias of layer l; the width x width tensor's
head is factorised, W += U diag(g A f + a) V^T with rank `rank`), and a fixed gain
g = 1 / n_feat on the code features. The gain is a parametrisation choice, not a loss weight:
Adam moves every parameter by about lr per step whatever its fan-in, so without it one Adam step
on a head (n_feat inputs) changes a SIREN weight n_feat times more than one on the SIREN itself.

Deviation from the reference (measured, docs/lego.md): the output layer sees, besides the last
hidden SIREN features phi(x), a fixed Gaussian RBF encoding of the template point,
rbf_k(x) = exp(-|x - c_k|^2 / (2 sigma^2)) over `rbf_centres` template vertices (farthest-point
sampling). A CPU-sized SIREN's features are global plane-wave mixtures: the best least-squares
fit of a sculpted style (a horn, a removed nose) in their span has a mean vertex error larger
than the style itself, and the face model's lip and eye fields are fitted to 0.002. The RBF skip
gives the network local basis functions (D_S closed-form error 0.0007, neutral 0.0003).
`DeformConfig(width=256, hidden_layers=3, omega0=30, rbf_centres=0)` is the reference layout.

D_S (`pretrain_source`) is trained self-supervised on the face model for a FIXED number of Adam
steps: random codes (beta, psi), targets at template vertices AND at random barycentric surface
points (the face model is linear per triangle, so a surface point's target is the same
barycentric blend of the deformed triangle), MSE. It starts from a closed-form initialisation of
the output layer (`least_squares_init`: with the hidden heads at zero the features do not depend
on the code, so an output layer linear in the raw code is a linear least-squares problem); Adam
then trains every parameter but the head biases (SIREN base tensors, every head's A_l, the
encoders), so the hidden layers become code-dependent. The trained D_S is cached under
`cache_dir()` keyed by a hash of both configs, the face model and `CACHE_VERSION`
(`load_or_pretrain_source`); nothing depends on wall-clock time: one config, one network.

D_T (runs/lego/experiment.py) is a copy of D_S whose hypernetwork is fine-tuned with the LeGO
losses (`hyper_parameters`: encoders, hidden layer, heads with their biases a_l, as the
reference fine-tunes its hypernetwork MLPs with their biases; or the documented subset
`output_head_parameters`). The head biases a_l are 0 in D_S (there the SIREN base is the
code-independent part) and are the path along which a style shared by all codes enters D_T;
the A_l (through f(z)) make it code-dependent. Without them a one-exemplar fine-tune reaches
other codes only through sum_k sign(f_k(z_ex)) f_k(z) and gives other identities the style
with random signs (measured: held-out error above the unstylised source).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

import torch
from torch import nn

from drlab.framework import numerics

CACHE_VERSION = 5  # bump when training code changes what a config produces
RBF_SPARSE_EPS = 1e-8  # RBF entries below this are dropped from the template's sparse encoding


@dataclass
class DeformConfig:
    """Architecture of D_S / D_T (reference: width 256, hidden_layers 3, omega0 30)."""

    width: int = 256  # SIREN width
    hidden_layers: int = 1  # SIREN hidden (width x width) layers
    omega0: float = 6.0  # SIREN frequency (the reference uses 30; 6 suits this face model)
    first_bound: float = 1.0  # first SIREN layer weights ~ U(-b, b) (SIREN: 1/3; see docs)
    rank: int = 32  # rank of the head of each width x width tensor (factorised: R f -> W)
    rbf_centres: int = -1  # RBF centres fed to the output layer (0: none; -1: every vertex)
    rbf_sigma: float = 0.02  # their width (normalised units; the built-in face's median edge 0.037)
    shape_code: int = 32  # identity encoder output width
    expr_code: int = 16  # expression encoder output width
    hyper_hidden: int = 64  # hypernetwork hidden width


@dataclass
class PretrainConfig:
    """D_S training: a fixed number of Adam steps (no wall-clock budget)."""

    steps: int = 1500  # Adam steps
    batch: int = 8  # codes per step
    points: int = 1024  # vertices per code and step, plus as many barycentric surface samples
    lr: float = 1e-4  # Adam learning rate at step 0
    lr_end: float = 1e-5  # ... decayed geometrically to this at the last step
    shape_scale: float = 1.2  # beta ~ N(0, shape_scale^2)
    expr_scale: float = 0.8  # psi ~ N(0, expr_scale^2)
    ls_samples: int = 12000  # surface samples of the closed-form last-layer initialisation
    seed: int = 0


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o), nn.ReLU())


class HyperSiren(nn.Module):
    """x (P,3) or (B,P,3) + codes z_s (B,K_s), z_e (B,K_e) -> deformed points (B,P,3)."""

    def __init__(
        self,
        n_shape: int,
        n_expr: int,
        cfg: Optional[DeformConfig] = None,
        centres: Optional[torch.Tensor] = None,
    ):
        super().__init__()
        self.cfg = cfg = cfg or DeformConfig()
        # (f(z_ex) (1, n_feat), W_0): set by `anchor_output_head` while D_T trains; not state
        self.anchor: Optional[tuple] = None
        # (delta (K, 3) parameter, RbfInverse: R^-1 (K, K) on call): set by `add_vertex_bias`
        # while D_T trains
        self.vertex_bias: Optional[tuple] = None
        self.n_shape, self.n_expr = int(n_shape), int(n_expr)
        if centres is None:  # placeholder of cfg.rbf_centres rows: filled by load_state_dict
            if cfg.rbf_centres < 0:
                raise ValueError("HyperSiren: rbf_centres=-1 (every vertex) needs the centres")
            centres = torch.zeros(int(cfg.rbf_centres), 3)
        if centres.dim() != 2 or centres.shape[1] != 3 or (cfg.rbf_centres and not len(centres)):
            raise ValueError(f"HyperSiren: centres must be (K, 3), got {tuple(centres.shape)}")
        K = len(centres) if cfg.rbf_centres else 0
        self.register_buffer("centres", centres.detach().clone().float())
        self.enc_s = _mlp(n_shape, max(cfg.shape_code, 8), cfg.shape_code)
        self.enc_e = _mlp(n_expr, max(cfg.expr_code, 8), cfg.expr_code)
        feat_in = cfg.shape_code + cfg.expr_code + n_shape + n_expr
        self.hyper = nn.Sequential(nn.Linear(feat_in, cfg.hyper_hidden), nn.ReLU())
        self.n_feat = cfg.hyper_hidden + feat_in
        self.raw_offset = cfg.hyper_hidden + cfg.shape_code + cfg.expr_code  # raw z in f(z)
        self.gain = 1.0 / self.n_feat
        dims = [3] + [cfg.width] * (cfg.hidden_layers + 1) + [3]
        self.shapes = [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
        self.shapes[-1] = (3, cfg.width + K)  # the output layer also sees rbf(x)
        self.base_w = nn.ParameterList()
        self.base_b = nn.ParameterList()
        self.heads = nn.ModuleList()  # f(z) -> [weights or rank coefficients; biases]
        self.head_u = nn.ParameterList()  # factorised heads: W += U diag(coeff) V^T
        self.head_v = nn.ParameterList()
        self.factorised = []
        for li, (o, i) in enumerate(self.shapes):
            last = li == len(self.shapes) - 1
            bound = cfg.first_bound if li == 0 else math.sqrt(6.0 / i) / cfg.omega0
            w = torch.empty(o, i).uniform_(-bound, bound)
            b = torch.empty(o).uniform_(-1.0 / math.sqrt(i), 1.0 / math.sqrt(i))
            if last:  # an untrained network is the identity map
                w.zero_()
                b.zero_()
            fact = 0 < cfg.rank < min(o, i) and not last and li > 0
            self.factorised.append(fact)
            n_w = cfg.rank if fact else o * i
            head = nn.Linear(self.n_feat, n_w + o)
            with torch.no_grad():
                head.weight.zero_()  # the code enters through training (and the last layer's LS)
                head.bias.zero_()
            if fact:
                self.head_u.append(nn.Parameter(torch.randn(o, cfg.rank) * bound))
                self.head_v.append(nn.Parameter(torch.randn(i, cfg.rank) / math.sqrt(i)))
            self.base_w.append(nn.Parameter(w))
            self.base_b.append(nn.Parameter(b))
            self.heads.append(head)

    def features(self, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        """f(z) (B, n_feat)."""
        c = torch.cat([self.enc_s(z_s), self.enc_e(z_e), z_s, z_e], -1)
        return torch.cat([self.hyper(c), c], -1)

    def siren_weights(self, z_s: torch.Tensor, z_e: torch.Tensor, only=None):
        """[(W (B,o,i), b (B,o))] per SIREN layer.

        only: the layer indices wanted (None: all); the others are None. Each layer's weights
        are computed on their own, so asking for fewer changes no bit of those returned (the
        output head alone is an (B, n_feat) x (n_feat, 3 (width + K + 1)) product, 8 MB of
        weights at K = 4,058: not generated where only the hidden features are needed)."""
        f = self.features(z_s, z_e)
        out, k = [], 0
        for li, ((o, i), bw, bb, head) in enumerate(
            zip(self.shapes, self.base_w, self.base_b, self.heads)
        ):
            if only is not None and li not in only:
                k += int(self.factorised[li])
                out.append(None)
                continue
            h = torch.nn.functional.linear(f, head.weight) * self.gain + head.bias
            if li == len(self.shapes) - 1 and self.anchor is not None:
                f_ex, w0 = self.anchor  # the head's change acts on f(z) - f(z_ex) only
                h = h - torch.nn.functional.linear(f_ex, head.weight - w0) * self.gain
            if self.factorised[li]:
                r = self.cfg.rank
                u, v = self.head_u[k], self.head_v[k]
                k += 1
                w = bw + torch.einsum("or,br,ir->boi", u, h[:, :r], v)
                out.append((w, bb + h[:, r:]))
            else:
                out.append((bw + h[:, : o * i].reshape(-1, o, i), bb + h[:, o * i :]))
        return out

    def _hidden(self, x: torch.Tensor, layers: list, B: int) -> torch.Tensor:
        """The last hidden SIREN features (B, P, width) at x for the layers' weights."""
        h = x.expand(B, -1, -1) if x.dim() == 2 else x
        if not torch.is_grad_enabled() and h.device.type == "cpu":
            return _hidden_by_convolution(h, layers[:-1], self.cfg.omega0)
        for w, b in layers[:-1]:
            h = torch.sin(self.cfg.omega0 * torch.baddbmm(b[:, None, :], h, w.transpose(1, 2)))
        return h

    def hidden_features(
        self, x: torch.Tensor, z_s: torch.Tensor, z_e: torch.Tensor, reuse_first: bool = False
    ):
        """The last hidden SIREN features (B, P, width) at x (P,3) or (B,P,3) for codes (B,K):
        what the output layer reads (`displacement(..., hidden=...)` takes them).

        reuse_first: row 0 is a code that comes back at every call (D_T's exemplar code in a
        LeGO step): without a gradient, on the CPU and for a template x (P, 3), its features
        are kept on the network and reused while that code, x and the hidden layers'
        parameters stay the same (`_hidden_memo`). The features are those of a fresh call bit
        for bit: every code's layers are convolved on their own (`_hidden_by_convolution`),
        and the per-code weights are still generated for all B rows together, as without it
        (MKL's GEMM gives other last bits for another row count)."""
        z_s, z_e = (z[None] if z.dim() == 1 else z for z in (z_s, z_e))
        layers = self.siren_weights(z_s, z_e, only=range(len(self.shapes) - 1))
        B = z_s.shape[0]
        if not reuse_first or torch.is_grad_enabled() or x.dim() != 2 or x.device.type != "cpu":
            return self._hidden(x, layers, B)
        key = (
            x,
            x._version,
            tuple(p._version for p in self._hidden_parameters()),
        )
        memo = getattr(self, "_hidden_memo", None)
        hit = (
            memo is not None
            and memo[0][0] is key[0]
            and memo[0][1:] == key[1:]
            and torch.equal(memo[1], z_s[0])
            and torch.equal(memo[2], z_e[0])
        )
        h = x.expand(B, -1, -1)
        out = torch.empty(B, x.shape[0], self.cfg.width, dtype=x.dtype)
        if hit:
            out[0] = memo[3]
        _hidden_by_convolution(h, layers[:-1], self.cfg.omega0, out=out, first=1 if hit else 0)
        if not hit:
            self._hidden_memo = (key, z_s[0].clone(), z_e[0].clone(), out[0].clone())
        return out

    def _hidden_parameters(self) -> list:
        """Every parameter the hidden SIREN features depend on (all but the output layer's)."""
        last = len(self.shapes) - 1
        prefixes = (f"heads.{last}.", f"base_w.{last}", f"base_b.{last}")
        return [p for n, p in self.named_parameters() if not n.startswith(prefixes)]

    def displacement(
        self,
        x: torch.Tensor,
        z_s: torch.Tensor,
        z_e: torch.Tensor,
        hidden: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """d(x; z) (B,P,3) for x (P,3) or (B,P,3) and codes (B,K) or (K,).

        hidden: the last hidden features (B, P, width) at these points and codes, when already
        computed by a network with the same hidden layers (`same_hidden_layers`: D_S and a D_T
        that fine-tunes only its output head); None computes them."""
        if z_s.dim() == 1:
            z_s = z_s[None]
        if z_e.dim() == 1:
            z_e = z_e[None]
        B = z_s.shape[0]
        last = len(self.shapes) - 1
        # given the hidden features, only the output layer's weights are read
        layers = self.siren_weights(z_s, z_e, only=None if hidden is None else (last,))
        h = self._hidden(x, layers, B) if hidden is None else hidden
        w, b = layers[last]
        width = h.shape[-1]
        if h.requires_grad or not torch.is_grad_enabled():
            out = torch.baddbmm(b[:, None, :], h, w[:, :, :width].transpose(1, 2))
        else:  # frozen features (a LeGO D_T step): the same product, a faster weight gradient
            out = _FrozenFeatureLayer.apply(h, w[:, :, :width], b)
        if self.cfg.rbf_centres:
            # the output layer sees [h; rbf(x)]: its RBF part as a product of its own instead of
            # a concatenated (B, P, width + K) input, which would be copied (and differentiated)
            # at every call although rbf(x) is a constant of the template
            r = self.rbf(x)
            w_r = w[:, :, width:]  # (B, 3, K)
            shared = None
            if self.vertex_bias is not None:  # the shared RBF bias in vertex space: R^-1 delta
                delta, r_inv = self.vertex_bias
                if x.shape == self.centres.shape and torch.equal(x, self.centres):
                    # at the centres themselves R R^-1 delta = delta: no (K, K) product (a
                    # 66 MB read each way at K = 4,058), and exact where the sparse R is not
                    shared = delta
                else:
                    w_r = w_r + (r_inv() @ delta).T[None]
            if r.dim() == 2:  # one template for every code: one (P, K) x (K, 3B) product
                o = w_r.shape[1]
                sp = self._rbf_sparse(r)
                wk = w_r.reshape(B * o, -1).T  # (K, 3B)
                rw = _SparseConstMM.apply(sp[0], sp[1], wk) if sp is not None else r @ wk
                rw = rw.reshape(r.shape[0], B, o).transpose(0, 1)
            else:
                rw = torch.bmm(r, w_r.transpose(1, 2))
            out = out + rw
            if shared is not None:
                out = out + shared
        return out

    def rbf(self, x: torch.Tensor) -> torch.Tensor:
        """Gaussian RBF encoding exp(-|x - c_k|^2 / (2 sigma^2)) of points x (..., P, 3) ->
        (..., P, K) (K = 0: an empty tensor)."""
        if not self.centres.shape[0]:
            return x[..., :0]
        memo = getattr(self, "_rbf_memo", None)  # the template is encoded at every step
        key = (x._version, self.centres._version)
        if memo is not None and memo[0] is x and memo[1] == key and memo[2] is self.centres:
            return memo[3]
        d2 = (x.unsqueeze(-2) - self.centres).square().sum(-1)  # (..., P, K)
        r = torch.exp(-0.5 * d2 / self.cfg.rbf_sigma**2)
        if not x.requires_grad:
            self._rbf_memo = (x, key, self.centres, r)
        return r

    def __getstate__(self):
        # the memoised template encodings are caches: copies and pickles rebuild them (and a
        # sparse CSR tensor cannot be deep-copied)
        state = super().__getstate__()
        memos = ("_rbf_memo", "_rbf_sparse_memo", "_hidden_memo")
        return {k: v for k, v in state.items() if k not in memos}

    def _rbf_sparse(self, r: torch.Tensor):
        """(R, R^T) as CSR matrices for the memoised template encoding r (P, K), or None.

        The Gaussians are local (sigma 0.02 against a face ~1 unit wide): at every vertex about 50
        of the 4,058 entries exceed RBF_SPARSE_EPS, so the product with the output layer's RBF
        weights costs by those (measured: 7 ms instead of 25 ms forward + backward per call).
        Dropped entries are < RBF_SPARSE_EPS each, below float32 resolution of the kept sum.
        """
        memo = getattr(self, "_rbf_memo", None)
        if memo is None or memo[3] is not r or r.requires_grad:
            return None
        cached = getattr(self, "_rbf_sparse_memo", None)
        if cached is not None and cached[0] is r:
            return cached[1]
        keep = torch.where(r > RBF_SPARSE_EPS, r, torch.zeros((), dtype=r.dtype))
        with warnings.catch_warnings():  # "sparse CSR support is in beta": R @ W is all we use
            warnings.simplefilter("ignore", UserWarning)
            pair = (keep.to_sparse_csr(), keep.T.contiguous().to_sparse_csr())
        self._rbf_sparse_memo = (r, pair)
        return pair

    def forward(
        self,
        x: torch.Tensor,
        z_s: torch.Tensor,
        z_e: torch.Tensor,
        hidden: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        d = self.displacement(x, z_s, z_e, hidden)
        return (x.expand(d.shape[0], -1, -1) if x.dim() == 2 else x) + d

    def base_features(self, x: torch.Tensor) -> torch.Tensor:
        """[phi(x); rbf(x); 1] (P, width+K+1): what the output layer sees, with the base
        (code-free) tensors only (the closed-form start's and the `modulation` baseline's basis)."""
        h = x
        for li in range(len(self.shapes) - 1):
            h = torch.sin(self.cfg.omega0 * (h @ self.base_w[li].T + self.base_b[li]))
        return torch.cat([h, self.rbf(x), torch.ones(*h.shape[:-1], 1, dtype=h.dtype)], -1)


@torch.no_grad()
def _hidden_by_convolution(
    h: torch.Tensor,
    layers: list,
    omega0: float,
    out: Optional[torch.Tensor] = None,
    first: int = 0,
) -> torch.Tensor:
    """sin(omega0 (h W_l^T + b_l)) through the layers [(W (B, o, i), b (B, o))] for points
    h (B, P, i), each code's layer as a 1x1 convolution over the P points: (B, P, o).

    out: a (B, P, o) tensor the last layer writes into (returned); first: codes before it are
    skipped (their rows of `out` are left as they are: `HyperSiren.hidden_features` fills a
    memoised row there).

    Why: drlab pins MKL to its reproducible COMPATIBLE branch (`framework.numerics`), whose SSE2
    GEMM runs the width x width layer at ~40 GFLOP/s on 2 cores; oneDNN's AVX2 convolution
    (pinned too, the same kernels on every AVX2 machine) computes the same product 4x faster
    (measured: one code's 4,058 points x 256 x 256 layer with its sin, 4.3 ms against 16 ms for
    the GEMM alone). No-grad only (D_T's frozen features, D_S's forward passes): with a gradient
    the batched matmul stays, so D_S's training, and with it its cache, is unchanged. The sums
    run in another order, so the features differ from the matmul's by float rounding (~1e-6
    relative)."""
    cur = h
    for li, (w, b) in enumerate(layers):
        B, P, i = cur.shape
        o = w.shape[1]
        last = li == len(layers) - 1
        nxt = out if last and out is not None else torch.empty(B, P, o, dtype=cur.dtype)
        for k in range(first, B):  # one convolution per code (grouped: 10x slower in oneDNN)
            # (P, i) row-major is the channels-last memory of a (1, i, P, 1) image, and these
            # strides say so: oneDNN reads it without a copy and writes channels-last too, so
            # the (P, o) result is a contiguous view (strided, the sin below was 10x slower)
            img = cur[k].reshape(1, P, 1, i).permute(0, 3, 1, 2)
            y = torch.nn.functional.conv2d(img, w[k].reshape(o, i, 1, 1), b[k])
            y = y.permute(0, 2, 3, 1).reshape(P, o)
            torch.sin(y.mul_(omega0), out=nxt[k])
        cur = nxt
    return cur


def same_hidden_layers(a: HyperSiren, b: HyperSiren) -> bool:
    """Whether a and b compute the same hidden SIREN features for every code and point, with
    no gradient flowing into them in a: every parameter before the output layer (encoders,
    hypernetwork, the hidden layers' heads, factors and base tensors) frozen in a and equal to
    b's. True for D_S and a D_T fine-tuning output_head or output_weights."""
    if a.shapes != b.shapes or a.cfg != b.cfg:
        return False
    last = len(a.shapes) - 1
    ours, theirs = dict(a.named_parameters()), dict(b.named_parameters())
    for name, p in ours.items():
        if name.startswith((f"heads.{last}.", f"base_w.{last}", f"base_b.{last}")):
            continue  # the output layer's
        if p.requires_grad or name not in theirs or not torch.equal(p, theirs[name]):
            return False
    return True


class _FrozenFeatureLayer(torch.autograd.Function):
    """b + h W^T for constant features h (B, P, i) and per-code weights W (B, o, i), bias
    b (B, o) -> (B, P, o): torch's own product forward; backward dL/dW = g^T h as a
    (B, o, P) x (B, P, i) product, where autograd forms (h^T g)^T, a (B, i, P) x (B, P, o) one
    that MKL's reproducible branch runs 8x slower for o = 3 (7.1 against 0.84 ms at
    B = 4, P = 4,058, i = 256; the same values)."""

    @staticmethod
    def forward(ctx, h, w, b):
        ctx.save_for_backward(h)
        return torch.baddbmm(b[:, None, :], h, w.transpose(1, 2))

    @staticmethod
    def backward(ctx, g):
        (h,) = ctx.saved_tensors
        gw = torch.bmm(g.transpose(1, 2).contiguous(), h) if ctx.needs_input_grad[1] else None
        gb = g.sum(1) if ctx.needs_input_grad[2] else None
        return None, gw, gb


class _SparseConstMM(torch.autograd.Function):
    """R @ W for a constant sparse R (P, K) given with its transpose, differentiable in W (K, M)."""

    @staticmethod
    def forward(ctx, r, rt, w):
        ctx.rt = rt
        return r @ w

    @staticmethod
    def backward(ctx, g):
        return None, None, ctx.rt @ g.contiguous()


def rbf_centres(template: torch.Tensor, k: int) -> torch.Tensor:
    """k template vertices by farthest-point sampling from vertex 0 (deterministic), (k, 3);
    k < 0 or k >= the vertex count: every vertex, in template order."""
    P = template.detach().double()
    if k == 0:
        return torch.zeros(0, 3)
    if k < 0 or k >= len(P):
        return P.float().clone()
    idx = [0]
    d = (P - P[0]).norm(dim=-1)
    for _ in range(min(k, len(P)) - 1):  # k sequential picks, each vectorised over vertices
        i = int(d.argmax())
        idx.append(i)
        d = torch.minimum(d, (P - P[i]).norm(dim=-1))
    return P[idx].float()


def make_network(fm, cfg: Optional[DeformConfig] = None) -> "HyperSiren":
    """An untrained HyperSiren for face model `fm` (RBF centres from its template)."""
    cfg = cfg or DeformConfig()
    return HyperSiren(fm.n_shape, fm.n_expr, cfg, rbf_centres(fm.template, cfg.rbf_centres))


def hyper_parameters(net: HyperSiren) -> list:
    """The whole hypernetwork (encoders, hidden layer, every head with its bias): what the
    reference fine-tunes. The SIREN base tensors theta_l0 are not included."""
    return [p for name, p in net.named_parameters() if not name.startswith("base_")]


def output_head_parameters(net: HyperSiren) -> list:
    """The hypernetwork head of the output layer (A_L, a_L): the SIREN's output weights become
    W_L(z) = W_L0 + g A_L f(z) + a_L, code-dependent through A_L; the features (first and hidden
    layers) stay D_S's, so every code keeps the identity D_S gave it."""
    head = net.heads[len(net.shapes) - 1]
    return [head.weight, head.bias]


def output_weight_parameters(net: HyperSiren) -> list:
    """Only A_L, the code-dependent weights of the output layer's head: the change
    W_L(z) - W_L0 = g A_L f(z) is linear in the code features f(z), with no code-independent
    part."""
    return [net.heads[len(net.shapes) - 1].weight]


FINETUNE_SUBSETS = {
    "hyper": hyper_parameters,
    "output_head": output_head_parameters,
    "output_weights": output_weight_parameters,
}


def fine_tune_copy(ds: HyperSiren, subset: str = "hyper") -> HyperSiren:
    """D_T initialised as a copy of D_S with only `subset` (FINETUNE_SUBSETS) trainable; D_S
    stays frozen."""
    dt = copy.deepcopy(ds)
    for p in dt.parameters():
        p.requires_grad_(False)
    for p in FINETUNE_SUBSETS[subset](dt):
        p.requires_grad_(True)
    return dt


@torch.no_grad()
def anchor_output_head(dt: HyperSiren, z_s: torch.Tensor, z_e: torch.Tensor) -> HyperSiren:
    """Make the change of D_T's output-layer head weights act on f(z) - f(z_ex) (z_ex = (z_s,
    z_e), one code): W_L(z) = W_L^S(z) + g (A - A_0)(f(z) - f(z_ex)) + (a - a_0). At the
    exemplar's code only the shared bias a moves the output, so L_vert (the one exemplar)
    cannot put its fit into the code-dependent weights A, which then learn only from the
    sampled-code terms. Needs frozen features (finetune output_head / output_weights). In place;
    `bake_anchor` folds it into the bias for saving."""
    head = dt.heads[len(dt.shapes) - 1]
    f_ex = dt.features(z_s.reshape(1, -1), z_e.reshape(1, -1)).detach().clone()
    dt.anchor = (f_ex, head.weight.detach().clone())
    return dt


@torch.no_grad()
def bake_anchor(dt: HyperSiren) -> HyperSiren:
    """Fold `anchor_output_head`'s shift into the head's bias (same outputs for every code) and
    drop the anchor: a plain HyperSiren whose state_dict loads anywhere. In place."""
    if dt.anchor is None:
        return dt
    f_ex, w0 = dt.anchor
    head = dt.heads[len(dt.shapes) - 1]
    head.bias -= (torch.nn.functional.linear(f_ex, head.weight - w0) * dt.gain)[0]
    dt.anchor = None
    return dt


def _rbf_gram(net: HyperSiren) -> torch.Tensor:
    """R = rbf(centres) (K, K) in float64: the RBF encoding of the centres themselves."""
    return _gram_of(net.centres, net.cfg.rbf_sigma)


def _gram_of(centres: torch.Tensor, sigma: float) -> torch.Tensor:
    """exp(-|c_i - c_j|^2 / (2 sigma^2)) (K, K) float64 of centres (K, 3), sigma in their units."""
    c = centres.double()
    return torch.exp(-0.5 * (c[:, None] - c[None]).square().sum(-1) / sigma**2)


class RbfInverse:
    """R^-1 (K, K) float32 of the RBF Gram matrix of fixed centres, computed at the first call
    and kept. Why lazy: with the centres at the template's vertices (rbf_centres=-1, the
    default) a D_T step evaluates D_T at the centres only, where R R^-1 delta = delta needs no
    inverse, and inverting the built-in face's 4,058 x 4,058 R takes ~10 s of 2 cores: that was
    paid at the start of every LeGO run and read by none of its steps. Points elsewhere (other
    centres, `project_exemplar` with fewer centres) call it."""

    def __init__(self, centres: torch.Tensor, sigma: float):
        self._centres, self._sigma = centres.detach().clone(), float(sigma)
        self._inv: Optional[torch.Tensor] = None

    def __call__(self) -> torch.Tensor:
        if self._inv is None:
            self._inv = torch.linalg.inv(_gram_of(self._centres, self._sigma)).float()
        return self._inv


def add_vertex_bias(dt: HyperSiren) -> torch.nn.Parameter:
    """Give D_T a shared displacement delta (K, 3) at its K RBF centres (with `rbf_centres=-1`
    the template's vertices), a trainable parameter starting at 0, and return it.

    It is the code-independent RBF part of the output head's bias written in vertex space:
    the output layer's RBF weights get R^-1 delta added (R = rbf(centres), K x K, symmetric
    positive definite), so D_T moves each centre by exactly delta (every template vertex with
    rbf_centres=-1; evaluated at the centres themselves, `displacement` adds delta directly).
    Same function class as the bias a_L's RBF coefficients, which are frozen
    meanwhile (their gradient is masked): only the parametrisation changes. Why: in
    coefficient space the exemplar's vertex loss is a least-squares problem with R's
    conditioning (~700 on the built-in face), which Adam's diagonal scaling does not fix (150
    steps left the exemplar fitted to 0.0001-0.0002, docs/lego.md); in vertex space it is
    diagonal. `bake_vertex_bias` folds delta back into
    the bias (same outputs for every code and point)."""
    K = dt.centres.shape[0]
    if not dt.cfg.rbf_centres or not K:
        raise ValueError("add_vertex_bias needs RBF centres (rbf_centres=-1: every vertex)")
    delta = torch.nn.Parameter(torch.zeros(K, 3))
    dt.vertex_bias = (delta, RbfInverse(dt.centres, dt.cfg.rbf_sigma))
    head = dt.heads[len(dt.shapes) - 1]
    width = dt.shapes[-1][1] - K
    mask = torch.ones_like(head.bias)
    mask[: 3 * (width + K)].view(3, width + K)[:, width:] = 0.0
    dt._vertex_bias_hook = head.bias.register_hook(lambda g: g * mask)
    return delta


@torch.no_grad()
def bake_vertex_bias(dt: HyperSiren) -> HyperSiren:
    """Fold `add_vertex_bias`'s delta into the output head's bias (R^-1 delta added to its RBF
    coefficients) and drop it: a plain HyperSiren. In place."""
    if dt.vertex_bias is None:
        return dt
    delta, _ = dt.vertex_bias
    head = dt.heads[len(dt.shapes) - 1]
    K = dt.centres.shape[0]
    width = dt.shapes[-1][1] - K
    # solved in float64: D_T trained with delta added exactly at the centres (`displacement`),
    # and R's conditioning (~700) would turn float32 rounding of R^-1 into ~1e-7 of vertex error
    coef = torch.linalg.solve(_rbf_gram(dt), delta.double()).float()
    head.bias[: 3 * (width + K)].view(3, width + K)[:, width:] += coef.T
    dt.vertex_bias = None
    dt._vertex_bias_hook.remove()
    del dt._vertex_bias_hook
    return dt


def interpolate_state(a: dict, b: dict, alpha: float) -> dict:
    """Blend two state dicts of the same network: (1 - alpha) a + alpha b."""
    return {k: (1 - alpha) * a[k] + alpha * b[k] for k in a}


def parameter_digest(net: nn.Module) -> str:
    """sha1 of every parameter's bytes (name order): equal digests = identical networks."""
    h = hashlib.sha1()
    for name, p in net.state_dict().items():
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# Surface samples and D_S pretraining
# ----------------------------------------------------------------------------------------------


def barycentric_samples(
    faces: torch.Tensor,
    n: int,
    generator: Optional[torch.Generator] = None,
    areas: Optional[torch.Tensor] = None,
):
    """n random surface points as (face index (n,), barycentric weights (n,3)); faces chosen
    uniformly or with probability proportional to `areas`."""
    F = faces.shape[0]
    if areas is None:
        fi = torch.randint(0, F, (n,), generator=generator)
    else:
        fi = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=generator)
    u = torch.rand(n, 2, generator=generator)
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    lam = torch.stack([1 - u[:, 0] - u[:, 1], u[:, 0], u[:, 1]], 1)
    return fi, lam


def blend(
    vertices: torch.Tensor, faces: torch.Tensor, fi: torch.Tensor, lam: torch.Tensor
) -> torch.Tensor:
    """Points sum_k lam_k V[f_k] for vertices (..., N, 3) -> (..., n, 3)."""
    tri = vertices[..., faces[fi], :]  # (..., n, 3, 3)
    return (tri * lam[..., None]).sum(-2)


def cache_dir() -> Path:
    """`DRLAB_CACHE_DIR` or ~/.cache/drlab."""
    d = os.environ.get("DRLAB_CACHE_DIR")
    return Path(d) if d else Path.home() / ".cache" / "drlab"


def face_model_digest(fm) -> str:
    """sha1 of the face model's arrays (template, blendshapes, faces)."""
    h = hashlib.sha1()
    for t in (fm.template, fm.shapedirs, fm.exprdirs):
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(fm.faces.cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_key(fm, dcfg: DeformConfig, pcfg: PretrainConfig) -> str:
    blob = json.dumps(
        {
            "net": asdict(dcfg),
            "pre": asdict(pcfg),
            "fm": face_model_digest(fm),
            "v": CACHE_VERSION,
            "numerics": numerics.signature(),  # trained on torch's pinned CPU path and threads
        },
        sort_keys=True,
    )
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


@torch.no_grad()
def least_squares_init(
    net: HyperSiren, fm, n_samples: int = 12000, seed: int = 0, driver: str = "gelsd"
) -> float:
    """Closed-form initialisation of D_S's last SIREN layer.

    With the hidden heads at zero the SIREN features phi(x) do not depend on the code, so a last
    layer whose weights are linear in the raw code [z_s; z_e] (the raw-code columns of its head)
    makes D exactly x + (sum_k z_k A_k) phi(x). Every A_k is the least-squares fit of the face
    model's k-th displacement field over the template vertices AND `n_samples` barycentric
    surface samples. driver: gelsd (LAPACK's SVD least squares, `torch.linalg.lstsq`; D_S's
    pretraining: its cached networks and documented numbers come from it) or qr (Householder
    QR and a triangular solve, ~2x faster, for a system of full column rank: the bench's stand-in
    D_S; the same residual on the built-in face). Both give the same bits on every run; LAPACK's
    gelsy (pivoted QR, torch's CPU default) did not (4 different solutions of identical inputs in
    4 runs, MKL; probe 62, stop 47). Returns the relative residual.
    """
    if driver not in ("gelsd", "qr"):
        raise ValueError(f"least_squares_init: driver must be gelsd or qr, got {driver!r}")
    gen = torch.Generator().manual_seed(seed)
    T, F = fm.template, fm.faces
    D = torch.cat([fm.shapedirs, fm.exprdirs], -1)  # (N,3,K)
    fi, lam = barycentric_samples(F, n_samples, gen)
    x = torch.cat([T, blend(T, F, fi, lam)])
    Y = torch.cat([D, blend(D.permute(2, 0, 1), F, fi, lam).permute(1, 2, 0)])  # (P,3,K)
    Phi = net.base_features(x).double()  # (P, i+1)
    K = Y.shape[-1]
    rhs = Y.reshape(len(x), -1).double()
    if driver == "qr":
        Q, R = torch.linalg.qr(Phi)
        sol = torch.linalg.solve_triangular(R, Q.T @ rhs, upper=True)
    else:
        sol = torch.linalg.lstsq(Phi, rhs, driver="gelsd").solution
    resid = float((Phi @ sol - Y.reshape(len(x), -1).double()).norm() / Y.norm().double())
    sol = sol.float().reshape(-1, 3, K) / net.gain  # (i+1, 3, K), in head units
    last = len(net.shapes) - 1
    o, i = net.shapes[last]
    head = net.heads[last]
    off = net.raw_offset
    head.weight.zero_()
    net.base_w[last].zero_()
    net.base_b[last].zero_()
    for c in range(3):
        head.weight[c * i : (c + 1) * i, off : off + K] = sol[:i, c, :]
        head.weight[o * i + c, off : off + K] = sol[i, c, :]
    return resid


def _lr_at(step: int, steps: int, lr: float, lr_end: float) -> float:
    """Geometric decay from lr (step 0) to lr_end (step steps-1)."""
    if steps <= 1:
        return lr
    return lr * (lr_end / lr) ** (step / (steps - 1))


def pretrain_source(
    fm, dcfg: DeformConfig, pcfg: PretrainConfig, log: Optional[Callable] = None
) -> tuple[HyperSiren, dict]:
    """Train D_S on the face model: closed-form last-layer init, then `pcfg.steps` Adam steps on
    every parameter (random codes; vertices + barycentric surface samples; MSE). Deterministic
    for a given config (seeded generators, fixed step count). Returns (net, info)."""
    torch.manual_seed(pcfg.seed)
    gen = torch.Generator().manual_seed(pcfg.seed)
    net = make_network(fm, dcfg)
    ls_resid = least_squares_init(net, fm, n_samples=pcfg.ls_samples, seed=pcfg.seed)
    err0 = source_error(net, fm)
    if log:
        log(f"D_S closed-form init: relative residual {ls_resid:.3f}, vertex error {err0:.5f}")
    for h in net.heads:  # D_S's code-independent part is the SIREN base; head biases stay 0
        h.bias.requires_grad_(False)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=pcfg.lr)
    T, faces = fm.template, fm.faces
    N = T.shape[0]
    loss_v = float("nan")
    for step in range(pcfg.steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, pcfg.steps, pcfg.lr, pcfg.lr_end)
        beta = torch.randn(pcfg.batch, fm.n_shape, generator=gen) * pcfg.shape_scale
        psi = torch.randn(pcfg.batch, fm.n_expr, generator=gen) * pcfg.expr_scale
        V = fm.vertices(beta, psi)  # (B,N,3)
        vi = torch.randint(0, N, (min(pcfg.points, N),), generator=gen)
        fi, lam = barycentric_samples(faces, pcfg.points, gen)
        x = torch.cat([T[vi], blend(T, faces, fi, lam)], 0)
        y = torch.cat([V[:, vi], blend(V, faces, fi, lam)], 1)
        loss = ((net(x, beta, psi) - y) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        loss_v = float(loss.detach())
        if log and (step % 250 == 0 or step == pcfg.steps - 1):
            log(f"D_S step {step + 1}/{pcfg.steps} loss {loss_v:.3e}")
    hidden_head = max(float(h.weight.detach().abs().max()) for h in net.heads[:-1])
    info = {
        "steps": pcfg.steps,
        "loss": loss_v,
        "ls_residual": ls_resid,
        "init_error": err0,
        "val_error": source_error(net, fm),
        "val_error_neutral": source_error(net, fm, expr_scale=0.0),
        "hidden_head_max": hidden_head,
    }
    for h in net.heads:
        h.bias.requires_grad_(True)
    return net, info


@torch.no_grad()
def source_error(
    net: HyperSiren, fm, n: int = 16, seed: int = 12345, expr_scale: float = 0.6
) -> float:
    """Held-out reconstruction error: mean vertex distance between D_S(beta, psi) and the face
    model on `n` codes drawn with a seed the training never uses (beta ~ N(0,1),
    psi ~ N(0, expr_scale^2))."""
    gen = torch.Generator().manual_seed(seed)
    beta = torch.randn(n, fm.n_shape, generator=gen)
    psi = torch.randn(n, fm.n_expr, generator=gen) * expr_scale
    return float((net(fm.template, beta, psi) - fm.vertices(beta, psi)).norm(dim=-1).mean())


def load_or_pretrain_source(
    fm,
    dcfg: DeformConfig,
    pcfg: PretrainConfig,
    log: Optional[Callable] = print,
    directory: Optional[Path] = None,
) -> tuple[HyperSiren, dict]:
    """The cached D_S for (face model, dcfg, pcfg), training and caching it when missing."""
    from drlab.framework.atomic import atomic_path

    d = Path(directory) if directory else cache_dir()
    key = cache_key(fm, dcfg, pcfg)
    path = d / f"lego_ds_{key}.pt"
    if path.exists():
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            net = make_network(fm, dcfg)
            net.load_state_dict(blob["state"])  # includes the RBF centres
            info = dict(blob["info"], cached=True, path=str(path), key=key)
            if log:
                log(f"D_S loaded from cache {path}")
            return net, info
        except Exception as exc:  # a corrupt cache entry is retrained
            if log:
                log(f"D_S cache {path} unreadable ({exc}); retraining")
    net, info = pretrain_source(fm, dcfg, pcfg, log=log)
    blob = {"state": net.state_dict(), "info": info, "net": asdict(dcfg), "pre": asdict(pcfg)}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)
    return net, dict(info, cached=False, path=str(path), key=key)


# ----------------------------------------------------------------------------------------------
# Codes of meshes through D_S
# ----------------------------------------------------------------------------------------------


def fit_code(ds: HyperSiren, fm, target: torch.Tensor, steps: int = 100, lr: float = 0.02):
    """(z_s (K_s,), z_e (K_e,)) of a mesh `target` (N,3) in the template's topology through the
    frozen D_S: least-squares projection onto the face model's blendshapes as the start, then
    `steps` Adam steps on the code minimising the mean squared vertex distance of D_S(z) to the
    target. Deterministic."""
    with torch.no_grad():
        D = torch.cat([fm.shapedirs, fm.exprdirs], -1).reshape(-1, fm.n_shape + fm.n_expr)
        r = (target - fm.template).reshape(-1, 1)
        # gelsd: torch's CPU default (gelsy) gave other last bits on every run (probe 62)
        z0 = torch.linalg.lstsq(D.double(), r.double(), driver="gelsd").solution[:, 0].float()
    z = z0.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    for _ in range(steps):
        out = ds(fm.template, z[: fm.n_shape], z[fm.n_shape :])[0]
        loss = ((out - target) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    z = z.detach()
    return z[: fm.n_shape], z[fm.n_shape :]
