"""Fitting the 11 micro-geometry parameters (and, when unknown, the depth scale and the albedo)
to target shading images under known point lights.

Objective (`ShadingObjective`): a displacement map -> the skin patch's shading render under
each light -> the weighted loss terms of `losses` (`{name: weight}` of registered losses,
default `{"texture": 1.0, "shading_mse": 0.01}`: the seed's style loss + a small MSE), averaged
over the lights. One *evaluation* is one render of all lights + the loss; a gradient step is
two (its forward and its backward pass). The simulation seed of the fit differs from the
target's (a held-out realisation), so only statistics can match.

Methods (`fit`, the seed's four first):
- `pso`: global-best particle swarm over the unit cube (the baseline of Weiss et al. 2023,
  inertia 0.72, c1 = c2 = 1.49), one evaluation per particle move;
- `regressor`: the CNN regressor's prediction from the target images (`regressor.Regressor`,
  no evaluation), checked once by the simulator (1 evaluation);
- `generator_fit`: Adam on the parameters through the differentiable generator G
  (`generator.Generator`), the patch's differentiable render (`DiffScene`) and the loss, from
  the default parameters (the seed's "StyleGAN-only");
- `regressor_generator_fit`: the same, started from the regressor's prediction, with the
  regressor's held-out error as a Gaussian prior (weight `prior_weight`) on the parameters
  the shading does not determine (the seed's "classifier initialisation + StyleGAN");
  both gradient methods end with a local search on the simulator itself (`local_search`,
  a fraction `polish` of the budget) around the best simulator-checked iterate;
- references: `cmaes` (CMA-ES), `nearest_neighbour` (the database entry with the smallest
  texture loss, 1 evaluation) and `database_pso` (PSO started at the `popsize` best entries).

A gradient fit takes (budget - checks) // 2 steps and spends `checks` evaluations on the
simulator along its trajectory; its answer is the best simulator-checked iterate (G is a
surrogate, and the descent can find parameters that only G scores well). Every method thus
reports the simulator's map, scored the same way.
With an unknown depth scale (`fit_depth`), the search space gets a 12th unit coordinate
(log-uniform in `DEPTH_RANGE` x the patch's height scale); gradient fits optimise it too and
start it where the simulator's objective at the regressor's parameters is lowest along the
depth (`search_depth`, `depth_evals` evaluations). With an unknown albedo (`fit_albedo`), each
render's colour is rescaled per channel to the targets' means (closed form, no search).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Sequence

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import N_PARAMS, SimParams, simulate

METHODS = (
    "pso",
    "regressor",
    "generator_fit",
    "regressor_generator_fit",
    "nearest_neighbour",
    "database_pso",
    "cmaes",
)
GRADIENT_METHODS = ("generator_fit", "regressor_generator_fit")
NEEDS_REGRESSOR = ("regressor", "regressor_generator_fit")
NEEDS_DATABASE = ("nearest_neighbour", "database_pso")
DEFAULT_LOSSES = {"texture": 1.0, "shading_mse": 0.01}
DEPTH_RANGE = (0.25, 4.0)  # depth-scale search range, multiples of the patch's height scale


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
    a = np.asarray(SimParams.from_unit(np.asarray(z_fit)[:N_PARAMS]).to_unit())
    b = np.asarray(SimParams.from_unit(np.asarray(z_true)[:N_PARAMS]).to_unit())
    d = np.abs(a - b)
    flipped = np.abs((1.0 - a[1:3]) - b[1:3])  # u -> -u maps unit x -> 1 - x
    if flipped.sum() < d[1:3].sum():
        d[1:3] = flipped
    return float(d.mean())


def depth_from_unit(t: float) -> float:
    """Unit coordinate -> depth-scale multiplier (log-uniform over DEPTH_RANGE)."""
    lo, hi = math.log(DEPTH_RANGE[0]), math.log(DEPTH_RANGE[1])
    return float(math.exp(lo + float(np.clip(t, 0.0, 1.0)) * (hi - lo)))


def depth_multiplier(t: torch.Tensor) -> torch.Tensor:
    """`depth_from_unit` of unit coordinates t (a tensor of any shape, clamped to [0, 1]) in
    torch, differentiable: the gradient fit's renders scale G's height by it, and the
    simulator's checks of the same coordinate by `depth_from_unit`, so the two must agree
    (tests/test_fitting.py)."""
    lo, hi = math.log(DEPTH_RANGE[0]), math.log(DEPTH_RANGE[1])
    return torch.exp(lo + t.clamp(0.0, 1.0) * (hi - lo))


def depth_to_unit(s: float) -> float:
    lo, hi = math.log(DEPTH_RANGE[0]), math.log(DEPTH_RANGE[1])
    return float(np.clip((math.log(max(s, 1e-12)) - lo) / (hi - lo), 0.0, 1.0))


def prepare_losses(losses: Optional[Dict[str, float]]) -> dict:
    """{name: (prepare(target) -> (pred -> scalar tensor), weight)} from registered losses
    (`framework.lab.registry.resolve_losses`; a loss with a `prepare` attribute caches its
    target statistics, others are called as fn(pred, target))."""
    from drlab.framework.lab.registry import resolve_losses

    out = {}
    for name, (fn, w) in resolve_losses(dict(losses or DEFAULT_LOSSES)).items():
        prep = getattr(fn, "prepare", None)
        if prep is None:

            def prep(target, fn=fn):
                return lambda pred: fn(pred, target)

        out[name] = (prep, w)
    return out


class ShadingObjective:
    """f(z) for z in [0, 1]^11 (12 with `fit_depth`); counts evaluations, keeps the best."""

    def __init__(
        self,
        patch,
        lights: Sequence,
        targets: Sequence,
        sim_seed: int = 1,
        spp: int = 4,
        render_seed: int = 0,
        losses: Optional[Dict[str, float]] = None,
        intensities: Optional[Sequence[float]] = None,
        fit_depth: bool = False,
        fit_albedo: bool = False,
        levels: int = 2,
    ):
        from drlab.losses.texture import TextureTarget

        if len(lights) != len(targets) or len(lights) == 0:
            raise DrlabInputError(f"{len(targets)} target images for {len(lights)} lights")
        self.patch, self.lights = patch, [np.asarray(l, np.float64) for l in lights]
        self.targets = [torch.as_tensor(t, dtype=torch.float32) for t in targets]
        self.intensities = (
            [float(patch.intensity)] * len(lights) if intensities is None else list(intensities)
        )
        self.loss_terms = prepare_losses(losses)
        self.prepared = {n: [p(t) for t in self.targets] for n, (p, _) in self.loss_terms.items()}
        self.tex = [TextureTarget(t) for t in self.targets]  # reported texture loss
        self.sim_seed, self.spp, self.render_seed = int(sim_seed), int(spp), int(render_seed)
        self.fit_depth, self.fit_albedo, self.levels = (
            bool(fit_depth),
            bool(fit_albedo),
            int(levels),
        )
        self.dim = N_PARAMS + (1 if fit_depth else 0)
        self.target_means = torch.stack([t.reshape(-1, t.shape[-1]).mean(0) for t in self.targets])
        self.evaluations = 0
        self.best = (math.inf, None)
        self.history: list = []

    # ------------------------------------------------------------------ pieces
    def split(self, z) -> tuple[SimParams, float]:
        """Unit vector -> (parameters, depth multiplier)."""
        z = np.clip(np.asarray(z, np.float64), 0.0, 1.0)
        s = depth_from_unit(z[N_PARAMS]) if self.fit_depth else 1.0
        return SimParams.from_unit(z[:N_PARAMS]), s

    def height(self, params: SimParams, seed: Optional[int] = None, size=None) -> np.ndarray:
        return simulate(
            params,
            self.patch.size if size is None else size,
            seed=self.sim_seed if seed is None else seed,
            levels=self.levels,
        )

    def render_height(self, h, seed: Optional[int] = None, correct: bool = True) -> list:
        """Renders (one per light) of a height map (numpy or torch, differentiable), colour
        corrected with `fit_albedo` unless `correct` is False."""
        seed = self.render_seed if seed is None else seed
        imgs = [
            self.patch.render(h, light_pos=l, intensity=e, spp=self.spp, seed=seed)
            for l, e in zip(self.lights, self.intensities)
        ]
        return self.albedo_correct(imgs) if correct else imgs

    def albedo_correct(self, imgs: list) -> list:
        """With `fit_albedo`: scale each channel so the mean over lights matches the targets'."""
        if not self.fit_albedo:
            return imgs
        m = torch.stack([i.reshape(-1, i.shape[-1]).mean(0) for i in imgs])
        k = self.target_means.sum(0) / m.sum(0).clamp_min(1e-12)
        return [i * k for i in imgs]

    def albedo_factor(self, imgs: list) -> np.ndarray:
        """Per-channel factor `albedo_correct` applies to uncorrected renders `imgs` (1 without
        `fit_albedo`)."""
        if not self.fit_albedo:
            return np.ones(3)
        m = torch.stack([i.reshape(-1, i.shape[-1]).mean(0) for i in imgs])
        return (self.target_means.sum(0) / m.sum(0).clamp_min(1e-12)).detach().numpy()

    def loss_of(self, imgs: list) -> torch.Tensor:
        """Weighted loss terms, averaged over the lights (differentiable)."""
        total = 0.0
        for name, (_, w) in self.loss_terms.items():
            total = total + w * sum(f(i) for f, i in zip(self.prepared[name], imgs)) / len(imgs)
        return total

    def render(
        self,
        params: SimParams,
        seed: Optional[int] = None,
        depth: float = 1.0,
        correct=True,
        render_seed: Optional[int] = None,
    ) -> list:
        """Renders (one per light) of `params`' height map from simulation seed `seed` (None:
        the fit's `sim_seed`) times `depth`, with Monte Carlo seed `render_seed` (None: the
        fit's)."""
        h = self.height(params, seed) * float(depth)
        with torch.no_grad():
            return self.render_height(h, seed=render_seed, correct=correct)

    def components(
        self,
        params: SimParams,
        seed: Optional[int] = None,
        depth: float = 1.0,
        render_seed: Optional[int] = None,
    ) -> dict:
        """Reported numbers of one parameter set (not counted): texture loss, shading MSE,
        the total objective and the images. With the defaults (the fit's own simulation and
        render seeds) these are in-sample; other seeds re-score the parameters on a fresh
        realisation."""
        from drlab.losses.texture import shading_mse

        imgs = self.render(params, seed, depth, render_seed=render_seed)
        with torch.no_grad():
            tl = float(np.mean([t.loss(i) for t, i in zip(self.tex, imgs)]))
            mse = float(np.mean([shading_mse(i, t) for i, t in zip(imgs, self.targets)]))
            total = float(self.loss_of(imgs))
        return {"texture_loss": tl, "shading_mse": mse, "total": total, "images": imgs}

    def count(self, value: float, z) -> None:
        """Book one evaluation of `z` with objective `value`."""
        self.evaluations += 1
        if value < self.best[0]:
            self.best = (float(value), np.asarray(z, np.float64).copy())
        self.history.append(self.best[0])

    def __call__(self, z) -> float:
        z = np.clip(np.asarray(z, np.float64), 0.0, 1.0)
        p, s = self.split(z)
        with torch.no_grad():
            f = float(self.loss_of(self.render(p, depth=s)))
        self.count(f, z)
        return f


