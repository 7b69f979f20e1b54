"""Differentiable conditional generator G(params, noise) -> displacement map (torch).

The stand-in for the seed's conditional StyleGAN2 (section B.1), sized for 2 CPU cores. It is a
differentiable surrogate of the simulator (`microgeometry`), built in two parts:

* everything the simulator does with continuous operations is re-implemented in torch and is
  differentiable w.r.t. the 11 parameters: the jittered pore lattice (positions scale with the
  pore distance; the lattice size `round(1 / d)` is a straight-through step), its periodic kNN
  candidate-wrinkle graph (the neighbour *indices* are found on detached positions, the edge
  vectors are differentiable), the line and pore splatting (bilinear), the anisotropic Gaussian
  blurs (FFT, sigmas and angle differentiable), the two levels, the max/sum blend and the
  band-pass noise (frequency and strength differentiable);
* the trail formation (a random walk with reinforcement: not differentiable) is replaced by a
  learned *stochastic edge-weight model*: a small MLP that maps local edge features (alignment
  with the wrinkle orientation, relative length, distance penalty, the edge's share of its end
  points' walker probabilities, straight-continuation scores, the continuation weight) and a
  uniform noise value u to the u-quantile of the simulator's edge weight. It is trained by
  quantile (pinball) regression on the simulator's own trails (`train_generator`), so sampling
  u ~ U(0, 1) per edge reproduces the conditional distribution of the weights; the u are
  stratified (`GeneratorNoise`). A short texture-loss fine-tuning on the database's maps
  (`finetune_edge_model`) then corrects what independent edges miss (chains of wrinkles).

G's noise (`GeneratorNoise`) holds the pore jitter and depth tables, the salt of the per-edge
uniforms and the white noise field of the band-pass noise; it is fixed per seed (the white
field can be optimised).

Maps pass the texture-statistics test of the issue when the texture loss between G's maps and
the simulator's at the same parameters is no larger than between two simulator seeds
(`texture_test`, measured on the analytic shading and on the standardised maps).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np
import torch

from drlab.framework import numerics
from drlab.runs.wrinkles.microgeometry import (
    N_PARAMS,
    PARAM_NAMES,
    RANGES,
    SimParams,
    _graph,
    level_graphs,
    random_params,
    simulate,
)

LEVELS = 2
BASE_NOISE = 256  # the simulator's band-pass noise is drawn on this grid
MAX_SIDE = (34, 68)  # largest lattice per level (pore distance 0.03, and half of it)
N_FEATURES = 14
EDGE_BLOCK = 8  # edges per stratification run of the edge uniforms
JITTER = 0.8  # pore jitter amplitude in cells (the simulator's)
_LO = torch.tensor([RANGES[n][0] for n in PARAM_NAMES], dtype=torch.float64)
_HI = torch.tensor([RANGES[n][1] for n in PARAM_NAMES], dtype=torch.float64)


@dataclass
class GeneratorConfig:
    hidden: int = 64  # width of the edge-weight MLP (two hidden layers)
    param_samples: int = 800  # simulator parameter draws whose trails train the edge model
    edges_per_level: int = 1500  # edges kept per draw and level (uniform subsample)
    steps: int = 4000  # Adam steps of the quantile regression
    batch: int = 4096  # edges per step
    lr: float = 3e-3  # Adam learning rate (cosine decay to 5%)
    seed: int = 0  # parameter draws, simulator seeds, initial weights, batches
    test_params: int = 48  # held-out parameter draws of the texture-statistics test
    trails: str = "learned"  # G's forward edge weights: learned (the edge model) | simulator
    finetune_steps: int = 3000  # Adam steps of texture-loss fine-tuning (maps pass from ~3,000)
    finetune_batch: int = 2  # database maps per fine-tuning step
    finetune_lr: float = 1e-4  # fine-tuning learning rate
    finetune_map_weight: float = 0.1  # weight of the map-domain texture loss when fine-tuning


# ----------------------------------------------------------------------------------- params
def unit_to_real(z: torch.Tensor) -> torch.Tensor:
    """(..., 11) unit-cube parameters -> real values (PARAM_NAMES order); the orientation
    (u, v) is projected onto the unit disk (differentiably). Values outside [0, 1] are clamped."""
    z = z.clamp(0.0, 1.0)
    x = _LO.to(z) + z * (_HI - _LO).to(z)
    uv = x[..., 1:3]
    r = uv.norm(dim=-1, keepdim=True)
    uv = uv / torch.clamp(r, min=1.0)
    return torch.cat([x[..., :1], uv, x[..., 3:]], -1)


def _p(x: torch.Tensor) -> dict:
    return {n: x[..., i] for i, n in enumerate(PARAM_NAMES)}


# --------------------------------------------------------------------------- rasterisation
def _freqs(size: int, dtype=torch.float32):
    k = torch.fft.fftfreq(size, dtype=dtype) * size
    return k[None, :], k[:, None]


def splat(pos: torch.Tensor, w: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear splat of weights `w` (N,) at positions (N, 2) in [0, 1)^2 ((x, y) =
    (col, row) / size) onto a periodic (size, size) grid (pixel centres at (i + 0.5) / size);
    differentiable w.r.t. positions and weights (as `microgeometry._splat`)."""
    p = pos * size - 0.5
    i0 = torch.floor(p.detach())
    f = p - i0
    i0 = i0.long()
    img = torch.zeros(size * size, dtype=w.dtype)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        cx = (i0[:, 0] + dx) % size
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            cy = (i0[:, 1] + dy) % size
            img = img.index_add(0, cy * size + cx, w * wx * wy)
    return img.reshape(size, size)


