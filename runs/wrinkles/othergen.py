"""A second, independent skin micro-geometry generator (test targets only; drlab never fits
with it). Written apart from `microgeometry` with a different construction, so fits to its
maps measure how methods cope with geometry outside their own model family:

* Worley pores: Poisson-distributed feature points; every point within `pore_radius` of a
  feature point is dented with a smooth cap profile (1 - (F1 / r)^2)^2 scaled by the point's
  random depth, and the Voronoi cell borders (F2 - F1 small) get shallow furrows;
* random grooves: `groove_count` straight segments whose directions scatter (von Mises) around
  a main direction, lengths uniform in a range, V-ish profile exp(-(d / width)^2) tapered by a
  sine window along the segment;
* anisotropic filtered noise: white noise filtered by an elongated Gaussian band in Fourier
  space (wavelength `noise_wavelength`, anisotropy ratio, own angle).

All features are defined in continuous, periodic patch coordinates (x = col, y = row, in
[0, 1)), so maps of any resolution show the same geometry (the noise is drawn on a fixed 256 grid
and Fourier-resampled). Heights are dents (negative), in arbitrary depth units.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import fourier_resample


@dataclass
class OtherParams:
    pore_count: int = 150  # Worley feature points in the patch
    pore_radius: float = 0.02  # dent radius, patch units
    pore_depth: float = 0.8  # mean dent depth
    furrow_depth: float = 0.15  # depth of the Voronoi-border furrows
    furrow_width: float = 0.004  # their half width (in F2 - F1), patch units
    groove_count: int = 40  # straight grooves
    groove_angle: float = 0.5  # main groove direction, radians (+y up)
    groove_kappa: float = 4.0  # von Mises concentration of the directions (0: uniform)
    groove_length: tuple = (0.08, 0.3)  # length range, patch units
    groove_width: float = 0.006  # profile width, patch units
    groove_depth: float = 0.7  # mean groove depth
    noise_wavelength: float = 0.06  # wavelength of the filtered noise, patch units
    noise_anisotropy: float = 3.0  # elongation of the noise features
    noise_angle: float = 1.2  # direction of the elongated noise features, radians
    noise_amp: float = 0.12  # noise standard deviation

    def as_dict(self) -> dict:
        d = asdict(self)
        d["groove_length"] = list(self.groove_length)
        return d


def random_other_params(rng: np.random.Generator) -> OtherParams:
    """A random skin-like configuration (ranges chosen by eye, not the simulator's)."""
    lmin = float(rng.uniform(0.05, 0.15))
    return OtherParams(
        pore_count=int(rng.integers(40, 400)),
        pore_radius=float(rng.uniform(0.01, 0.035)),
        pore_depth=float(rng.uniform(0.4, 1.2)),
        furrow_depth=float(rng.uniform(0.0, 0.3)),
        furrow_width=float(rng.uniform(0.002, 0.008)),
        groove_count=int(rng.integers(5, 80)),
        groove_angle=float(rng.uniform(-math.pi, math.pi)),
        groove_kappa=float(rng.choice([0.0, rng.uniform(1.0, 12.0)])),
        groove_length=(lmin, float(lmin + rng.uniform(0.05, 0.3))),
        groove_width=float(rng.uniform(0.003, 0.012)),
        groove_depth=float(rng.uniform(0.3, 1.2)),
        noise_wavelength=float(rng.uniform(0.02, 0.15)),
        noise_anisotropy=float(rng.uniform(1.0, 5.0)),
        noise_angle=float(rng.uniform(-math.pi, math.pi)),
        noise_amp=float(rng.uniform(0.0, 0.3)),
    )


def _pixel_centres(size: int) -> np.ndarray:
    c = (np.arange(size) + 0.5) / size
    X, Y = np.meshgrid(c, c)
    return np.stack([X.ravel(), Y.ravel()], 1)


def _worley(rng, p: OtherParams, size: int) -> np.ndarray:
    pts = rng.uniform(size=(p.pore_count, 2))
    depth = p.pore_depth * rng.uniform(0.5, 1.5, size=p.pore_count)
    tree = cKDTree(pts, boxsize=1.0)
    dist, idx = tree.query(_pixel_centres(size), k=2)
    f1, f2 = dist[:, 0], dist[:, 1]
    cap = np.clip(1.0 - (f1 / p.pore_radius) ** 2, 0.0, None) ** 2
    furrow = p.furrow_depth * np.exp(-(((f2 - f1) / p.furrow_width) ** 2))
    return (-depth[idx[:, 0]] * cap - furrow).reshape(size, size)


def _grooves(rng, p: OtherParams, size: int) -> np.ndarray:
    n = p.groove_count
    c = rng.uniform(size=(n, 2))
    if p.groove_kappa > 0:
        ang = p.groove_angle + rng.vonmises(0.0, p.groove_kappa, size=n) / 2  # axial directions
    else:
        ang = rng.uniform(-math.pi, math.pi, size=n)
    length = rng.uniform(*p.groove_length, size=n)
    depth = p.groove_depth * rng.uniform(0.4, 1.6, size=n)
    t = np.stack([np.cos(ang), -np.sin(ang)], 1)  # (col, row) direction; +y is up
    X = _pixel_centres(size)
    h = np.zeros(len(X))
    for k in range(n):  # vectorised over pixels; a few dozen grooves
        d = X - c[k]
        d -= np.round(d)  # periodic
        along = d @ t[k]
        across = d @ np.array([-t[k, 1], t[k, 0]])
        half = length[k] / 2
        win = np.where(np.abs(along) < half, np.sin(np.pi * (along / half + 1) / 2), 0.0)
        h -= depth[k] * win * np.exp(-((across / p.groove_width) ** 2))
    return h.reshape(size, size)


def _aniso_noise(rng, p: OtherParams, size: int, base: int = 256) -> np.ndarray:
    k = np.fft.fftfreq(base) * base  # cycles per patch
    kx, ky = k[None, :], k[:, None]
    a = p.noise_angle
    # features elongated along `a` have their spectrum elongated across it
    ka = kx * math.cos(a) - (-ky) * math.sin(a)
    kb = kx * math.sin(a) + (-ky) * math.cos(a)
    f0 = 1.0 / p.noise_wavelength
    sa, sb = f0 / p.noise_anisotropy, f0
    tf = np.exp(-0.5 * ((ka / sa) ** 2 + (kb / sb) ** 2)) * (1 - np.exp(-0.5 * (kx**2 + ky**2) / 4))
    spec = np.fft.fft2(rng.standard_normal((base, base))) * tf
    n = np.real(np.fft.ifft2(fourier_resample(spec, size)))
    sd = np.sqrt(np.sum(tf**2)) / base
    return p.noise_amp * n / max(sd, 1e-12)


def other_height(params: OtherParams, size: int = 256, seed: int = 0) -> np.ndarray:
    """Height map (size, size) float32 (row 0 = top, +y), deterministic per seed, the same
    geometry at every resolution."""
    if int(size) != size or not 16 <= size <= 4096:
        raise DrlabInputError(f"other generator size {size!r} must be an integer in [16, 4096]")
    if params.pore_count < 1 or params.pore_radius <= 0 or params.groove_width <= 0:
        raise DrlabInputError("other generator: pore_count >= 1, pore_radius > 0, groove_width > 0")
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), 0x07E2]).spawn(3)]
    h = _worley(rngs[0], params, size) + _grooves(rngs[1], params, size)
    h = h + _aniso_noise(rngs[2], params, size)
    return h.astype(np.float32)