def shading_targets(
    patch, height, lights, seed: int = 0, height_scale: Optional[float] = None
) -> list:
    """Target images for a fit from a displacement map (numpy/torch (H, W), a path to an EXR
    file (channels averaged), or a photometric-stereo reconstruction in world units with
    `height_scale` set to 1 / patch.height_scale): the map rendered under each light."""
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
    z: np.ndarray  # unit vector (11 or 12 values)
    loss: float
    evaluations: int
    seconds: float
    history: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    @property
    def params(self) -> SimParams:
        return SimParams.from_unit(self.z[:N_PARAMS])

    @property
    def depth(self) -> float:
        return depth_from_unit(self.z[N_PARAMS]) if len(self.z) > N_PARAMS else 1.0


# ------------------------------------------------------------------------------ optimisers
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
    """Global-best PSO in [0, 1]^dim with at most `budget` evaluations of f.
    x0: None, one start point (particle 0) or (k, dim) start points (particles 0..k-1)."""
    if budget < 1:
        raise DrlabInputError(f"PSO budget {budget} must be >= 1")
    rng = np.random.default_rng(seed)
    swarm = max(1, min(swarm, budget))
    x = rng.uniform(size=(swarm, dim))
    if x0 is not None:
        x0 = np.atleast_2d(np.clip(np.asarray(x0, np.float64), 0, 1))[:swarm]
        x[: len(x0), : x0.shape[1]] = x0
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