def gauss_filter(img: torch.Tensor, sx, sy=None, angle=0.0) -> torch.Tensor:
    """Periodic anisotropic Gaussian blur (sigmas in patch units, major axis at `angle`
    measured with +y up), as `microgeometry._gauss_filter`; differentiable in all arguments."""
    size = img.shape[-1]
    sy = sx if sy is None else sy
    kx, ky = _freqs(size, img.dtype)
    angle = torch.as_tensor(angle, dtype=img.dtype)
    c, s = torch.cos(angle), torch.sin(angle)
    ka = kx * c - ky * s
    kb = kx * s + ky * c
    tf = torch.exp(-2.0 * math.pi**2 * ((sx * ka) ** 2 + (sy * kb) ** 2))
    return torch.real(torch.fft.ifft2(torch.fft.fft2(img) * tf))


def bandpass_noise(white: torch.Tensor, size: int, freq) -> torch.Tensor:
    """Unit-variance band-pass noise around `freq` cycles/patch from a (base, base) white field,
    Fourier-resampled to `size` (as `microgeometry._bandpass_noise`)."""
    base = white.shape[-1]
    kx, ky = _freqs(base, white.dtype)
    kr = torch.sqrt(kx**2 + ky**2)
    freq = torch.as_tensor(freq, dtype=white.dtype)
    bw = torch.clamp(freq * 0.5, min=1.0)
    tf = torch.exp(-0.5 * ((kr - freq) / bw) ** 2)
    mask = torch.ones_like(tf)
    mask[0, 0] = 0.0
    tf = tf * mask
    spec = torch.fft.fft2(white) * tf
    if size != base:
        sh = torch.fft.fftshift(spec)
        m = min(size, base)
        so, bo = (size - m) // 2, (base - m) // 2
        out = torch.zeros((size, size), dtype=spec.dtype)
        out[so : so + m, so : so + m] = sh[bo : bo + m, bo : bo + m]
        spec = torch.fft.ifftshift(out) * (size / base) ** 2
    n = torch.real(torch.fft.ifft2(spec))
    sd = torch.sqrt(torch.sum(tf**2)) / base
    return n / sd


def _wrap(d: torch.Tensor) -> torch.Tensor:
    return d - torch.round(d.detach())


