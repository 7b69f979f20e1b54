"""A third skin micro-geometry family, held out from all tuning: cross-hatched furrow networks
(test targets only; no drlab setting was chosen on it, and drlab never fits with it).

Skin's micro-relief is a network of primary and secondary furrows crossing at a few dominant
angles (the rhombic pattern of the back of a hand). This family builds that directly, with
none of the simulator's or `othergen`'s ingredients (no dents, no pores, no Voronoi cells, no
segment grooves, no band-pass noise field):

* 2 or 3 sets of quasi-parallel furrows; set k has a direction, a spacing, a depth and a width.
  A point's phase across set k is (x . n_k) / spacing_k plus a smooth waviness field; its
  distance to the nearest furrow of the set is spacing_k * |phase - round(phase)|, and the
  furrow's profile is depth_k * exp(-(distance / width_k)^2);
* furrows break up: each set's depth is modulated by a smooth random field (`breakup` 0: whole
  lines; 1: dashed);
* the smooth fields are sums of random plane waves of one wavelength, evaluated at each pixel
  centre, so a map of any resolution shows the same geometry.

Heights are furrows (negative), in arbitrary depth units (a fit estimates the depth scale).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import List

import numpy as np

from drlab.framework.errors import DrlabInputError

N_WAVES = 16  # plane waves of each smooth field


@dataclass
class HatchParams:
    angles: List[float] = field(default_factory=lambda: [0.3, 1.5])  # furrow directions, rad
    spacings: List[float] = field(default_factory=lambda: [0.05, 0.08])  # patch units
    depths: List[float] = field(default_factory=lambda: [0.8, 0.5])  # furrow depths
    widths: List[float] = field(default_factory=lambda: [0.006, 0.004])  # profile widths
    waviness: float = 0.15  # phase modulation, in furrow spacings (standard deviation)
    wave_length: float = 0.25  # wavelength of the waviness and break-up fields, patch units
    breakup: float = 0.4  # 0: continuous furrows, 1: dashed

    def as_dict(self) -> dict:
        return asdict(self)


def random_hatch_params(rng: np.random.Generator) -> HatchParams:
    """A random cross-hatched network: 2-3 sets, the second within 40-90 degrees of the first
    (ranges chosen by eye from skin replicas, not from either other generator)."""
    n = int(rng.integers(2, 4))
    a0 = float(rng.uniform(-math.pi, math.pi))
    angles = [a0, a0 + float(rng.choice([-1, 1]) * rng.uniform(0.7, 1.57))]
    if n == 3:
        angles.append(a0 + float(rng.uniform(-math.pi / 2, math.pi / 2)))
    depths = rng.uniform(0.3, 1.2, size=n) * np.r_[1.0, rng.uniform(0.4, 1.0, n - 1)]
    return HatchParams(
        angles=angles,
        spacings=[float(s) for s in rng.uniform(0.03, 0.12, size=n)],
        depths=[float(d) for d in depths],
        widths=[float(w) for w in rng.uniform(0.004, 0.012, size=n)],
        waviness=float(rng.uniform(0.0, 0.3)),
        wave_length=float(rng.uniform(0.12, 0.5)),
        breakup=float(rng.uniform(0.0, 0.9)),
    )


def _smooth_field(rng: np.random.Generator, X: np.ndarray, wave_length: float) -> np.ndarray:
    """Unit-variance random field at points X (P, 2): N_WAVES plane waves of one wavelength."""
    theta = rng.uniform(0.0, 2 * math.pi, N_WAVES)
    f = np.stack([np.cos(theta), np.sin(theta)], 1) / wave_length  # (W, 2) cycles per unit
    psi = rng.uniform(0.0, 2 * math.pi, N_WAVES)
    return np.sqrt(2.0 / N_WAVES) * np.cos(2 * math.pi * X @ f.T + psi).sum(1)


def _check(p: HatchParams) -> int:
    n = len(p.angles)
    if not (n >= 1 and len(p.spacings) == len(p.depths) == len(p.widths) == n):
        raise DrlabInputError(
            "hatch generator: angles, spacings, depths and widths need one entry per furrow set"
        )
    if min(p.spacings) <= 0 or min(p.widths) <= 0 or p.wave_length <= 0:
        raise DrlabInputError("hatch generator: spacings, widths and wave_length must be > 0")
    if not 0.0 <= p.breakup <= 1.0:
        raise DrlabInputError(f"hatch generator: breakup {p.breakup!r} must lie in [0, 1]")
    return n


def hatch_height(params: HatchParams, size: int = 256, seed: int = 0) -> np.ndarray:
    """Height map (size, size) float32 (row 0 = top, +y up), deterministic per seed, the same
    geometry at every resolution (features are defined at continuous patch coordinates)."""
    if int(size) != size or not 16 <= size <= 4096:
        raise DrlabInputError(f"hatch generator size {size!r} must be an integer in [16, 4096]")
    n = _check(params)
    c = (np.arange(size) + 0.5) / size
    Xc, Yr = np.meshgrid(c, c)
    X = np.stack([Xc.ravel(), 1.0 - Yr.ravel()], 1)  # (col, up) coordinates
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), 0x4A7C]).spawn(n)]
    h = np.zeros(len(X))
    for k in range(n):  # one vectorised pass over the pixels per furrow set (2-3)
        a = params.angles[k]
        normal = np.array([-math.sin(a), math.cos(a)])  # across the furrows of direction a
        phase = X @ normal / params.spacings[k] + rngs[k].uniform()
        phase = phase + params.waviness * _smooth_field(rngs[k], X, params.wave_length)
        dist = params.spacings[k] * np.abs(phase - np.round(phase))
        keep = 1.0 / (1.0 + np.exp(-4.0 * _smooth_field(rngs[k], X, params.wave_length)))
        amp = (1.0 - params.breakup) + params.breakup * keep
        h -= params.depths[k] * amp * np.exp(-((dist / params.widths[k]) ** 2))
    return h.reshape(size, size).astype(np.float32)