# --------------------------------------------------------------------------- gradient fit
def _target_space(z: torch.Tensor) -> torch.Tensor:
    """Differentiable `regressor.to_target` of (11,) unit parameters (orientation as the doubled
    angle, so the prior does not care about the sign of (u, v))."""
    u, v = 2 * z[1] - 1, 2 * z[2] - 1
    r = torch.sqrt(u * u + v * v + 1e-8)
    c2, s2 = (u * u - v * v) / r, 2 * u * v / r
    return torch.cat([z[:1], ((c2 + 1) / 2)[None], ((s2 + 1) / 2)[None], z[3:]])


def search_depth(objective: ShadingObjective, params: SimParams, evals: int = 8) -> float:
    """Depth multiplier in DEPTH_RANGE that minimises the simulator objective at fixed
    `params`: Brent's bounded search on the log depth (scipy), `evals` counted evaluations.

    Why a search and not the shading contrast (the previous start): a target rendered with
    cast shadows has more contrast than the bump-mode renders the fit makes, so the contrast
    ratio overshot the depth by 1.2-1.9x on the other generator's targets (tuning seed 1), where
    the objective grows steeply (f 0.13-0.63 at the best of 9 depths, 0.9-3.0 at the contrast's);
    the loss is unimodal in log depth at fixed parameters, which Brent's method needs."""
    from scipy.optimize import minimize_scalar

    z11 = params.to_unit()
    best = [math.inf, 1.0]

    def f(u: float) -> float:
        s = math.exp(u)
        v = objective(np.concatenate([z11, [depth_to_unit(s)]]))
        if v < best[0]:
            best[:] = [v, s]
        return v if math.isfinite(v) else 1e30

    lo, hi = math.log(DEPTH_RANGE[0]), math.log(DEPTH_RANGE[1])
    minimize_scalar(
        f, bounds=(lo, hi), method="bounded", options={"maxiter": max(1, int(evals)), "xatol": 1e-3}
    )
    return float(best[1])