def rasterise_level(pores, depth, edges, w, x: dict, d, size: int) -> torch.Tensor:
    """Depth image (size, size) of one level from pores (n, 2), pore depths (n,), edges (m, 2)
    and edge weights (m,) (step 4 of `microgeometry`); `x` holds the real parameters."""
    keep = torch.nonzero(w.detach() > 0).reshape(-1)
    e = edges[keep]
    wk = w[keep]
    vec = _wrap(pores[e[:, 1]] - pores[e[:, 0]])
    length = torch.sqrt((vec**2).sum(-1) + 1e-20)
    px = 1.0 / size
    ml = float(length.detach().max()) if len(keep) else 0.0
    m = max(2, int(math.ceil(ml / px * 2.0)) + 1) if len(keep) else 2
    t = (torch.arange(m, dtype=pores.dtype) + 0.5) / m
    pts = pores[e[:, 0]][:, None, :] + t[None, :, None] * vec[:, None, :]
    dens = (wk * length / m)[:, None].expand(-1, m)
    lines = splat(torch.remainder(pts.reshape(-1, 2), 1.0), dens.reshape(-1), size) * size * size
    sw = x["wrinkle_width"] * d
    wr = gauss_filter(lines, sw) * math.sqrt(2 * math.pi) * sw
    sp = x["pore_width"] * d
    u, v = x["orient_u"], x["orient_v"]
    r = torch.sqrt(u * u + v * v + 1e-12)
    aspect = 1.0 + 3.0 * x["pore_skew"] * r
    angle = torch.atan2(v, u + 1e-12)
    pimg = splat(pores, depth, size) * size * size
    pr = gauss_filter(pimg, sp * torch.sqrt(aspect), sp / torch.sqrt(aspect), angle)
    pr = pr * 2 * math.pi * sp * sp
    b = x["pore_blend"]
    return (1.0 - b) * torch.maximum(pr, wr) + b * (pr + wr)


# ------------------------------------------------------------------------------ edge model
def edge_features(pores, edges, inc, isg, x: dict, d) -> torch.Tensor:
    """(m, N_FEATURES) features of the candidate edges of one level (see module docstring).

    pores (n, 2) torch, edges (m, 2) long, inc / isg (n, kmax) incidence table and signs
    (`microgeometry._graph`), x the real parameters (tensors), d the level's pore distance."""
    vec = _wrap(pores[edges[:, 1]] - pores[edges[:, 0]])
    length = torch.sqrt((vec**2).sum(-1) + 1e-20)
    direc = vec / length[:, None]
    u, v = x["orient_u"], x["orient_v"]
    r = torch.sqrt(u * u + v * v + 1e-8)
    a = torch.clamp(torch.abs(direc[:, 0] * u - direc[:, 1] * v) / r, max=1.0)
    a8 = a**8
    orient = (1.0 - r) + r * a8
    ell = length / d
    pexp = x["distance_exponent"]
    log_lpen = -pexp * torch.log(ell)
    base = orient * torch.exp(log_lpen)
    n = pores.shape[0]
    node_sum = torch.zeros(n, dtype=base.dtype).index_add(0, edges[:, 0], base)
    node_sum = node_sum.index_add(0, edges[:, 1], base)
    s0, s1 = base / node_sum[edges[:, 0]], base / node_sum[edges[:, 1]]
    # straight continuation at each end: the best (cos^4 x base share) of the other edges
    valid = torch.as_tensor(inc >= 0)
    inc_t = torch.as_tensor(np.where(inc >= 0, inc, 0))
    sgn = torch.as_tensor(isg, dtype=pores.dtype)
    cont = []
    for end, sign_in in ((1, 1.0), (0, -1.0)):
        node = edges[:, end]
        others = inc_t[node]  # (m, kmax)
        out_dir = direc[others] * sgn[node][..., None]  # leaving `node`
        in_dir = direc * sign_in  # arriving at `node` along the edge
        cosang = (out_dir * in_dir[:, None, :]).sum(-1)
        mask = valid[node] & (others != torch.arange(len(edges))[:, None])
        score = torch.clamp(cosang, min=0.0) ** 4 * base[others] / node_sum[node][:, None]
        cont.append(torch.where(mask, score, torch.zeros_like(score)).max(1).values)
    c0, c1 = cont
    c = x["continuation"]
    one = torch.ones_like(a)
    return torch.stack(
        [
            a,
            a8,
            r * one,
            orient,
            torch.log(ell),
            pexp * one / 4.0,
            c * one,
            torch.log(base + 1e-12),
            s0 + s1,
            torch.maximum(s0, s1),
            torch.minimum(s0, s1),
            c0 + c1,
            torch.minimum(c0, c1),
            c * (c0 + c1),
        ],
        1,
    )


