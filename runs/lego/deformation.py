"""Surface deformation networks D_S / D_T of LeGO (seed section B.1).

A SIREN MLP maps a point x of the template surface to x + d(x); every SIREN weight tensor is
predicted by a hypernetwork from the code [z_s; z_e] (identity, expression), so

    D(x; z_s, z_e) = x + SIREN_{theta(z_s, z_e)}(x).

Hypernetwork: the identity and expression codes are encoded by two small ReLU MLPs (as the
reference's shape / expression encoders), concatenated with the raw codes and a ReLU hidden
layer; each SIREN tensor is `base + head(features)` with one linear head per tensor. The last
SIREN layer's base and head start at zero, so an untrained network is the identity map.
`DeformConfig(width=256, hidden_layers=3, ...)` is the reference size; defaults are sized for a
2-core CPU.

D_S is pretrained self-supervised on the face model (`pretrain_source`): random (beta, psi)
codes, targets at the template vertices AND at random barycentric surface points (the face
model is linear per triangle, so a surface point's target is the same barycentric blend of the
deformed triangle), MSE. The trained D_S is cached on disk under `cache_dir()` keyed by a hash
of the config and the face model, and reused (`load_or_pretrain_source`).

Style modulation (what D_T fine-tunes by default, `finetune=modulation` in
runs/lego/experiment.py): a
code-INDEPENDENT layer on the SIREN's shared features, m(x) = [phi(x); 1] M^T (3 channels, M zero
at init, so D_S and an unmodulated D_T are unchanged), that rescales the identity part of the
displacement per point and channel:

    D_T(x; z_s, z_e) = D(x; z_s, z_e) + m(x) * (D(x; z_s, z_e) - D(x; 0, z_e)).

Why: fine-tuning a hypernetwork head from ONE exemplar code changes the network rank-one in code
space (the gradient w.r.t. a head is an outer product with the exemplar's features), so it barely
stylises identities far from the exemplar (measured: LeGO ~= source). A transform shared by all
codes, applied to each identity's own deviation from the mean face (the identity part of the
displacement), generalises from one exemplar because it has 3 unknowns per point, which the
exemplar's displacement field determines. This is an inductive bias (styles act on the identity
deviation, not on the expression); it is right for the "relative to the mean face" styles and
only approximate for styles of another kind (e.g. `big_nose`). `init_modulation` solves M in
closed form (ridge least squares) from the exemplar pair only; Adam fine-tuning starts there.

Applications (seed D): `interpolate_state` blends two fine-tuned D_T (weights lerp, the usual
way to blend fine-tuned copies of one network).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import torch
from torch import nn


@dataclass
class DeformConfig:
    """Architecture of D_S / D_T. Reference (LeGO code): width 256, hidden_layers 3, omega0 30,
    code widths 256 / 64, hyper_hidden 256."""

    width: int = 256  # SIREN width (256: closed-form D_S error 0.0021, 128: 0.0039)
    hidden_layers: int = 1  # SIREN hidden (width x width) layers
    omega0: float = 6.0  # SIREN frequency (the reference uses 30; 6 fits this face model best)
    shape_code: int = 32  # identity encoder output width
    expr_code: int = 16  # expression encoder output width
    hyper_hidden: int = 64  # hypernetwork hidden width
    head_scale: float = (
        0.0  # init scale of the non-last hypernetwork heads (0: features start z-free)
    )


@dataclass
class PretrainConfig:
    steps: int = 1500
    max_seconds: float = 120.0  # wall-clock cap (the step reached is stored with the cache)
    batch: int = 8  # codes per step
    points: int = 1024  # vertices + as many barycentric samples per code and step
    lr: float = 1e-4
    lr_end: float = 3e-5
    shape_scale: float = 1.2  # beta ~ N(0, shape_scale^2)
    expr_scale: float = 0.8  # psi ~ N(0, expr_scale^2)
    seed: int = 0


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o), nn.ReLU())


class HyperSiren(nn.Module):
    """x (P,3) or (B,P,3) + codes z_s (B,K_s), z_e (B,K_e) -> deformed points (B,P,3)."""

    def __init__(self, n_shape: int, n_expr: int, cfg: Optional[DeformConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg or DeformConfig()
        self.n_shape, self.n_expr = int(n_shape), int(n_expr)
        self.enc_s = _mlp(n_shape, max(cfg.shape_code, 8), cfg.shape_code)
        self.enc_e = _mlp(n_expr, max(cfg.expr_code, 8), cfg.expr_code)
        feat_in = cfg.shape_code + cfg.expr_code + n_shape + n_expr
        self.hyper = nn.Sequential(nn.Linear(feat_in, cfg.hyper_hidden), nn.ReLU())
        self.n_feat = cfg.hyper_hidden + feat_in
        dims = [3] + [cfg.width] * (cfg.hidden_layers + 1) + [3]
        self.shapes = [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
        self.base_w = nn.ParameterList()
        self.base_b = nn.ParameterList()
        self.heads = nn.ModuleList()
        for li, (o, i) in enumerate(self.shapes):
            last = li == len(self.shapes) - 1
            bound = (1.0 / i) if li == 0 else math.sqrt(6.0 / i) / cfg.omega0
            w = torch.empty(o, i).uniform_(-bound, bound)
            b = torch.empty(o).uniform_(-1.0 / math.sqrt(i), 1.0 / math.sqrt(i))
            if last:
                w.zero_()
                b.zero_()
            head = nn.Linear(self.n_feat, o * i + o)
            with torch.no_grad():
                if last or cfg.head_scale == 0:
                    head.weight.zero_()
                else:
                    head.weight.uniform_(-1, 1).mul_(
                        cfg.head_scale * bound / math.sqrt(self.n_feat)
                    )
                head.bias.zero_()
            self.base_w.append(nn.Parameter(w))
            self.base_b.append(nn.Parameter(b))
            self.heads.append(head)
        # code-independent style modulation m(x) = [phi(x); 1] mod_w^T (zero: no modulation)
        self.mod_w = nn.Parameter(torch.zeros(3, dims[-2] + 1))

    def shared_features(self, x: torch.Tensor) -> torch.Tensor:
        """[phi(x); 1] (P, width+1): the last hidden SIREN features with the base (code-free)
        weights, the basis of the style modulation."""
        h = x
        for li in range(len(self.shapes) - 1):
            h = torch.sin(self.cfg.omega0 * (h @ self.base_w[li].T + self.base_b[li]))
        return torch.cat([h, torch.ones(*h.shape[:-1], 1, dtype=h.dtype)], -1)

    def modulation(self, x: torch.Tensor) -> torch.Tensor:
        """m(x) (P, 3) for points x (P, 3)."""
        return self.shared_features(x) @ self.mod_w.T

    def modulated(self) -> bool:
        return bool(self.mod_w.requires_grad) or bool(self.mod_w.detach().abs().sum() > 0)

    def features(self, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.enc_s(z_s), self.enc_e(z_e), z_s, z_e], -1)
        return torch.cat([self.hyper(c), c], -1)

    def siren_weights(self, z_s, z_e):
        """[(W (B,o,i), b (B,o))] per SIREN layer."""
        f = self.features(z_s, z_e)
        out = []
        for (o, i), bw, bb, head in zip(self.shapes, self.base_w, self.base_b, self.heads):
            h = head(f)
            out.append((bw + h[:, : o * i].reshape(-1, o, i), bb + h[:, o * i :]))
        return out

    def _displacement(self, xb, z_s, z_e):
        h = xb
        layers = self.siren_weights(z_s, z_e)
        for li, (w, b) in enumerate(layers):
            h = torch.baddbmm(b[:, None, :], h, w.transpose(1, 2))
            if li < len(layers) - 1:
                h = torch.sin(self.cfg.omega0 * h)
        return h

    def forward(self, x: torch.Tensor, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        if z_s.dim() == 1:
            z_s = z_s[None]
        if z_e.dim() == 1:
            z_e = z_e[None]
        B = z_s.shape[0]
        xb = x.expand(B, -1, -1) if x.dim() == 2 else x
        d = self._displacement(xb, z_s, z_e)
        if self.modulated():
            d_id = d - self._displacement(xb, torch.zeros_like(z_s), z_e)  # identity part
            d = d + self.modulation(xb) * d_id
        return xb + d


def hyper_parameters(net: HyperSiren):
    """The hypernetwork's parameters (encoders, hidden layer, heads; `finetune=hyper`); the
    SIREN base tensors and the style modulation stay as they are."""
    keep = []
    for name, p in net.named_parameters():
        if not name.startswith("base_") and name != "mod_w":
            keep.append(p)
    return keep


@torch.no_grad()
def init_modulation(
    net: HyperSiren,
    fm,
    z_s: torch.Tensor,
    z_e: torch.Tensor,
    target: torch.Tensor,
    ridge: float = 1e-4,
) -> float:
    """Closed-form style modulation from ONE exemplar: per channel c, the ridge least-squares M_c
    of  m_c(x) d_id,c(x) = target_c(x) - D_c(x; z)  over the template vertices, with
    d_id = D(x; z_s, z_e) - D(x; 0, z_e) and m = [phi; 1] M^T (`ridge` relative to the mean
    diagonal of the normal matrix). Uses only the exemplar pair. Returns the mean vertex error
    of the modulated network on the exemplar."""
    x = fm.template
    net.mod_w.zero_()
    d = net._displacement(x[None], z_s[None], z_e[None])[0]
    d_id = d - net._displacement(x[None], torch.zeros_like(z_s)[None], z_e[None])[0]
    Phi = net.shared_features(x).double()
    r = (target - x - d).double()
    for c in range(3):
        A = Phi * d_id[:, c : c + 1].double()
        G = A.T @ A
        G = G + ridge * G.diagonal().mean() * torch.eye(G.shape[0], dtype=G.dtype)
        net.mod_w[c] = torch.linalg.solve(G, A.T @ r[:, c]).float()
    return float((net(x, z_s, z_e)[0] - target).norm(dim=-1).mean())


def interpolate_state(a: dict, b: dict, alpha: float) -> dict:
    """Blend two state dicts of the same network: (1 - alpha) a + alpha b."""
    return {k: (1 - alpha) * a[k] + alpha * b[k] for k in a}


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


def _face_model_digest(fm) -> str:
    h = hashlib.sha1()
    for t in (fm.template, fm.shapedirs, fm.exprdirs):
        h.update(t.detach().cpu().numpy().tobytes())
    h.update(fm.faces.cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_key(fm, dcfg: DeformConfig, pcfg: PretrainConfig) -> str:
    blob = json.dumps(
        {"net": asdict(dcfg), "pre": asdict(pcfg), "fm": _face_model_digest(fm), "v": 2},
        sort_keys=True,
    )
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


@torch.no_grad()
def least_squares_init(net: HyperSiren, fm, n_samples: int = 12000, seed: int = 0) -> float:
    """Initialise the last SIREN layer of D_S in closed form.

    With the non-last heads at zero the SIREN features phi(x) do not depend on the code, so a
    last layer whose weights are linear in the raw code [z_s; z_e] (the raw-code columns of its
    hypernetwork head) makes D exactly x + (W0 + sum_k z_k A_k) phi(x). W0 = 0 and every A_k is
    the least-squares fit of the face model's k-th displacement field over the template
    vertices AND `n_samples` barycentric surface samples. Returns the relative residual.
    """
    gen = torch.Generator().manual_seed(seed)
    T, F = fm.template, fm.faces
    D = torch.cat([fm.shapedirs, fm.exprdirs], -1)  # (N,3,K)
    fi, lam = barycentric_samples(F, n_samples, gen)
    x = torch.cat([T, blend(T, F, fi, lam)])
    Y = torch.cat([D, blend(D.permute(2, 0, 1), F, fi, lam).permute(1, 2, 0)])  # (P,3,K)
    h = x
    last = len(net.shapes) - 1
    for li in range(last):
        h = torch.sin(net.cfg.omega0 * (h @ net.base_w[li].T + net.base_b[li]))
    Phi = torch.cat([h, torch.ones(len(x), 1)], 1).double()  # (P, i+1)
    K = Y.shape[-1]
    sol = torch.linalg.lstsq(Phi, Y.reshape(len(x), -1).double(), driver="gelsd").solution
    resid = float((Phi @ sol - Y.reshape(len(x), -1).double()).norm() / Y.norm().double())
    sol = sol.float().reshape(-1, 3, K)  # (i+1, 3, K)
    o, i = net.shapes[last]
    head = net.heads[last]
    off = net.cfg.hyper_hidden + net.cfg.shape_code + net.cfg.expr_code
    head.weight.zero_()
    head.bias.zero_()
    net.base_w[last].zero_()
    net.base_b[last].zero_()
    for c in range(3):
        head.weight[c * i : (c + 1) * i, off : off + K] = sol[:i, c, :]
        head.weight[o * i + c, off : off + K] = sol[i, c, :]
    return resid


def pretrain_source(
    fm, dcfg: DeformConfig, pcfg: PretrainConfig, log=None
) -> tuple[HyperSiren, dict]:
    """Train D_S on the face model: closed-form init of the last layer (`least_squares_init`)
    then Adam on random codes (vertices + barycentric samples), bounded by `pcfg.steps` and
    `pcfg.max_seconds`. Returns (net, info {steps, seconds, loss, val_error, ls_residual})."""
    torch.manual_seed(pcfg.seed)
    gen = torch.Generator().manual_seed(pcfg.seed)
    net = HyperSiren(fm.n_shape, fm.n_expr, dcfg)
    ls_resid = least_squares_init(net, fm, seed=pcfg.seed)
    err0 = source_error(net, fm, seed=pcfg.seed + 1)
    init_state = copy.deepcopy(net.state_dict())
    net.mod_w.requires_grad_(False)  # D_S is unmodulated
    if log:
        log(f"D_S least-squares init: relative residual {ls_resid:.3f}, vertex error {err0:.4f}")
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=pcfg.lr)
    T, faces = fm.template, fm.faces
    N = T.shape[0]
    t0 = time.time()
    step, loss_v = -1, float("nan")
    decay = (pcfg.lr_end / pcfg.lr) ** (1.0 / max(1, pcfg.steps))
    for step in range(pcfg.steps):
        if time.time() - t0 > pcfg.max_seconds:
            step -= 1
            break
        beta = torch.randn(pcfg.batch, fm.n_shape, generator=gen) * pcfg.shape_scale
        psi = torch.randn(pcfg.batch, fm.n_expr, generator=gen) * pcfg.expr_scale
        V = fm.vertices(beta, psi)  # (B,N,3)
        vi = torch.randint(0, N, (min(pcfg.points, N),), generator=gen)
        fi, lam = barycentric_samples(faces, pcfg.points, gen)
        x = torch.cat([T[vi], blend(T, faces, fi, lam)], 0)
        y = torch.cat([V[:, vi], blend(V, faces, fi, lam)], 1)
        pred = net(x, beta, psi)
        loss = ((pred - y) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        for g in opt.param_groups:
            g["lr"] *= decay
        loss_v = float(loss.detach())
        if log and step % 100 == 0:
            log(f"D_S pretrain step {step} loss {loss_v:.3e} ({time.time() - t0:.0f}s)")
    err1 = source_error(net, fm, seed=pcfg.seed + 1)
    reverted = err1 > err0
    if reverted:  # the Adam phase made D_S worse: keep the closed-form network
        net.load_state_dict(init_state)
    info = {
        "reverted": bool(reverted),
        "steps": step + 1,
        "seconds": time.time() - t0,
        "loss": loss_v,
        "ls_residual": ls_resid,
        "init_error": err0,
        "val_error": source_error(net, fm, seed=pcfg.seed + 1),
    }
    return net, info


@torch.no_grad()
def source_error(net: HyperSiren, fm, n: int = 8, seed: int = 1) -> float:
    """Mean vertex distance between D_S(beta, psi) and the face model on random codes."""
    gen = torch.Generator().manual_seed(seed)
    beta = torch.randn(n, fm.n_shape, generator=gen)
    psi = torch.randn(n, fm.n_expr, generator=gen) * 0.6
    return float((net(fm.template, beta, psi) - fm.vertices(beta, psi)).norm(dim=-1).mean())


def load_or_pretrain_source(
    fm, dcfg: DeformConfig, pcfg: PretrainConfig, log=print, directory: Optional[Path] = None
) -> tuple[HyperSiren, dict]:
    """The cached D_S for (face model, dcfg, pcfg), training and caching it when missing."""
    d = Path(directory) if directory else cache_dir()
    key = cache_key(fm, dcfg, pcfg)
    path = d / f"lego_ds_{key}.pt"
    if path.exists():
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            net = HyperSiren(fm.n_shape, fm.n_expr, dcfg)
            net.load_state_dict(blob["state"])
            info = dict(blob["info"], cached=True, path=str(path))
            if log:
                log(f"D_S loaded from cache {path}")
            return net, info
        except Exception as exc:  # a corrupt cache entry is retrained
            if log:
                log(f"D_S cache {path} unreadable ({exc}); retraining")
    net, info = pretrain_source(fm, dcfg, pcfg, log=log)
    d.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save(
        {
            "state": net.state_dict(),
            "info": info,
            "config": {"net": asdict(dcfg), "pre": asdict(pcfg)},
        },
        tmp,
    )
    os.replace(tmp, path)
    return net, dict(info, cached=False, path=str(path))


def fine_tune_copy(ds: HyperSiren) -> HyperSiren:
    """D_T initialised as a copy of D_S (D_S stays frozen); the hypernetwork trainable (callers
    pick the fine-tuned subset)."""
    dt = copy.deepcopy(ds)
    for p in dt.parameters():
        p.requires_grad_(False)
    for p in hyper_parameters(dt):
        p.requires_grad_(True)
    return dt