def sim_check(objective: ShadingObjective, z) -> float:
    """One counted evaluation of the simulator objective at unit vector z."""
    return objective(z)


def gradient_fit(
    objective: ShadingObjective,
    G,
    z0,
    budget: int,
    lr: float = 0.03,
    betas: tuple = (0.5, 0.9),
    prior: Optional[tuple] = None,
    fit_noise: bool = False,
    noise_lr: float = 0.01,
    checks: int = 10,
) -> tuple[np.ndarray, float, dict]:
    """Adam (cosine learning-rate decay to 10%) on the unit parameters (and the depth scale
    with `fit_depth`; G's white noise with `fit_noise`) through G, the patch's differentiable
    render and the objective's loss, with the answer chosen by the simulator.

    G is a surrogate: where it is wrong, the descent can reach parameters that G scores well and
    the simulator does not. So `checks` evaluations of the real objective (simulator + render +
    loss, 1 evaluation each) are spread evenly over the trajectory, from the start to the last
    iterate, and the best *simulator-checked* iterate is the answer.

    betas: Adam's (beta1, beta2). z0: start (11 values, or 12 with the depth). prior:
    (target-space mean (11,), sigma (11,), weight) adds weight * mean(((t(z) - mean) / sigma)^2).
    Takes (budget - checks) // 2 steps (2 evaluations each: forward and backward; fewer checks
    when the budget is small, at most one per iterate). Returns (z, its simulator loss, info)."""
    from drlab.runs.wrinkles.generator import GeneratorNoise

    checks = max(1, min(int(checks), budget))
    while checks > 1 and (budget - checks) // 2 + 1 < checks:  # small budgets: fewer checks
        checks -= 1
    steps = max(0, (budget - checks) // 2)
    check_at = set(np.round(np.linspace(0, steps, checks)).astype(int).tolist())
    z0 = np.asarray(z0, np.float64)
    x = torch.tensor(z0[:N_PARAMS], dtype=torch.float32, requires_grad=True)
    groups = [{"params": [x], "lr": lr}]
    dvar = None
    if objective.fit_depth:
        d0 = z0[N_PARAMS] if len(z0) > N_PARAMS else 0.5
        dvar = torch.tensor(float(d0), dtype=torch.float32, requires_grad=True)
        groups.append({"params": [dvar], "lr": lr})
    noise = GeneratorNoise(objective.sim_seed)
    if fit_noise:
        noise.white.requires_grad_(True)
        groups.append({"params": [noise.white], "lr": noise_lr})
    opt = torch.optim.Adam(groups, betas=tuple(betas))
    # cosine decay to 10%: big moves first, then settle (the loss is noisy)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(k, steps) / max(steps, 1)))
    )
    if prior is not None:
        pm = torch.as_tensor(prior[0], dtype=torch.float32)
        ps = torch.as_tensor(np.maximum(prior[1], 0.05), dtype=torch.float32)
        pw = float(prior[2])
    best = (math.inf, z0.copy())
    losses, checked = [], []
    skipped = 0

    def current() -> np.ndarray:
        z = x.detach().clamp(0, 1).double().numpy()
        if dvar is not None:
            z = np.concatenate([z, [float(dvar.detach().clamp(0, 1))]])
        return z

    for k in range(steps + 1):
        if k in check_at:
            z_now = current()
            f = sim_check(objective, z_now)
            checked.append((k, f))
            if f < best[0]:
                best = (f, z_now)
        if k == steps:
            break
        zc = x.clamp(0.0, 1.0)
        h = G(zc, noise, objective.patch.size)
        if dvar is not None:
            h = h * depth_multiplier(dvar)
        imgs = objective.render_height(h, seed=objective.render_seed + k)
        loss = objective.loss_of(imgs)
        losses.append(float(loss.detach()))
        if prior is not None:
            loss = loss + pw * (((_target_space(zc) - pm) / ps) ** 2).mean()
        val = float(loss.detach())
        objective.count(val, current())  # forward
        opt.zero_grad()
        loss.backward()
        objective.count(val, current())  # backward
        if _finite_step(val, groups):
            opt.step()
        else:  # a non-finite loss or gradient (rare, at degenerate G graphs): no step taken
            skipped += 1
        with warnings.catch_warnings():
            # the schedule counts iterations, skipped ones too: torch warns when the first
            # iteration took no step, which is this case and no misuse
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)`")
            sched.step()
        with torch.no_grad():
            x.clamp_(0.0, 1.0)
            u, v = 2 * x[1] - 1, 2 * x[2] - 1
            r = torch.sqrt(u * u + v * v)
            if r > 1:
                x[1], x[2] = (u / r + 1) / 2, (v / r + 1) / 2
            if dvar is not None:
                dvar.clamp_(0.0, 1.0)
    info = {
        "steps": steps,
        "generator_losses": losses,
        "simulator_checks": checked,
        "skipped_steps": skipped,
    }
    return best[1], best[0], info


def _finite_step(loss: float, groups: list) -> bool:
    """True when the loss and every gradient of the optimiser's parameter groups are finite."""
    grads = [p.grad for g in groups for p in g["params"] if p.grad is not None]
    return math.isfinite(loss) and all(bool(torch.isfinite(g).all()) for g in grads)


def local_search(
    objective: ShadingObjective, z0, f0: float, budget: int, sigma: float = 0.05, seed: int = 0
) -> tuple[np.ndarray, float]:
    """(1+lambda)-style local search on the simulator objective around z0 (loss f0, already
    evaluated): Gaussian steps of `sigma` (unit cube), the step size growing on success and
    shrinking on failure (1/5th rule); at most `budget` evaluations."""
    rng = np.random.default_rng(seed + 7)
    z, f = np.asarray(z0, np.float64).copy(), float(f0)
    for _ in range(max(0, budget)):
        cand = np.clip(z + sigma * rng.normal(size=z.shape), 0.0, 1.0)
        fc = sim_check(objective, cand)
        if fc < f:
            z, f = cand, fc
            sigma = min(sigma * 1.5, 0.2)
        else:
            sigma = max(sigma * 0.9, 0.005)
    return z, f


# ------------------------------------------------------------------------------------ fit
def fit(
    method: str,
    objective: ShadingObjective,
    budget: int,
    seed: int = 0,
    popsize: int = 10,
    regressor=None,
    generator=None,
    nearest=None,
    lr: float = 0.04,
    betas: tuple = (0.5, 0.9),
    prior_weight: float = 0.05,
    fit_noise: bool = False,
    checks: int = 10,
    polish: float = 0.0,
    depth_evals: int = 8,
) -> FitResult:
    """Run one method on a fresh objective (its evaluation counter must be 0); the result's z
    is the method's answer (for gradient methods: the simulator-checked best G iterate)."""
    if method not in METHODS:
        raise DrlabInputError(f"fit method {method!r}: choose one of {', '.join(METHODS)}")
    if objective.evaluations:
        raise DrlabInputError("fit() needs a fresh ShadingObjective (evaluation count is not 0)")
    if method in NEEDS_REGRESSOR and regressor is None:
        raise DrlabInputError(f"fit method {method} needs the regressor")
    if method in GRADIENT_METHODS and generator is None:
        raise DrlabInputError(f"fit method {method} needs the generator")
    if method in NEEDS_DATABASE and nearest is None:
        raise DrlabInputError(f"fit method {method} needs the nearest-neighbour database")
    t0 = time.time()
    extra: dict = {}
    dim = objective.dim
    z = None
    with torch_threads(1):
        if method == "pso":
            pso(objective, budget, dim=dim, swarm=popsize, seed=seed)
        elif method == "cmaes":
            cmaes(objective, budget, dim=dim, popsize=popsize, seed=seed)
        elif method == "database_pso":
            cands, proxy = nearest.rank(objective.targets, popsize)
            extra["database_proxy_losses"] = proxy.tolist()
            pso(objective, budget, dim=dim, swarm=popsize, seed=seed, x0=cands)
        else:
            if method == "nearest_neighbour":
                z11, proxy = nearest.query(objective.targets)
                extra["database_proxy_loss"] = proxy
            elif method in NEEDS_REGRESSOR:
                t_reg = regressor.predict_targets_shading(
                    objective.targets, objective.lights, objective.patch.side
                )
                from drlab.runs.wrinkles.regressor import from_target

                z11 = from_target(t_reg)
                extra["regressor_prediction"] = z11.tolist()
            else:  # generator_fit: the default parameters
                z11 = SimParams().to_unit()
            zs = z11
            if objective.fit_depth:
                n_depth = min(int(depth_evals), max(1, budget // 5))  # small budgets: fewer
                s0 = search_depth(objective, SimParams.from_unit(z11), n_depth)
                zs = np.concatenate([z11, [depth_to_unit(s0)]])
                extra["initial_depth"] = s0
            if method in GRADIENT_METHODS:
                prior = None
                if method == "regressor_generator_fit" and prior_weight > 0:
                    prior = (t_reg, regressor.sigma, prior_weight)
                rest = budget - objective.evaluations
                n_polish = int(round(polish * rest))
                z, f, info = gradient_fit(
                    objective,
                    generator,
                    zs,
                    rest - n_polish,
                    lr=lr,
                    betas=betas,
                    prior=prior,
                    fit_noise=fit_noise,
                    checks=checks,
                )
                extra.update(info)
                if n_polish > 0:
                    before = objective.evaluations
                    z, f = local_search(objective, z, f, budget - before, seed=seed)
                    extra["polish_evaluations"] = objective.evaluations - before
            else:  # the answer, checked (and counted) once by the simulator
                z = np.clip(np.asarray(zs, np.float64), 0.0, 1.0)
                f = sim_check(objective, z)
    if z is None:
        loss, z = objective.best
    else:
        loss = f
    return FitResult(
        method,
        np.asarray(z, np.float64),
        float(loss),
        objective.evaluations,
        time.time() - t0,
        list(objective.history),
        extra,
    )
