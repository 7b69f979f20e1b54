"""Surface deformation networks D_S / D_T of LeGO (seed section B.1).

A SIREN MLP maps a point x of the template surface to x + d(x); every SIREN weight tensor is
predicted by a hypernetwork from the code z = [z_s; z_e] (identity, expression):

    D(x; z_s, z_e) = x + SIREN_{theta(z)}(x),   theta_l(z) = theta_l0 + g * A_l f(z),

with f(z) = [relu(H c); c], c = [enc_s(z_s); enc_e(z_e); z_s; z_e] (two small ReLU encoders, as
the reference's shape / expression encoders, a ReLU hidden layer H, and the raw codes), one
linear head A_l per SIREN tensor (weight and bias of layer l), and a fixed head gain
g = 1 / n_feat. The gain is a parametrisation choice, not a loss weight: Adam moves every
parameter by about lr per step whatever its fan-in, so without it one Adam step on a head
(n_feat inputs, width^2 outputs) changes a SIREN weight n_feat times more than one on the SIREN
itself; with it both move by O(lr) (see `docs/lego.md`, "why the seed's 3e-5 diverged").
`DeformConfig(width=256, hidden_layers=3, omega0=30, ...)` is the reference size; the defaults
are sized for a 2-core CPU.

D_S (`pretrain_source`) is trained self-supervised on the face model for a FIXED number of Adam
steps: random codes (beta, psi), targets at template vertices AND at random barycentric surface
points (the face model is linear per triangle, so a surface point's target is the same
barycentric blend of the deformed triangle), MSE. It starts from a closed-form initialisation of
the last layer (`least_squares_init`: with the hidden heads at zero the SIREN features do not
depend on the code, so a last layer linear in the raw code is a linear least-squares problem);
Adam then trains every parameter (SIREN base tensors, all heads, encoders), so the hidden layers
become code-dependent. The trained D_S is cached under `cache_dir()` keyed by a hash of both
configs, the face model and `CACHE_VERSION` (`load_or_pretrain_source`); nothing depends on
wall-clock time, so one config gives one network.

D_T (runs/lego/experiment.py) is a copy of D_S whose hypernetwork (`hyper_parameters`: encoders,
hidden layer and heads; the SIREN base tensors stay) is fine-tuned with the LeGO losses.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

import torch
from torch import nn

CACHE_VERSION = 4  # bump when training code changes what a config produces


@dataclass
class DeformConfig:
    """Architecture of D_S / D_T (reference: width 256, hidden_layers 3, omega0 30)."""

    width: int = 256  # SIREN width
    hidden_layers: int = 1  # SIREN hidden (width x width) layers
    omega0: float = 6.0  # SIREN frequency (the reference uses 30; 6 suits this face model)
    first_bound: float = 1.0  # first SIREN layer weights ~ U(-b, b) (SIREN: 1/3; see docs)
    rank: int = 32  # rank of the head of each width x width tensor (factorised: R f -> W)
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

    def __init__(self, n_shape: int, n_expr: int, cfg: Optional[DeformConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg or DeformConfig()
        self.n_shape, self.n_expr = int(n_shape), int(n_expr)
        self.enc_s = _mlp(n_shape, max(cfg.shape_code, 8), cfg.shape_code)
        self.enc_e = _mlp(n_expr, max(cfg.expr_code, 8), cfg.expr_code)
        feat_in = cfg.shape_code + cfg.expr_code + n_shape + n_expr
        self.hyper = nn.Sequential(nn.Linear(feat_in, cfg.hyper_hidden), nn.ReLU())
        self.n_feat = cfg.hyper_hidden + feat_in
        self.raw_offset = cfg.hyper_hidden + cfg.shape_code + cfg.expr_code  # raw z in f(z)
        self.gain = 1.0 / self.n_feat
        dims = [3] + [cfg.width] * (cfg.hidden_layers + 1) + [3]
        self.shapes = [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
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
            head = nn.Linear(self.n_feat, n_w + o, bias=False)
            with torch.no_grad():
                head.weight.zero_()  # the code enters through training (and the last layer's LS)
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

    def siren_weights(self, z_s: torch.Tensor, z_e: torch.Tensor):
        """[(W (B,o,i), b (B,o))] per SIREN layer."""
        f = self.features(z_s, z_e)
        out, k = [], 0
        for li, ((o, i), bw, bb, head) in enumerate(
            zip(self.shapes, self.base_w, self.base_b, self.heads)
        ):
            h = head(f) * self.gain
            if self.factorised[li]:
                r = self.cfg.rank
                u, v = self.head_u[k], self.head_v[k]
                k += 1
                w = bw + torch.einsum("or,br,ir->boi", u, h[:, :r], v)
                out.append((w, bb + h[:, r:]))
            else:
                out.append((bw + h[:, : o * i].reshape(-1, o, i), bb + h[:, o * i :]))
        return out

    def displacement(self, x: torch.Tensor, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        """d(x; z) (B,P,3) for x (P,3) or (B,P,3) and codes (B,K) or (K,)."""
        if z_s.dim() == 1:
            z_s = z_s[None]
        if z_e.dim() == 1:
            z_e = z_e[None]
        B = z_s.shape[0]
        h = x.expand(B, -1, -1) if x.dim() == 2 else x
        layers = self.siren_weights(z_s, z_e)
        for li, (w, b) in enumerate(layers):
            h = torch.baddbmm(b[:, None, :], h, w.transpose(1, 2))
            if li < len(layers) - 1:
                h = torch.sin(self.cfg.omega0 * h)
        return h

    def forward(self, x: torch.Tensor, z_s: torch.Tensor, z_e: torch.Tensor) -> torch.Tensor:
        d = self.displacement(x, z_s, z_e)
        return (x.expand(d.shape[0], -1, -1) if x.dim() == 2 else x) + d

    def base_features(self, x: torch.Tensor) -> torch.Tensor:
        """[phi(x); 1] (P, width+1): the last hidden SIREN features with the base (code-free)
        tensors only (the basis of the closed-form `modulation` baseline)."""
        h = x
        for li in range(len(self.shapes) - 1):
            h = torch.sin(self.cfg.omega0 * (h @ self.base_w[li].T + self.base_b[li]))
        return torch.cat([h, torch.ones(*h.shape[:-1], 1, dtype=h.dtype)], -1)


def hyper_parameters(net: HyperSiren) -> list:
    """The hypernetwork's parameters (encoders, hidden layer, every head): what D_T fine-tunes.
    All of them act through f(z), i.e. they are code-dependent; the SIREN base tensors (the
    code-free part theta_0) are not included."""
    return [p for name, p in net.named_parameters() if not name.startswith("base_")]


def fine_tune_copy(ds: HyperSiren) -> HyperSiren:
    """D_T initialised as a copy of D_S, only its hypernetwork trainable (D_S stays frozen)."""
    dt = copy.deepcopy(ds)
    for p in dt.parameters():
        p.requires_grad_(False)
    for p in hyper_parameters(dt):
        p.requires_grad_(True)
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
        },
        sort_keys=True,
    )
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


@torch.no_grad()
def least_squares_init(net: HyperSiren, fm, n_samples: int = 12000, seed: int = 0) -> float:
    """Closed-form initialisation of D_S's last SIREN layer.

    With the hidden heads at zero the SIREN features phi(x) do not depend on the code, so a last
    layer whose weights are linear in the raw code [z_s; z_e] (the raw-code columns of its head)
    makes D exactly x + (sum_k z_k A_k) phi(x). Every A_k is the least-squares fit of the face
    model's k-th displacement field over the template vertices AND `n_samples` barycentric
    surface samples. Returns the relative residual.
    """
    gen = torch.Generator().manual_seed(seed)
    T, F = fm.template, fm.faces
    D = torch.cat([fm.shapedirs, fm.exprdirs], -1)  # (N,3,K)
    fi, lam = barycentric_samples(F, n_samples, gen)
    x = torch.cat([T, blend(T, F, fi, lam)])
    Y = torch.cat([D, blend(D.permute(2, 0, 1), F, fi, lam).permute(1, 2, 0)])  # (P,3,K)
    Phi = net.base_features(x).double()  # (P, i+1)
    K = Y.shape[-1]
    sol = torch.linalg.lstsq(Phi, Y.reshape(len(x), -1).double(), driver="gelsd").solution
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
    net = HyperSiren(fm.n_shape, fm.n_expr, dcfg)
    ls_resid = least_squares_init(net, fm, n_samples=pcfg.ls_samples, seed=pcfg.seed)
    err0 = source_error(net, fm)
    if log:
        log(f"D_S closed-form init: relative residual {ls_resid:.3f}, vertex error {err0:.5f}")
    opt = torch.optim.Adam(net.parameters(), lr=pcfg.lr)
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
            blob = torch.load(path, map_location="cpu", weights_only=False)
            net = HyperSiren(fm.n_shape, fm.n_expr, dcfg)
            net.load_state_dict(blob["state"])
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
        z0 = torch.linalg.lstsq(D.double(), r.double()).solution[:, 0].float()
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
