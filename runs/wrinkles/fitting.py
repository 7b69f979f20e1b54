"""Fitting the 11 micro-geometry parameters by re-rendered shading.

Objective (`ShadingObjective`): simulate the patch with parameters z (unit cube, see
`SimParams.from_unit`), render it under the same point light(s) as the target, and compare
with the target shading: texture loss over the weight-free filter bank
(losses.texture) + `mse_weight` x shading MSE, averaged over lights. The simulation seed of the
fit differs from the target's (a held-out realisation), so only statistics can match.

Methods, all with an evaluation budget (one evaluation = one simulation + renders + loss):
- `pso`: global-best particle swarm (the baseline of Weiss et al. 2023), inertia 0.72,
  c1 = c2 = 1.49, positions clamped to the cube;
- `cmaes`: CMA-ES (`cma` package) with box bounds [0, 1], started at the cube centre;
- `database_pso`: the same PSO, but the swarm starts at the `popsize` database entries
  (see below) with the smallest texture loss against the target instead of uniformly at random;
- `database_cmaes`: a nearest-neighbour initialiser in the spirit of seed B.1's classifier:
  an offline database of synthetic patches rendered under the same lights stores the raw
  filter-bank statistics of each render; the target's texture loss against every entry is
  computed from those statistics alone (no rendering); the `n_candidates` best entries are
  evaluated (counted in the budget) and CMA-ES starts from the log-rank-weighted mean and
  per-coordinate spread of the 15 best entries with the rest of the budget. The database is
  built once per light set and shared by all targets;
  its renders are not counted in a fit's budget (like B.1's 50k-map database) and are reported
  separately. (`ParamRegressor`, a ridge regressor on texture statistics, is kept as a
  simpler alternative initialiser.)
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import N_PARAMS, SimParams, random_params, simulate

METHODS = ("pso", "cmaes", "database_cmaes", "database_pso")


@contextlib.contextmanager
def torch_threads(n: int = 1):
    """Temporarily set torch's intra-op threads: with Dr.Jit's pool busy on the same cores,
    one torch thread is many times faster for the small convolutions of the loss."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def param_error(z_fit, z_true) -> float:
    """Mean absolute error in the unit cube over the 11 parameters. The orientation (u, v)
    and (-u, -v) describe the same line field (angles are modulo pi), so the smaller of the
    two (u, v) errors is used."""
    a = np.asarray(SimParams.from_unit(z_fit).to_unit())
    b = np.asarray(SimParams.from_unit(z_true).to_unit())
    d = np.abs(a - b)
    flipped = np.abs((1.0 - a[1:3]) - b[1:3])  # u -> -u maps unit x -> 1 - x
    if flipped.sum() < d[1:3].sum():
        d[1:3] = flipped
    return float(d.mean())


