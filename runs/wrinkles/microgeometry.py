"""Procedural skin micro-geometry: pores and wrinkles from a weighted pore graph.

A re-implementation, from the published description only, of the graph-based simulation of
Weiss et al. 2023 ("Graph-based synthesis for skin micro wrinkles") restricted to the 11
parameters that "Stylize My Wrinkles" (seed section B.1) fits:

====================  ==============================================  ==================
name                  meaning                                         range
====================  ==============================================  ==================
pore_distance         mean pore spacing, fraction of the patch side    [0.03, 0.2]
orient_u, orient_v    wrinkle orientation: angle atan2(v, u),         u^2 + v^2 <= 1
                      uniform strength 1 - sqrt(u^2 + v^2)
noise_strength        amplitude of band-pass noise (depth units)       [0, 1]
noise_frequency       centre frequency of the noise, cycles per patch  [2, 32]
pore_width            pore radius (Gaussian sigma) / pore_distance     [0.05, 0.5]
wrinkle_width         wrinkle half-width (sigma) / pore_distance       [0.02, 0.3]
pore_blend            0: depth = max(pores, wrinkles); 1: their sum    [0, 1]
pore_skew             pore elongation along the wrinkle orientation    [0, 1]
continuation          walker preference for going straight on          [0, 1]
distance_exponent     walker penalty length^-p on long edges           [0, 4]
====================  ==============================================  ==================

Algorithm per level (periodic unit square, so maps tile):
1. pores on a jittered grid of spacing `pore_distance` (Poisson-disk-like), random depth;
2. candidate wrinkles = edges to the 8 nearest pores (periodic distance);
3. trail formation: one walker per pore and iteration takes `STEPS` steps, choosing an incident
   edge with probability ~ orientation preference * length^-p * continuation term *
   (1 + current weight) (reinforcement); weights deposit and decay between iterations;
4. rasterisation: edges are splatted as lines with their weight, blurred by a Gaussian of
   sigma `wrinkle_width * pore_distance` (peak depth = weight); pores are splatted and blurred by
   an anisotropic Gaussian (elongated by `pore_skew` along the wrinkle orientation);
   depth = (1 - blend) * max(P, W) + blend * (P + W).
Level 2 repeats this at half the pore distance with half the depth. Band-pass noise is added
once. The height is `-depth` (dents), in "depth units" (a scene scales it to world units).

Everything is vectorised numpy; deterministic per `seed`; not differentiable.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from drlab.framework.errors import DrlabInputError

PARAM_NAMES = (
    "pore_distance",
    "orient_u",
    "orient_v",
    "noise_strength",
    "noise_frequency",
    "pore_width",
    "wrinkle_width",
    "pore_blend",
    "pore_skew",
    "continuation",
    "distance_exponent",
)
RANGES = {
    "pore_distance": (0.03, 0.2),
    "orient_u": (-1.0, 1.0),
    "orient_v": (-1.0, 1.0),
    "noise_strength": (0.0, 1.0),
    "noise_frequency": (2.0, 32.0),
    "pore_width": (0.05, 0.5),
    "wrinkle_width": (0.02, 0.3),
    "pore_blend": (0.0, 1.0),
    "pore_skew": (0.0, 1.0),
    "continuation": (0.0, 1.0),
    "distance_exponent": (0.0, 4.0),
}
N_PARAMS = len(PARAM_NAMES)
KNN = 8
ITERATIONS = 6
STEPS = 8
DECAY = 0.75


@dataclass
class SimParams:
    """The 11 fitted simulation parameters (see module docstring for units and ranges)."""

    pore_distance: float = 0.08
    orient_u: float = 0.5
    orient_v: float = 0.0
    noise_strength: float = 0.2
    noise_frequency: float = 8.0
    pore_width: float = 0.15
    wrinkle_width: float = 0.08
    pore_blend: float = 0.5
    pore_skew: float = 0.2
    continuation: float = 0.6
    distance_exponent: float = 1.0

    # ----- derived -----
    @property
    def angle(self) -> float:
        """Primary wrinkle orientation alpha_theta = atan2(v, u), radians."""
        return math.atan2(self.orient_v, self.orient_u)

    @property
    def uniform_strength(self) -> float:
        """alpha_s = 1 - sqrt(u^2 + v^2): 1 = no preferred orientation."""
        return 1.0 - math.hypot(self.orient_u, self.orient_v)

    def validate(self) -> "SimParams":
        for name in PARAM_NAMES:
            val = getattr(self, name)
            try:
                val = float(val)
            except (TypeError, ValueError):
                raise DrlabInputError(
                    f"simulation parameter {name}={val!r} is not a number"
                ) from None
            if not math.isfinite(val):
                raise DrlabInputError(f"simulation parameter {name}={val} is not finite")
            lo, hi = RANGES[name]
            if not (lo - 1e-9 <= val <= hi + 1e-9):
                raise DrlabInputError(
                    f"simulation parameter {name}={val:g} outside [{lo:g}, {hi:g}]"
                )
            setattr(self, name, val)
        r = math.hypot(self.orient_u, self.orient_v)
        if r > 1.0 + 1e-6:
            raise DrlabInputError(
                f"orientation (orient_u, orient_v)=({self.orient_u:g}, {self.orient_v:g}) has "
                f"norm {r:.4g} > 1 (need u^2 + v^2 <= 1)"
            )
        return self

    # ----- vector forms -----
    def to_vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=np.float64)

    @classmethod
    def from_vector(cls, x) -> "SimParams":
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size != N_PARAMS:
            raise DrlabInputError(f"expected {N_PARAMS} simulation parameters, got {x.size}")
        return cls(**{n: float(v) for n, v in zip(PARAM_NAMES, x)}).validate()

    def to_unit(self) -> np.ndarray:
        """Map to the unit cube [0, 1]^11 (affine per parameter)."""
        lo = np.array([RANGES[n][0] for n in PARAM_NAMES])
        hi = np.array([RANGES[n][1] for n in PARAM_NAMES])
        return (self.to_vector() - lo) / (hi - lo)

    @classmethod
    def from_unit(cls, z) -> "SimParams":
        """Inverse of `to_unit`; values are clipped to [0, 1] and (u, v) projected onto the disk."""
        z = np.clip(np.asarray(z, dtype=np.float64).reshape(-1), 0.0, 1.0)
        if z.size != N_PARAMS:
            raise DrlabInputError(f"expected {N_PARAMS} unit parameters, got {z.size}")
        lo = np.array([RANGES[n][0] for n in PARAM_NAMES])
        hi = np.array([RANGES[n][1] for n in PARAM_NAMES])
        x = lo + z * (hi - lo)
        r = math.hypot(x[1], x[2])
        if r > 1.0:
            x[1] /= r
            x[2] /= r
        return cls.from_vector(x)

    def as_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


def random_params(rng: np.random.Generator) -> SimParams:
    """Uniform sample of the parameter box; (u, v) uniform on the unit disk."""
    vals = {}
    for n in PARAM_NAMES:
        lo, hi = RANGES[n]
        vals[n] = float(rng.uniform(lo, hi))
    r = math.sqrt(rng.uniform())
    a = rng.uniform(-math.pi, math.pi)
    vals["orient_u"], vals["orient_v"] = r * math.cos(a), r * math.sin(a)
    return SimParams(**vals).validate()


# ----------------------------------------------------------------------------------------------
def _wrap(d: np.ndarray) -> np.ndarray:
    return d - np.round(d)


def _splat(pos: np.ndarray, w: np.ndarray, size: int) -> np.ndarray:
    """Bilinear splat of weights at positions in [0,1)^2 ((x, y) = (col, row) / size) onto a
    periodic size x size grid whose pixel centres are at (i + 0.5) / size."""
    p = pos * size - 0.5
    i0 = np.floor(p).astype(np.int64)
    f = p - i0
    img = np.zeros(size * size)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        cx = (i0[:, 0] + dx) % size
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            cy = (i0[:, 1] + dy) % size
            img += np.bincount(cy * size + cx, weights=w * wx * wy, minlength=size * size)
    return img.reshape(size, size)


def fourier_resample(spec: np.ndarray, size: int) -> np.ndarray:
    """The (base, base) spectrum `spec` (np.fft.fft2 layout) cropped or zero-padded to
    (size, size) around frequency 0 and rescaled, so that ifft2 of the result samples the same
    field on a size x size grid."""
    base = spec.shape[0]
    if size == base:
        return spec
    sh = np.fft.fftshift(spec)
    out = np.zeros((size, size), dtype=complex)
    m = min(size, base)
    so, bo = (size - m) // 2, (base - m) // 2
    out[so : so + m, so : so + m] = sh[bo : bo + m, bo : bo + m]
    return np.fft.ifftshift(out) * (size / base) ** 2


def _freqs(size: int):
    k = np.fft.fftfreq(size) * size  # cycles per patch
    return k[None, :], k[:, None]  # kx (cols), ky (rows)


def _gauss_filter(img: np.ndarray, sx: float, sy: float = None, angle: float = 0.0) -> np.ndarray:
    """Periodic (anisotropic) Gaussian blur; sigmas in patch units, major axis at `angle`."""
    size = img.shape[0]
    sy = sx if sy is None else sy
    kx, ky = _freqs(size)
    # rotate frequencies into the kernel frame (y of the image points down: angle measured with
    # +y up, so flip ky)
    c, s = math.cos(angle), math.sin(angle)
    ka = kx * c - ky * s
    kb = kx * s + ky * c
    tf = np.exp(-2.0 * math.pi**2 * ((sx * ka) ** 2 + (sy * kb) ** 2))
    return np.real(np.fft.ifft2(np.fft.fft2(img) * tf))


def _bandpass_noise(
    rng: np.random.Generator, size: int, freq: float, base: int = 256
) -> np.ndarray:
    """Unit-variance band-pass noise around `freq` cycles/patch, drawn on a fixed `base` grid
    and Fourier-resampled, so the same seed gives the same field at any resolution."""
    kx, ky = _freqs(base)
    kr = np.sqrt(kx**2 + ky**2)
    bw = max(freq * 0.5, 1.0)
    tf = np.exp(-0.5 * ((kr - freq) / bw) ** 2)
    tf[0, 0] = 0.0
    spec = np.fft.fft2(rng.standard_normal((base, base))) * tf
    n = np.real(np.fft.ifft2(fourier_resample(spec, size)))
    sd = np.sqrt(np.sum(tf**2)) / base  # analytic std of the base field
    return n / sd if sd > 0 else n


def _graph(pores: np.ndarray):
    """Undirected kNN edges (periodic) and a padded incidence table."""
    n = len(pores)
    k = min(KNN, n - 1)
    tree = cKDTree(pores, boxsize=1.0)
    _, nbr = tree.query(pores, k=k + 1)
    nbr = nbr[:, 1:]
    i = np.repeat(np.arange(n), k)
    j = nbr.reshape(-1)
    a, b = np.minimum(i, j), np.maximum(i, j)
    edges = np.unique(np.stack([a, b], 1), axis=0)
    vec = _wrap(pores[edges[:, 1]] - pores[edges[:, 0]])
    length = np.linalg.norm(vec, axis=1)
    direc = vec / np.maximum(length[:, None], 1e-12)
    # incidence: node -> (edge, sign) padded
    node = np.concatenate([edges[:, 0], edges[:, 1]])
    eid = np.concatenate([np.arange(len(edges))] * 2)
    sgn = np.concatenate([np.ones(len(edges)), -np.ones(len(edges))])
    order = np.argsort(node, kind="stable")
    node, eid, sgn = node[order], eid[order], sgn[order]
    counts = np.bincount(node, minlength=n)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(node)) - start[node]
    kmax = counts.max()
    inc = -np.ones((n, kmax), dtype=np.int64)
    isg = np.zeros((n, kmax))
    inc[node, slot] = eid
    isg[node, slot] = sgn
    return edges, direc, length, inc, isg


def _trails(rng, edges, direc, length, inc, isg, p: SimParams, d: float) -> np.ndarray:
    """Edge weights in [0, 1] from the walker-based trail formation."""
    n = inc.shape[0]
    theta = p.angle
    s = 1.0 - p.uniform_strength
    ang = np.arctan2(-direc[:, 1], direc[:, 0])  # +y up in the image convention
    orient = (1.0 - s) + s * np.abs(np.cos(ang - theta)) ** 8
    lpen = (length / d) ** (-p.distance_exponent)
    base = orient * lpen
    valid = inc >= 0
    inc_safe = np.where(valid, inc, 0)
    other = np.where(isg > 0, edges[inc_safe, 1], edges[inc_safe, 0])
    step_dir = direc[inc_safe] * isg[..., None]  # (n, kmax, 2), from node outwards
    w = np.zeros(len(edges))
    c = p.continuation
    for _ in range(ITERATIONS):
        cur = np.arange(n)
        prev = np.zeros((n, 2))
        prev_e = -np.ones(n, dtype=np.int64)
        for t in range(STEPS):
            e = inc_safe[cur]  # (n, kmax)
            sd = step_dir[cur]
            cosang = np.einsum("nkc,nc->nk", sd, prev)
            if t == 0:
                cont = np.ones_like(cosang)
            else:
                cont = (1.0 - c) + c * np.maximum(cosang, 0.0) ** 4
            score = base[e] * cont * (1.0 + w[e]) * valid[cur]
            score = np.where(e == prev_e[:, None], score * 0.02, score)
            cdf = np.cumsum(score, axis=1)
            tot = cdf[:, -1:]
            u = rng.uniform(size=(n, 1)) * tot
            k = np.minimum((cdf < u).sum(axis=1), inc.shape[1] - 1)
            chosen = e[np.arange(n), k]
            np.add.at(w, chosen, 1.0)
            prev = sd[np.arange(n), k]
            prev_e = chosen
            cur = other[cur, k]
        w *= DECAY
    q = np.quantile(w, 0.97) if len(w) else 1.0
    w = np.clip(w / max(q, 1e-12), 0.0, 1.0)
    w = np.where(w > 0.15, w, 0.0) ** 1.5
    return w


def level_graph(rng: np.random.Generator, p: SimParams, d: float) -> dict:
    """Pores and trail-weighted wrinkle edges of one level (steps 1-3 of the module docstring).

    Returns {"pores" (n, 2) in [0, 1)^2 as (x, y) = (col, row) / size, "depth" (n,),
    "edges" (m, 2) pore indices, "direc" (m, 2) unit vectors, "length" (m,),
    "weight" (m,) in [0, 1]} for all candidate edges (weight 0 where no wrinkle formed)."""
    n_side = max(3, int(round(1.0 / d)))
    cell = 1.0 / n_side
    gy, gx = np.mgrid[0:n_side, 0:n_side]
    grid = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    pores = np.mod((grid + 0.5 + 0.8 * (rng.uniform(size=grid.shape) - 0.5)) * cell, 1.0)
    pdepth = rng.uniform(0.5, 1.0, size=len(pores))
    edges, direc, length, inc, isg = _graph(pores)
    w = _trails(rng, edges, direc, length, inc, isg, p, d)
    return {
        "pores": pores,
        "depth": pdepth,
        "edges": edges,
        "direc": direc,
        "length": length,
        "weight": w,
        "incidence": inc,
    }


def _level(rng: np.random.Generator, p: SimParams, d: float, size: int) -> np.ndarray:
    g = level_graph(rng, p, d)
    pores, pdepth = g["pores"], g["depth"]
    keep = g["weight"] > 0
    edges, direc, length, w = (g[k][keep] for k in ("edges", "direc", "length", "weight"))
    # wrinkles: sample along edges (~2 samples per pixel)
    px = 1.0 / size
    m = max(2, int(math.ceil(length.max() / px * 2.0)) + 1) if len(edges) else 2
    t = (np.arange(m) + 0.5) / m
    starts = pores[edges[:, 0]]
    pts = starts[:, None, :] + t[None, :, None] * (direc * length[:, None])[:, None, :]
    dens = (w * length / m)[:, None] * np.ones((1, m))
    lines = (
        _splat(np.mod(pts.reshape(-1, 2), 1.0), dens.reshape(-1), size) * size * size
    )  # mass per area
    sw = p.wrinkle_width * d
    wr = _gauss_filter(lines, sw) * math.sqrt(2 * math.pi) * sw
    # pores: anisotropic Gaussians, area-preserving elongation along the orientation
    sp = p.pore_width * d
    aspect = 1.0 + 3.0 * p.pore_skew * (1.0 - p.uniform_strength)
    pimg = _splat(pores, pdepth, size) * size * size
    pr = _gauss_filter(pimg, sp * math.sqrt(aspect), sp / math.sqrt(aspect), p.angle)
    pr = pr * 2 * math.pi * sp * sp
    b = p.pore_blend
    return (1.0 - b) * np.maximum(pr, wr) + b * (pr + wr)


def level_rngs(seed: int, levels: int) -> list:
    """The `levels + 1` generators of `simulate` (one per level, the last for the noise)."""
    ss = np.random.SeedSequence(int(seed))
    return [np.random.default_rng(s) for s in ss.spawn(levels + 1)]


def level_graphs(params: SimParams, seed: int = 0, levels: int = 2) -> list:
    """The graphs (`level_graph`) that `simulate(params, seed=seed, levels=levels)` rasterises,
    each with its pore distance "d"; deterministic per seed and independent of the size."""
    params = SimParams(**asdict(params)).validate()
    rngs = level_rngs(seed, levels)
    out = []
    for lv in range(levels):
        d = params.pore_distance * 0.5**lv
        g = level_graph(rngs[lv], params, d)
        g["d"] = d
        out.append(g)
    return out


def simulate(params: SimParams, size: int = 256, seed: int = 0, levels: int = 2) -> np.ndarray:
    """Height map (size, size) float32, dents negative, in depth units (about [-2, 0.5]).

    Row 0 is the top of the patch (+y), column 0 its left (-x). Deterministic per `seed`;
    the geometry does not depend on `size` (256 and 512 give the same map at two resolutions).
    """
    if not isinstance(params, SimParams):
        raise DrlabInputError(f"params must be SimParams, got {type(params).__name__}")
    params = SimParams(**asdict(params)).validate()
    if int(size) != size or size < 16 or size > 4096:
        raise DrlabInputError(f"simulation size {size!r} must be an integer in [16, 4096]")
    if levels not in (1, 2, 3):
        raise DrlabInputError(f"levels={levels!r} must be 1, 2 or 3")
    size = int(size)
    rngs = level_rngs(seed, levels)
    depth = np.zeros((size, size))
    d = params.pore_distance
    for lv in range(levels):
        depth += (0.5**lv) * _level(rngs[lv], params, d * 0.5**lv, size)
    h = -depth
    if params.noise_strength > 0:
        h = h + 0.25 * params.noise_strength * _bandpass_noise(
            rngs[-1], size, params.noise_frequency
        )
    return h.astype(np.float32)