class EdgeModel(torch.nn.Module):
    """u-quantile of an edge's trail weight given its features: MLP(features, u) -> w."""

    def __init__(self, hidden: int = 64):
        super().__init__()
        self.hidden = int(hidden)
        self.register_buffer("mu", torch.zeros(N_FEATURES))
        self.register_buffer("sd", torch.ones(N_FEATURES))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(N_FEATURES + 1, hidden),
            torch.nn.SiLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.SiLU(),
            torch.nn.Linear(hidden, 1),
        )

    def raw(self, feats: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        f = (feats.float() - self.mu) / self.sd
        return self.net(torch.cat([f, (u.float()[:, None] - 0.5) * 3.46], 1))[:, 0]

    def forward(self, feats: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Edge weights (m,) in [0, 1]."""
        return torch.clamp(self.raw(feats, u), 0.0, 1.0)


# ------------------------------------------------------------------------------------ noise
class GeneratorNoise:
    """G's noise for one seed, drawn with variance reduction (the same distributions as the
    simulator's, less realisation spread): the white field of the band-pass noise keeps only
    random Fourier phases (its power spectrum is exactly the expected one), and per lattice size
    n the pore jitters (x and y, uniform in +-JITTER/2 cells) and depths (uniform in [0.5, 1])
    are Latin-hypercube samples (`lattice(lv, n)`, cached). Edge uniforms are spatially
    stratified (`_edge_uniforms`). `white` may be made a leaf tensor with requires_grad
    (optimised noise)."""

    def __init__(self, seed: int = 0, dtype=torch.float32):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6E01]))
        self.seed, self.dtype = int(seed), dtype
        spec = np.fft.fft2(rng.standard_normal((BASE_NOISE, BASE_NOISE)))
        spec = spec / np.maximum(np.abs(spec), 1e-12) * BASE_NOISE  # E|F|^2 of unit white noise
        self.white = torch.as_tensor(np.real(np.fft.ifft2(spec)), dtype=dtype)
        self.salt = int(rng.integers(1, 2**62))
        self._tables: dict = {}

    def lattice(self, lv: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(jitter (n*n, 2) in [-0.4, 0.4], depth (n*n,) in [0.5, 1]) for an n x n lattice."""
        key = (lv, n)
        if key not in self._tables:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x1A77, lv, n]))
            m = n * n

            def lhs():
                return (rng.permutation(m) + rng.uniform(size=m)) / m

            jit = JITTER * (np.stack([lhs(), lhs()], 1) - 0.5)
            depth = 0.5 + 0.5 * lhs()
            self._tables[key] = (
                torch.as_tensor(jit, dtype=self.dtype),
                torch.as_tensor(depth, dtype=self.dtype),
            )
        return self._tables[key]


def _lattice(noise: GeneratorNoise, lv: int, d: torch.Tensor):
    n = max(3, int(round(1.0 / float(d.detach()))))
    n = min(n, MAX_SIDE[lv])
    cell = d * (1.0 / (n * d)).detach()  # forward 1 / n exactly; gradient as if d
    gy, gx = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1).to(d.dtype)
    jit, depth = noise.lattice(lv, n)
    pores = torch.remainder((grid + 0.5 + jit.to(d.dtype)) * cell, 1.0)
    return pores, depth.to(d.dtype), (gy * MAX_SIDE[lv] + gx).reshape(-1).numpy()


def _morton(P: np.ndarray, bits: int = 10) -> np.ndarray:
    """Z-order (Morton) codes of points in [0, 1)^2."""
    q = np.clip((P * (1 << bits)).astype(np.int64), 0, (1 << bits) - 1)
    code = np.zeros(len(P), np.int64)
    for b in range(bits):
        code |= ((q[:, 0] >> b) & 1) << (2 * b)
        code |= ((q[:, 1] >> b) & 1) << (2 * b + 1)
    return code