class ShadingObjective:
    """f(z) for z in [0, 1]^11; counts evaluations and keeps the best point."""

    def __init__(
        self,
        patch,
        lights: Sequence,
        targets: Sequence,
        sim_seed: int = 1,
        spp: int = 4,
        render_seed: int = 0,
        mse_weight: float = 0.01,
        kind: str = "both",
        levels: int = 2,
    ):
        from drlab.losses.texture import TextureTarget

        if len(lights) != len(targets) or not lights:
            raise DrlabInputError(f"{len(targets)} target images for {len(lights)} lights")
        self.patch, self.lights = patch, [np.asarray(l, np.float64) for l in lights]
        self.targets = [torch.as_tensor(t, dtype=torch.float32) for t in targets]
        self.tex = [TextureTarget(t, kind=kind) for t in self.targets]
        self.sim_seed, self.spp, self.render_seed = int(sim_seed), int(spp), int(render_seed)
        self.mse_weight, self.levels = float(mse_weight), int(levels)
        self.evaluations = 0
        self.best = (math.inf, None)
        self.history: list = []

    def render(self, params: SimParams, seed: Optional[int] = None) -> list:
        h = simulate(
            params,
            self.patch.size,
            seed=self.sim_seed if seed is None else seed,
            levels=self.levels,
        )
        with torch.no_grad():
            return [
                self.patch.render(h, light_pos=l, spp=self.spp, seed=self.render_seed)
                for l in self.lights
            ]

    def components(self, params: SimParams, seed: Optional[int] = None) -> dict:
        from drlab.losses.texture import shading_mse

        imgs = self.render(params, seed)
        with torch.no_grad():
            tl = float(np.mean([t.loss(i) for t, i in zip(self.tex, imgs)]))
            mse = float(np.mean([shading_mse(i, t) for i, t in zip(imgs, self.targets)]))
        return {
            "texture_loss": tl,
            "shading_mse": mse,
            "total": tl + self.mse_weight * mse,
            "images": imgs,
        }

    def __call__(self, z) -> float:
        z = np.clip(np.asarray(z, np.float64), 0.0, 1.0)
        c = self.components(SimParams.from_unit(z))
        f = c["total"]
        self.evaluations += 1
        if f < self.best[0]:
            self.best = (f, z.copy())
        self.history.append(self.best[0])
        return f


def shading_targets(
    patch, height, lights, seed: int = 0, height_scale: Optional[float] = None
) -> list:
    """Target images for a fit from a displacement map (numpy/torch (H, W), a path to an EXR
    file (channels averaged), or a photometric-stereo reconstruction in world units with
    `height_scale`
    set to 1 / patch.height_scale): the map rendered under each light."""
    if isinstance(height, (str, bytes)) or hasattr(height, "__fspath__"):
        from drlab.framework.imaging.files import read_exr

        img = np.asarray(read_exr(height)[0], np.float32)
        height = img.mean(-1) if img.ndim == 3 else img
    h = np.asarray(height, np.float32)
    if height_scale is not None:
        h = h * float(height_scale)
    if h.shape != (patch.size, patch.size):
        raise DrlabInputError(f"target displacement map {h.shape} != patch size {patch.size}")
    with torch.no_grad():
        return [patch.render(h, light_pos=l, seed=seed) for l in lights]


@dataclass
class FitResult:
    method: str
    z: np.ndarray
    loss: float
    evaluations: int
    seconds: float
    history: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    @property
    def params(self) -> SimParams:
        return SimParams.from_unit(self.z)


def pso(
    f: Callable,
    budget: int,
    dim: int = N_PARAMS,
    swarm: int = 10,
    seed: int = 0,
    x0=None,
    w: float = 0.72,
    c1: float = 1.49,
    c2: float = 1.49,
) -> tuple[np.ndarray, float]:
    """x0: None, one start point (particle 0) or (k, dim) start points (particles 0..k-1)."""
    """Global-best PSO in [0, 1]^dim with at most `budget` evaluations of f."""
    if budget < 1:
        raise DrlabInputError(f"PSO budget {budget} must be >= 1")
    rng = np.random.default_rng(seed)
    swarm = max(1, min(swarm, budget))
    x = rng.uniform(size=(swarm, dim))
    if x0 is not None:
        x0 = np.atleast_2d(np.clip(np.asarray(x0, np.float64), 0, 1))[:swarm]
        x[: len(x0)] = x0
    v = rng.uniform(-0.1, 0.1, size=(swarm, dim))
    pbest, pval = x.copy(), np.full(swarm, np.inf)
    g, gval = x[0].copy(), np.inf
    used = 0
    while used < budget:
        for i in range(swarm):
            if used >= budget:
                break
            fx = f(x[i])
            used += 1
            if fx < pval[i]:
                pval[i], pbest[i] = fx, x[i].copy()
            if fx < gval:
                gval, g = fx, x[i].copy()
        r1, r2 = rng.uniform(size=(2, swarm, dim))
        v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (g[None] - x)
        v = np.clip(v, -0.3, 0.3)
        x = x + v
        out = (x < 0) | (x > 1)
        v[out] *= -0.5
        x = np.clip(x, 0.0, 1.0)
    return g, float(gval)


