"""Photometric stereo: exact recovery on analytic Lambertian images, < 3 degrees on patches
rendered by Mitsuba, and normal integration (Frankot-Chellappa, Poisson)."""

import numpy as np
import pytest

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import SimParams, simulate
from drlab.runs.wrinkles.photometric_stereo import (
    angular_error_deg,
    frankot_chellappa,
    integrate_normals,
    photometric_stereo,
)

LIGHTS = np.array([[0.8, 0.0, 1.5], [-0.6, 0.6, 1.5], [-0.4, -0.7, 1.6], [0.3, 0.8, 1.8]])


def _analytic(normals, albedo, points, lights, E):
    d = lights[:, None, None, :] - points[None]
    r2 = (d**2).sum(-1)
    l = d / np.sqrt(r2)[..., None]
    cos = np.maximum((normals[None] * l).sum(-1), 0)
    return albedo[None] / np.pi * E[:, None, None] * cos / r2


def test_exact_on_analytic_lambertian_images_with_attached_shadows():
    rng = np.random.default_rng(0)
    H = W = 24
    n = rng.normal(size=(H, W, 3)) * [0.5, 0.5, 0.2] + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    alb = rng.uniform(0.2, 0.8, size=(H, W))
    ys, xs = np.mgrid[0:H, 0:W]
    pts = np.stack([(xs - W / 2) * 0.02, (H / 2 - ys) * 0.02, np.zeros((H, W))], -1)
    lights = np.concatenate([LIGHTS, [[0.0, 0.0, 2.0], [1.5, 1.5, 0.3]]])  # the last grazes
    E = np.array([3.0, 4.0, 5.0, 2.0, 1.0, 6.0])
    imgs = _analytic(n, alb, pts, lights, E)
    assert (imgs == 0).any()  # some attached shadows
    est, a, valid = photometric_stereo(imgs, lights, pts, E)
    err = angular_error_deg(est, n, valid)
    assert valid.mean() > 0.95
    assert np.nanmax(err) < 1e-4  # degrees (arccos near 1 limits precision)
    assert np.allclose(a[valid], alb[valid], rtol=1e-8)


def test_needs_three_images():
    with pytest.raises(DrlabInputError, match=">= 3"):
        photometric_stereo(np.zeros((2, 4, 4)), LIGHTS[:2], np.zeros((4, 4, 3)))


def test_frankot_chellappa_inverts_periodic_central_differences():
    rng = np.random.default_rng(1)
    z = rng.normal(size=(32, 32))
    z = np.real(
        np.fft.ifft2(
            np.fft.fft2(z) * np.exp(-0.02 * np.add.outer(np.arange(32) ** 2, np.arange(32) ** 2))
        )
    )
    z -= z.mean()
    p = (np.roll(z, -1, 1) - np.roll(z, 1, 1)) / 2
    q = (np.roll(z, -1, 0) - np.roll(z, 1, 0)) / 2
    rec = frankot_chellappa(p, q)
    assert np.corrcoef(rec.ravel(), z.ravel())[0, 1] > 0.999


def test_poisson_integration_of_a_non_periodic_surface():
    ys, xs = np.mgrid[0:40, 0:40] / 40.0
    z = 0.3 * xs**2 + 0.2 * np.sin(3 * ys) + 0.1 * xs * ys
    n = np.stack(
        [-np.gradient(z, axis=1), np.gradient(z, axis=0), np.ones_like(z)], -1
    )  # rows go to -y
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rec = integrate_normals(n, 1.0, method="poisson")
    zt = z - z.mean()
    assert np.abs(rec - zt).max() < 0.02 * np.ptp(zt)


def test_rendered_patch_normals_within_three_degrees_and_height_recovered():
    from drlab.scenes.skin_patch import SkinPatch

    sp = SkinPatch(128, spp=16)
    h = simulate(SimParams(pore_distance=0.1), 128, seed=3)
    imgs = np.stack([sp.render(h, light_pos=l).numpy() for l in LIGHTS])
    n, alb, valid = photometric_stereo(imgs, LIGHTS, sp.pixel_points(), [sp.intensity] * 4)
    err = angular_error_deg(n, sp.normals(h), valid)
    print(f"mean angular error {np.nanmean(err):.3f} deg, valid {valid.mean():.3f}")
    assert np.nanmean(err) < 3.0
    assert np.nanmedian(alb) == pytest.approx(sp.albedo_linear.mean(), rel=0.02)
    z = integrate_normals(n, sp.side / sp.size)
    zt = h * sp.height_scale
    assert np.corrcoef(z.ravel(), (zt - zt.mean()).ravel())[0, 1] > 0.98