def spatially_stratified(P: np.ndarray, rng: np.random.Generator, block: int) -> np.ndarray:
    """Uniforms (n,) for points P (n, 2) in [0, 1)^2, stratified in space: along the Z-order
    curve, every run of `block` consecutive points gets one value from each of `block` equal
    strata (in random order), and the n values are jointly evenly spread (stratum k of a run
    is further split by the run index). Neighbourhoods then hold the whole distribution."""
    n = len(P)
    if n == 0:
        return np.zeros(0)
    order = np.argsort(_morton(P), kind="stable")
    runs = -(-n // block)
    u = np.empty(n)
    pos = np.arange(n)
    run, k = pos // block, np.zeros(n, np.int64)
    for r in range(runs):
        sl = slice(r * block, min(n, (r + 1) * block))
        k[sl] = rng.permutation(block)[: sl.stop - sl.start]
    sub = (rng.permutation(runs)[run] + rng.uniform(size=n)) / runs
    u[order] = (k + sub) / block
    return u


def _edge_uniforms(noise: GeneratorNoise, lv: int, pores, edges) -> torch.Tensor:
    """Per-edge uniforms, spatially stratified over the edge midpoints (`spatially_stratified`,
    runs of EDGE_BLOCK edges), seeded per (noise seed, level, number of edges)."""
    e = edges.numpy()
    P = pores.detach().numpy().astype(np.float64)
    vec = P[e[:, 1]] - P[e[:, 0]]
    vec -= np.round(vec)
    mid = np.mod(P[e[:, 0]] + 0.5 * vec, 1.0)
    rng = np.random.default_rng(np.random.SeedSequence([noise.seed, 0xED6E, lv, len(e)]))
    return torch.as_tensor(spatially_stratified(mid, rng, EDGE_BLOCK))


# -------------------------------------------------------------------------------- generator
class Generator(torch.nn.Module):
    """G(z, noise, size) -> height map (size, size), dents negative, depth units (as
    `microgeometry.simulate`); z: (11,) unit-cube parameters (torch, differentiable).

    trails="learned": the edge weights are the edge model's samples (a learned generator).
    trails="simulator": the forward pass uses the simulator's own trail formation on G's graph
    (exact statistics) and the edge model only supplies the gradient (straight-through:
    w = w_sim + w_model - stop_gradient(w_model))."""

    def __init__(self, edge_model: Optional[EdgeModel] = None, trails: str = "learned"):
        super().__init__()
        if trails not in ("learned", "simulator"):
            raise ValueError(f"trails={trails!r}: choose learned or simulator")
        self.edge_model = edge_model or EdgeModel()
        self.trails = trails

    def level_depth(self, x: dict, noise: GeneratorNoise, lv: int, size: int) -> torch.Tensor:
        d = x["pore_distance"] * 0.5**lv
        pores, depth, _ = _lattice(noise, lv, d)
        edges_np, _, _, inc, isg = _graph(pores.detach().numpy())
        edges = torch.as_tensor(edges_np, dtype=torch.long)
        feats = edge_features(pores, edges, inc, isg, x, d)
        u = _edge_uniforms(noise, lv, pores, edges)
        w = self.edge_model(feats, u).to(pores.dtype)
        if self.trails == "simulator":
            from drlab.runs.wrinkles.microgeometry import SimParams, _trails

            P = pores.detach().double().numpy()
            e = edges_np
            vec = P[e[:, 1]] - P[e[:, 0]]
            vec -= np.round(vec)
            length = np.linalg.norm(vec, axis=1)
            direc = vec / np.maximum(length[:, None], 1e-12)
            sp = SimParams(**{k: float(v.detach()) for k, v in x.items()})
            rng = np.random.default_rng(np.random.SeedSequence([noise.seed, 0x7A11, lv, len(P)]))
            ws = _trails(rng, e, direc, length, inc, isg, sp, float(d.detach()))
            w = torch.as_tensor(ws, dtype=w.dtype) + (w - w.detach())
        return rasterise_level(pores, depth, edges, w, x, d, size)

    def forward(self, z: torch.Tensor, noise: GeneratorNoise, size: int = 128) -> torch.Tensor:
        z = torch.as_tensor(z)
        dtype = noise.white.dtype
        x = _p(unit_to_real(z.to(dtype)))
        depth = torch.zeros((size, size), dtype=dtype)
        for lv in range(LEVELS):
            depth = depth + (0.5**lv) * self.level_depth(x, noise, lv, size)
        h = -depth
        return h + 0.25 * x["noise_strength"] * bandpass_noise(
            noise.white, size, x["noise_frequency"]
        )


def rasterise_graphs(graphs: list, params: SimParams, white: np.ndarray, size: int) -> torch.Tensor:
    """The simulator's map rebuilt in torch from its own graphs (`level_graphs`) and noise field
    (float64): equals `simulate` (a check of the torch rasterisation)."""
    x = _p(torch.as_tensor(params.to_vector(), dtype=torch.float64))
    depth = torch.zeros((size, size), dtype=torch.float64)
    for lv, g in enumerate(graphs):
        depth = depth + (0.5**lv) * rasterise_level(
            torch.as_tensor(g["pores"]),
            torch.as_tensor(g["depth"]),
            torch.as_tensor(g["edges"], dtype=torch.long),
            torch.as_tensor(g["weight"]),
            x,
            g["d"],
            size,
        )
    h = -depth
    if params.noise_strength > 0:
        n = bandpass_noise(
            torch.as_tensor(white, dtype=torch.float64), size, params.noise_frequency
        )
        h = h + 0.25 * params.noise_strength * n
    return h


# --------------------------------------------------------------------------------- training
def edge_training_data(cfg: GeneratorConfig, progress=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(features (N, F), weights (N,)) from the simulator's trails at `param_samples` random
    parameter draws (both levels; `edges_per_level` random edges kept per draw and level)."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x7EA1]))
    feats, ws = [], []
    it = range(cfg.param_samples)
    if progress is not None:
        it = progress(it)
    with torch.no_grad():
        for k in it:
            p = random_params(rng)
            x = _p(torch.as_tensor(p.to_vector(), dtype=torch.float64))
            for g in level_graphs(p, seed=int(rng.integers(2**31)), levels=LEVELS):
                f = edge_features(
                    torch.as_tensor(g["pores"]),
                    torch.as_tensor(g["edges"], dtype=torch.long),
                    g["incidence"],
                    _signs(g),
                    x,
                    g["d"],
                )
                m = len(f)
                sel = rng.choice(m, size=min(m, cfg.edges_per_level), replace=False)
                feats.append(f[sel].float())
                ws.append(torch.as_tensor(g["weight"][sel], dtype=torch.float32))
    return torch.cat(feats), torch.cat(ws)


def _signs(g: dict) -> np.ndarray:
    """Incidence signs (+1: the node is the edge's first end) of a `level_graph` dict."""
    inc, e = g["incidence"], g["edges"]
    safe = np.where(inc >= 0, inc, 0)
    node = np.arange(inc.shape[0])[:, None]
    return np.where(inc >= 0, np.where(e[safe, 0] == node, 1.0, -1.0), 0.0)


def train_edge_model(feats, ws, cfg: GeneratorConfig, progress=None) -> tuple[EdgeModel, dict]:
    """Quantile (pinball) regression of the edge weights; returns (model, {"loss": ...})."""
    torch.manual_seed(cfg.seed)
    model = EdgeModel(cfg.hidden)
    model.mu.copy_(feats.mean(0))
    model.sd.copy_(feats.std(0).clamp_min(1e-6))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps))
    )
    g = torch.Generator().manual_seed(cfg.seed + 1)
    n = len(ws)
    losses = []
    it = range(cfg.steps)
    if progress is not None:
        it = progress(it)
    for _ in it:
        idx = torch.randint(0, n, (cfg.batch,), generator=g)
        u = torch.rand(cfg.batch, generator=g)
        y = model.raw(feats[idx], u)
        err = ws[idx] - y
        loss = torch.maximum(u * err, (u - 1.0) * err).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    model.eval()
    return model, {"final_pinball_loss": float(np.mean(losses[-100:]))}