def cmaes(
    f: Callable,
    budget: int,
    dim: int = N_PARAMS,
    x0=None,
    sigma0: float = 0.3,
    popsize: int = 10,
    seed: int = 0,
    stds=None,
) -> tuple[np.ndarray, float]:
    """CMA-ES (package `cma`) in [0, 1]^dim; full generations only, so <= `budget` evaluations."""
    import cma

    if budget < popsize:
        raise DrlabInputError(f"CMA-ES budget {budget} is smaller than the population {popsize}")
    x0 = np.full(dim, 0.5) if x0 is None else np.clip(np.asarray(x0, np.float64), 0.02, 0.98)
    es = cma.CMAEvolutionStrategy(
        x0.tolist(),
        sigma0,
        {
            "bounds": [0.0, 1.0],
            "popsize": popsize,
            "seed": int(seed) + 1,
            "verbose": -9,
            "maxfevals": budget,
            "tolfun": 1e-12,
            "tolx": 1e-8,
            **({"CMA_stds": list(map(float, stds))} if stds is not None else {}),
        },
    )
    used = 0
    best = (math.inf, x0.copy())
    while used + popsize <= budget and not es.stop():
        xs = es.ask()
        fs = [f(np.asarray(xx)) for xx in xs]
        used += len(xs)
        es.tell(xs, fs)
        i = int(np.argmin(fs))
        if fs[i] < best[0]:
            best = (fs[i], np.asarray(xs[i]).copy())
    return best[1], float(best[0])


# ----------------------------------------------------------------------------------------------
class ParamRegressor:
    """Ridge regression from standardised texture statistics to unit parameters."""

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    def fit(self, feats: np.ndarray, z: np.ndarray) -> "ParamRegressor":
        self.mu, self.sd = feats.mean(0), feats.std(0) + 1e-8
        X = (feats - self.mu) / self.sd
        X = np.concatenate([X, np.ones((len(X), 1))], 1)
        A = X.T @ X + self.alpha * np.eye(X.shape[1])
        self.W = np.linalg.solve(A, X.T @ z)
        return self

    def predict(self, feats: np.ndarray) -> np.ndarray:
        X = (np.atleast_2d(feats) - self.mu) / self.sd
        X = np.concatenate([X, np.ones((len(X), 1))], 1)
        return np.clip(X @ self.W, 0.0, 1.0)


def shading_features(images: Sequence) -> np.ndarray:
    from drlab.losses.texture import texture_statistics

    with torch.no_grad():
        return torch.cat([texture_statistics(i) for i in images], 1)[0].double().numpy()


def train_regressor(
    objective: ShadingObjective, n_samples: int = 200, seed: int = 1000, alpha: float = 1.0
) -> tuple[ParamRegressor, float]:
    """Synthetic database rendered under the objective's lights (seeds disjoint from fits and
    targets). Returns (regressor, seconds)."""
    t0 = time.time()
    rng = np.random.default_rng(seed)
    feats, zs = [], []
    for k in range(n_samples):
        p = random_params(rng)
        imgs = objective.render(p, seed=seed + 1 + k)
        feats.append(shading_features(imgs))
        zs.append(p.to_unit())
    reg = ParamRegressor(alpha).fit(np.stack(feats), np.stack(zs))
    return reg, time.time() - t0


