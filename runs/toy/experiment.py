"""Toy experiment: fit a small MLP colour field f(x, y) -> RGB to synthetic data.

Render-free and fast (a second or two); used by the framework's tests, the sweep demo and as
the smallest example of the experiment API. Loss terms come from the loss registry through the
``losses: {name: weight}`` dict, so a plugin loss can be used from a config or the CLI:
``drlab run toy --plugin my_losses.py losses.my_loss=0.5``. A registered loss is called as
``fn(pred, target) -> scalar tensor`` with ``pred``/``target`` of shape (B, 3).
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from typing import Dict

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment
from drlab.framework.lab.registry import register_loss, resolve_losses


@register_loss("toy_mse")
def toy_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over (B, C) -> scalar."""
    return ((pred - target) ** 2).mean()


@register_loss("toy_l1")
def toy_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over (B, C) -> scalar."""
    return (pred - target).abs().mean()


QUICK_STEPS = 20  # quick=true: at most this many steps


@dataclass
class ToyConfig:
    seed: int = 0  # seeds torch, numpy and random (data, init and batches)
    quick: bool = False  # at most 20 steps
    steps: int = 60  # optimiser steps (> 0)
    lr: float = 0.02  # Adam learning rate (> 0)
    hidden: int = 16  # hidden units of the MLP (> 0)
    batch: int = 32  # samples per step (> 0)
    n_data: int = 256  # noisy samples of the target field (> 0)
    noise: float = 0.02  # standard deviation of the sample noise (>= 0)
    losses: Dict[str, float] = field(default_factory=lambda: {"toy_mse": 1.0})
    """loss terms {registered name: weight}; weights finite and >= 0, at least one > 0"""
    checkpoint_every: int = 10  # steps between checkpoints (> 0; the last step always)
    delay: float = 0.0  # seconds slept per step (tests kill a run mid-way; >= 0)
    nan_at_step: int = -1  # >= 0: the loss becomes NaN at that step (tests the NaN guard)
    image_size: int = 24  # pixels per side of the logged field images (2-1024)

    def __post_init__(self):
        """Values checked when the config is built (exit 2 before anything is written)."""
        for key in ("steps", "hidden", "batch", "n_data", "checkpoint_every"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"{key}={getattr(self, key)}: must be > 0")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"lr={self.lr}: must be a finite number > 0")
        for key in ("noise", "delay"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{key}={v}: must be a finite number >= 0")
        if self.nan_at_step < -1:
            raise ConfigError(f"nan_at_step={self.nan_at_step}: must be -1 (off) or a step >= 0")
        if not 2 <= self.image_size <= 1024:
            raise ConfigError(f"image_size={self.image_size}: must be between 2 and 1024")
        for name, w in dict(self.losses).items():
            if not (math.isfinite(float(w)) and float(w) >= 0):
                raise ConfigError(f"losses.{name}={w}: weights must be finite and >= 0")
        if not any(float(w) > 0 for w in dict(self.losses).values()):
            raise ConfigError(f"losses={dict(self.losses)}: at least one weight must be > 0")


def target_field(xy: torch.Tensor) -> torch.Tensor:
    x, y = xy[:, 0], xy[:, 1]
    return torch.stack(
        [0.5 + 0.4 * torch.sin(3 * x), 0.5 + 0.4 * torch.cos(2 * y), 0.5 + 0.4 * x * y], dim=1
    )


def _grid(n: int) -> torch.Tensor:
    t = torch.linspace(-1, 1, n)
    yy, xx = torch.meshgrid(t, t, indexing="ij")
    return torch.stack([xx.flatten(), yy.flatten()], dim=1)


@experiment(
    "toy",
    config=ToyConfig,
    flags={"--steps": "steps", "--lr": "lr"},
    quick=lambda cfg: {"steps": min(cfg.steps, QUICK_STEPS)},
    loss_args=("pred", "target"),
)
def run_toy(cfg: ToyConfig, run: RunContext) -> dict:
    """Fit a 2-layer MLP colour field to noisy samples (render-free example)."""
    steps = min(cfg.steps, QUICK_STEPS) if cfg.quick else cfg.steps
    terms = resolve_losses(cfg.losses)
    run.seed_everything()
    gen = torch.Generator().manual_seed(cfg.seed)  # the data set does not depend on resume
    xy = torch.rand(cfg.n_data, 2, generator=gen) * 2 - 1
    target = target_field(xy) + cfg.noise * torch.randn(cfg.n_data, 3, generator=gen)
    model = torch.nn.Sequential(
        torch.nn.Linear(2, cfg.hidden), torch.nn.Tanh(), torch.nn.Linear(cfg.hidden, 3)
    )
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    n = cfg.image_size
    grid = _grid(n)

    def picture() -> np.ndarray:
        with torch.no_grad():
            return model(grid).clamp(0, 1).reshape(n, n, 3).numpy()

    state = run.restore()
    if state is None:
        run.log_image("before/field", picture())
        run.log_image("target/field", target_field(grid).reshape(n, n, 3).numpy())
    else:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
    # the last step's loss: restored with its checkpoint, so a run resumed after its final
    # checkpoint (no step left to run) reports it instead of nan
    loss = torch.tensor(float("nan") if state is None else state.get("loss", float("nan")))
    for step in run.steps(run.start_step, steps, desc="fit"):
        idx = torch.randint(0, cfg.n_data, (cfg.batch,))
        jitter = 1.0 + 0.01 * (np.random.rand() - 0.5) + 0.01 * (random.random() - 0.5)
        pred = model(xy[idx])
        parts = {name: fn(pred, target[idx]) * w for name, (fn, w) in terms.items()}
        loss = sum(parts.values()) * jitter
        if step == cfg.nan_at_step:
            loss = loss * float("nan")
        run.log_scalars(
            step, {"loss/total": loss.item(), **{f"loss/{k}": v.item() for k, v in parts.items()}}
        )
        run.check_finite(step, {"total": loss, **parts})
        opt.zero_grad()
        loss.backward()
        run.check_finite_grads(step, model)
        opt.step()
        if cfg.delay:
            time.sleep(cfg.delay)
        if (step + 1) % max(1, cfg.checkpoint_every) == 0 or step == steps - 1:
            ck = {"model": model.state_dict(), "opt": opt.state_dict(), "loss": loss.item()}
            run.checkpoint(step, ck)
    with torch.no_grad():
        full = float(((model(xy) - target) ** 2).mean())
        params = torch.cat([p.flatten() for p in model.parameters()])
    run.log_image("after/field", picture())
    verts = torch.cat([grid, model(grid)[:, :1].detach()], dim=1)
    i = torch.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).flatten()
    faces = torch.cat(
        [torch.stack([a, a + 1, a + n], 1), torch.stack([a + 1, a + n + 1, a + n], 1)]
    )
    run.log_mesh("after/surface", verts, faces)
    return {
        "final_loss": loss.item(),
        "mse": full,
        "steps": steps,
        "param_checksum": float(params.double().sum()),
        "losses": sorted(terms),
    }