# ------------------------------------------------------------------------- texture test
def standardised_map(h: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """A height map made positive for the texture loss: (h - mean(ref)) / std(ref) + 4."""
    return (h - ref.mean()) / ref.std().clamp_min(1e-12) + 4.0


def texture_test(
    G: Generator,
    n: int = 16,
    size: int = 128,
    seed: int = 12345,
    light=(0.8, 0.0, 1.5),
    side: float = 0.6,
    height_scale: float = 0.004,
) -> dict:
    """Texture loss between G's maps and the simulator's at the same parameters vs between two
    simulator seeds, over `n` held-out random parameter draws, in two domains: the analytic
    Lambert shading under `light` ("shading") and the standardised maps ("map"). `maps_pass`:
    G's mean is no larger than the simulator's on the maps (the issue's test); `passes`: in both
    domains (stricter: the shading as well)."""
    from drlab.losses.texture import texture_loss
    from drlab.scenes.skin_patch import analytic_shading

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E57]))
    rows = []
    with torch.no_grad():
        for k in range(n):
            p = random_params(rng)
            s1, s2, s3 = (int(v) for v in rng.integers(2**31, size=3))
            a = torch.as_tensor(simulate(p, size, seed=s1))
            b = torch.as_tensor(simulate(p, size, seed=s2))
            g = G(torch.as_tensor(p.to_unit()), GeneratorNoise(s3), size).float()
            sh = [analytic_shading(m, light, side, height_scale) for m in (a, b, g)]
            rows.append(
                {
                    "shading_sim_vs_sim": float(texture_loss(sh[1], sh[0])),
                    "shading_G_vs_sim": float(texture_loss(sh[2], sh[0])),
                    "map_sim_vs_sim": float(
                        texture_loss(standardised_map(b, a), standardised_map(a, a))
                    ),
                    "map_G_vs_sim": float(
                        texture_loss(standardised_map(g, a), standardised_map(a, a))
                    ),
                }
            )
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out.update({f"{k}_median": float(np.median([r[k] for r in rows])) for k in rows[0]})
    for dom in ("shading", "map"):  # paired difference and its standard error
        dd = np.array([r[f"{dom}_G_vs_sim"] - r[f"{dom}_sim_vs_sim"] for r in rows])
        out[f"{dom}_difference"] = float(dd.mean())
        out[f"{dom}_difference_se"] = (
            float(dd.std(ddof=1) / np.sqrt(len(dd))) if len(dd) > 1 else None
        )
    out["maps_pass"] = bool(out["map_G_vs_sim"] <= out["map_sim_vs_sim"])
    out["passes"] = out["maps_pass"] and bool(out["shading_G_vs_sim"] <= out["shading_sim_vs_sim"])
    se = [out[f"{d}_difference_se"] or 0.0 for d in ("shading", "map")]
    out["within_2se"] = bool(
        out["shading_difference"] <= 2 * se[0] and out["map_difference"] <= 2 * se[1]
    )
    out["n"] = int(n)
    out["size"] = int(size)
    return out