class SyntheticDatabase:
    """Random parameter samples with the raw filter-bank statistics of their shading renders
    under the objective's lights (see `losses.texture.raw_statistics`)."""

    def __init__(self, z: np.ndarray, raws: list, seconds: float):
        self.z, self.raws, self.seconds = z, raws, seconds

    @classmethod
    def build(cls, objective: "ShadingObjective", n_samples: int = 300, seed: int = 1000):
        from drlab.losses.texture import raw_statistics

        t0 = time.time()
        rng = np.random.default_rng(seed)
        zs, per = [], []
        with torch_threads(1), torch.no_grad():
            for k in range(n_samples):
                p = random_params(rng)
                imgs = objective.render(p, seed=seed + 1 + k)
                per.append([raw_statistics(i) for i in imgs])
                zs.append(p.to_unit())
        # raws[light][level] = (mean (N, C), cov (N, C, C), absmean (N, C))
        n_l, n_lv = len(per[0]), len(per[0][0])
        raws = [
            [
                tuple(torch.stack([per[s][li][lv][q] for s in range(n_samples)]) for q in range(3))
                for lv in range(n_lv)
            ]
            for li in range(n_l)
        ]
        return cls(np.stack(zs), raws, time.time() - t0)

    def rank(self, objective: "ShadingObjective", k: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """The k entries with the smallest texture loss against the objective's targets."""
        with torch.no_grad():
            loss = sum(t.loss_raw(r) for t, r in zip(objective.tex, self.raws)) / len(self.raws)
        order = torch.argsort(loss)[:k].numpy()
        return self.z[order], loss[order].numpy()

    def elite_distribution(self, objective: "ShadingObjective", mu: int = 15):
        """Mean and per-coordinate std of the `mu` best entries (log-rank weights): a warm
        start of CMA-ES from the database's free (proxy) evaluations."""
        z, _ = self.rank(objective, mu)
        w = np.log(mu + 0.5) - np.log(np.arange(1, len(z) + 1))
        w /= w.sum()
        m = (w[:, None] * z).sum(0)
        sd = np.sqrt((w[:, None] * (z - m) ** 2).sum(0))
        return m, sd


def fit(
    method: str,
    objective: ShadingObjective,
    budget: int,
    seed: int = 0,
    database: Optional[SyntheticDatabase] = None,
    popsize: int = 10,
    n_candidates: int = 3,
) -> FitResult:
    """Run one method on a fresh objective (its evaluation counter must be 0)."""
    if method not in METHODS:
        raise DrlabInputError(f"fit method {method!r}: choose one of {', '.join(METHODS)}")
    if objective.evaluations:
        raise DrlabInputError("fit() needs a fresh ShadingObjective (evaluation count is not 0)")
    t0 = time.time()
    extra = {}
    with torch_threads(1):
        if method == "pso":
            pso(objective, budget, swarm=popsize, seed=seed)
        elif method == "cmaes":
            cmaes(objective, budget, popsize=popsize, seed=seed)
        elif method == "database_pso":
            if database is None:
                raise DrlabInputError("database_pso needs a SyntheticDatabase")
            # the whole swarm starts at the best database entries (their re-simulations at the
            # fit's seed are the first `popsize` counted evaluations)
            cands, proxy = database.rank(objective, popsize)
            extra["database_proxy_losses"] = proxy.tolist()
            pso(objective, budget, swarm=popsize, seed=seed, x0=cands)
        else:
            if database is None:
                raise DrlabInputError("database_cmaes needs a SyntheticDatabase")
            cands, proxy = database.rank(objective, n_candidates)
            for c in cands:  # the candidates are evaluated (and counted) first
                objective(c)
            m, sd = database.elite_distribution(objective)
            extra["database_start"] = m.tolist()
            extra["database_proxy_losses"] = proxy.tolist()
            rest = budget - len(cands)
            pop = min(popsize, max(4, rest // 6))
            if rest >= pop:
                cmaes(
                    objective,
                    rest,
                    x0=m,
                    sigma0=1.0,
                    stds=np.clip(sd, 0.03, 0.3),
                    popsize=pop,
                    seed=seed,
                )
    loss, z = objective.best
    return FitResult(
        method,
        z,
        float(loss),
        objective.evaluations,
        time.time() - t0,
        list(objective.history),
        extra,
    )