# ------------------------------------------------------------------------------- building
def _off(progress):
    """tqdm's `disable`: None (auto: only on a terminal), or not progress."""
    return None if progress is None else not progress


def finetune_edge_model(G: Generator, db, cfg: GeneratorConfig, progress=None) -> dict:
    """Texture-loss fine-tuning of G's edge model on the database: for a random entry i and a
    random light, G(z_i, fresh noise) is compared with the entry's simulated map by the
    texture loss of their analytic shadings + `finetune_map_weight` x that of the standardised
    maps (the statistics the texture test and the fits compare). The pinball regression fits
    each edge's weight distribution on its own; this corrects what independent edges miss
    (chains, the spatial arrangement of strong wrinkles). Returns {"final_finetune_loss"}."""
    from drlab.losses.texture import texture_loss
    from drlab.runs.wrinkles.regressor import random_lights
    from drlab.scenes.skin_patch import analytic_shading

    em = G.edge_model
    em.train()
    opt = torch.optim.Adam(em.parameters(), lr=cfg.finetune_lr)
    g = torch.Generator().manual_seed(cfg.seed + 2)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xF17E]))
    losses = []
    it = range(cfg.finetune_steps)
    if progress is not None:
        it = progress(it)
    for _ in it:
        loss = 0.0
        for _ in range(cfg.finetune_batch):
            i = int(rng.integers(len(db)))
            ref = torch.as_tensor(np.asarray(db.maps[i], np.float32))
            light = random_lights(g, 1, canonical=False)[0]
            noise = GeneratorNoise(int(rng.integers(1 << 30)))
            h = G(torch.as_tensor(db.z[i]), noise, ref.shape[-1])
            t = texture_loss(analytic_shading(h, light), analytic_shading(ref, light))
            t = t + cfg.finetune_map_weight * texture_loss(
                standardised_map(h, ref), standardised_map(ref, ref)
            )
            loss = loss + t / cfg.finetune_batch
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    em.eval()
    return {"final_finetune_loss": float(np.mean(losses[-100:])) if losses else None}


def config_hash(cfg: GeneratorConfig, db_hash: Optional[str] = None) -> str:
    g = asdict(cfg)
    g.pop("trails")  # chosen at load time; the build tests both
    from drlab.losses.texture import BANK_VERSION

    d = {"generator": g, "version": 5, "features": N_FEATURES, "jitter": JITTER}
    d["numerics"] = numerics.signature(threads=False)  # one torch thread (build.py)
    if cfg.finetune_steps > 0:  # fine-tuned on the database by the texture loss
        d["database"] = db_hash
        d["texture_bank"] = BANK_VERSION  # (bank 1, before stop 48, had no key)
    blob = json.dumps(d, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_generator(
    cfg: GeneratorConfig,
    size: int = 128,
    cache=None,
    log=print,
    progress=None,
    db=None,
    db_hash: Optional[str] = None,
) -> tuple:
    """The trained generator for `cfg` (from the cache when present) and its build info
    {"seconds", "cached", "texture_test", ...}: pinball regression of the edge model on the
    simulator's trails, then (`finetune_steps` > 0) texture-loss fine-tuning on the database
    `db` (its hash `db_hash` is part of the cache key)."""
    from drlab.runs.wrinkles.database import cache_dir, load_blob, save_blob

    d = cache_dir() if cache is None else cache
    path = d / f"generator-{config_hash(cfg, db_hash)}-{size}.pt"
    blob = load_blob(path)
    if blob is not None:
        em = EdgeModel(blob["hidden"])
        em.load_state_dict(blob["state"])
        em.eval()
        return Generator(em, cfg.trails), dict(blob["info"], cached=True, path=str(path))
    from tqdm import tqdm

    t0 = time.time()
    log(f"generator: simulating trails at {cfg.param_samples} parameter draws")
    feats, ws = edge_training_data(
        cfg,
        progress=lambda it: tqdm(it, desc="generator data", leave=False, disable=_off(progress)),
    )
    t1 = time.time()
    em, tinfo = train_edge_model(
        feats,
        ws,
        cfg,
        progress=lambda it: tqdm(it, desc="generator fit", leave=False, disable=_off(progress)),
    )
    G = Generator(em)
    if cfg.finetune_steps > 0:
        if db is None:
            raise ValueError("generator fine-tuning needs the database")
        log(f"generator: texture-loss fine-tuning ({cfg.finetune_steps} steps)")
        bar = lambda it: tqdm(it, desc="generator finetune", leave=False, disable=_off(progress))  # noqa: E731
        tinfo.update(finetune_edge_model(G, db, cfg, progress=bar))
    t2 = time.time()
    log(f"generator: texture-statistics test on {cfg.test_params} held-out draws")
    test = texture_test(G, cfg.test_params, size, seed=cfg.seed + 999)
    test_sim = texture_test(Generator(em, "simulator"), cfg.test_params, size, seed=cfg.seed + 999)
    info = {
        "seconds": time.time() - t0,
        "data_seconds": t1 - t0,
        "train_seconds": t2 - t1,
        "test_seconds": time.time() - t2,
        "edges": int(len(ws)),
        **tinfo,
        "texture_test": test,
        "texture_test_simulator_trails": test_sim,
        "config": asdict(cfg),
    }
    save_blob(path, {"hidden": em.hidden, "state": em.state_dict(), "info": info})
    return Generator(em, cfg.trails), dict(info, cached=False, path=str(path))


__all__ = [
    "Generator",
    "GeneratorConfig",
    "GeneratorNoise",
    "EdgeModel",
    "N_PARAMS",
    "build_generator",
    "texture_test",
    "unit_to_real",
]
