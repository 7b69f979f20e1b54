"""Photometric stereo: exact recovery on analytic Lambertian images, cast-shadow detection
(analytic and on a displaced mesh), < 3 degrees on patches rendered by Mitsuba, and normal
integration (Frankot-Chellappa, Poisson) checked in absolute units (a scale error fails)."""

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
    # absolute agreement, not only correlation: a height (or gradient) off by a factor fails
    assert np.abs(rec - z).max() < 1e-3 * np.ptp(z)
    assert np.abs(frankot_chellappa(2 * p, 2 * q) - z).max() > 0.3 * np.ptp(z)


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
    zt = zt - zt.mean()
    assert np.corrcoef(z.ravel(), zt.ravel())[0, 1] > 0.98
    # in world units: the least-squares scale of the reconstruction is 1 (+-10%)
    scale = float(np.sum(z * zt) / np.sum(zt * zt))
    print(f"height scale ratio {scale:.3f}")
    assert 0.9 < scale < 1.1


def test_partial_cast_shadows_are_detected_and_left_out():
    """Analytic Lambertian images under 5 lights; one light's image is darkened to 30% in a
    band (a soft cast shadow, above the attached-shadow threshold). Plain least squares is
    biased there; with cast-shadow detection the darkened observations are left out and the
    normals are exact again."""
    rng = np.random.default_rng(2)
    H = W = 24
    n = rng.normal(size=(H, W, 3)) * [0.3, 0.3, 0.2] + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    alb = np.full((H, W), 0.5)
    ys, xs = np.mgrid[0:H, 0:W]
    pts = np.stack([(xs - W / 2) * 0.02, (H / 2 - ys) * 0.02, np.zeros((H, W))], -1)
    lights = np.concatenate([LIGHTS, [[0.0, 0.0, 2.0]]])
    E = np.array([3.0, 4.0, 5.0, 2.0, 4.0])
    imgs = _analytic(n, alb, pts, lights, E)
    assert (imgs > 0).all()  # no attached shadows: only the cast shadow below
    shadow = np.zeros((H, W), bool)
    shadow[8:14] = True
    imgs[1][shadow] *= 0.3
    plain, _, _ = photometric_stereo(imgs, lights, pts, E)
    est, _, valid, used = photometric_stereo(
        imgs, lights, pts, E, cast_shadows=True, return_mask=True
    )
    e_plain = angular_error_deg(plain, n)[shadow].mean()
    e_cast = angular_error_deg(est, n)[shadow].mean()
    print(f"in the shadow: {e_plain:.2f} deg plain, {e_cast:.4f} deg with detection")
    assert e_plain > 3.0 and e_cast < 1e-3
    assert not used[1][shadow].any() and used[:, ~shadow].all()
    # shadows only darken: a light BRIGHTER than the fit there (a highlight, interreflection)
    # is no cast-shadow candidate and stays in use (the others, darker than a fit it pulls
    # up, may be left out)
    bright = imgs.copy()
    bright[1][shadow] = imgs[1][shadow] / 0.3 * 1.5
    _, _, _, used = photometric_stereo(bright, lights, pts, E, cast_shadows=True, return_mask=True)
    assert used[1][shadow].all() and used[:, ~shadow].all()


def test_geometry_mode_patch_with_cast_shadows():
    """A displaced mesh (real geometry) under grazing-ish lights casts shadows: detection leaves
    observations out and does not do worse than thresholding alone."""
    from drlab.scenes.skin_patch import SkinPatch

    sp = SkinPatch(96, mode="geometry", spp=16, height_scale=0.008)
    h = simulate(SimParams(pore_distance=0.12, noise_strength=0.1), 96, seed=4)
    L = np.array([[1.2, 0.0, 0.8], [-0.7, 1.0, 0.9], [-0.6, -1.0, 0.9], [0.2, 0.3, 1.8]])
    imgs = np.stack([sp.render(h, light_pos=l).numpy() for l in L])
    E = [sp.intensity] * 4
    ref = sp.normals(h)
    n0, _, v0 = photometric_stereo(imgs, L, sp.pixel_points(), E)
    n1, _, v1, used = photometric_stereo(
        imgs, L, sp.pixel_points(), E, cast_shadows=True, return_mask=True
    )
    e0 = np.nanmean(angular_error_deg(n0, ref, v0))
    e1 = np.nanmean(angular_error_deg(n1, ref, v1))
    print(
        f"geometry mode: {e0:.3f} deg threshold only, {e1:.3f} deg with detection, "
        f"{1 - used.mean():.4f} of the observations left out"
    )
    assert 1 - used.mean() > 0.001 and e1 <= 1.02 * e0 + 0.02 and e1 < 6.0


def test_poisson_integration_is_exact_on_a_quadratic_given_its_analytic_gradients():
    """The scheme matches z[c+1] - z[c] with the mean of the two pixels' gradients (the
    trapezoid rule), which is exact where the gradient is linear: any quadratic surface comes
    back to round-off, on a non-square grid and with rows and columns treated alike."""
    from drlab.runs.wrinkles.photometric_stereo import poisson_integrate

    r, c = np.mgrid[0:23, 0:31].astype(np.float64)
    z = 0.013 * c**2 - 0.021 * r**2 + 0.017 * r * c + 0.3 * c - 0.2 * r
    p = 2 * 0.013 * c + 0.017 * r + 0.3  # dz/dcol at the pixel centres
    q = -2 * 0.021 * r + 0.017 * c - 0.2  # dz/drow
    rec = poisson_integrate(p, q)
    assert np.abs(rec - (z - z.mean())).max() < 1e-9 * np.ptp(z)
    # transposing the problem transposes the answer
    np.testing.assert_allclose(poisson_integrate(q.T, p.T).T, rec, atol=1e-9 * np.ptp(z))


def test_a_pixel_left_with_two_lights_is_not_valid_and_three_suffice():
    """Four lights on a flat patch; in the left third two lights are shadowed (black), in the
    middle third one: two observations cannot fix a normal, so the left third is not valid,
    while the middle third (three lights) is solved exactly, as is the unshadowed rest."""
    H, W = 6, 9
    n = np.zeros((H, W, 3))
    n[..., 2] = 1.0
    alb = np.full((H, W), 0.5)
    ys, xs = np.mgrid[0:H, 0:W]
    pts = np.stack([(xs - W / 2) * 0.02, (H / 2 - ys) * 0.02, np.zeros((H, W))], -1)
    E = np.ones(4)
    imgs = _analytic(n, alb, pts, LIGHTS, E)
    imgs[1:3, :, :3] = 0.0  # lights 1 and 2 cast a shadow over the left third
    imgs[0, :, 3:6] = 0.0  # light 0 over the middle third
    est, a, valid = photometric_stereo(imgs, LIGHTS, pts, E)
    assert not valid[:, :3].any()
    assert valid[:, 3:].all()
    err = angular_error_deg(est, n, valid)
    assert np.nanmax(err[:, 3:]) < 1e-4
    np.testing.assert_allclose(a[:, 3:], 0.5, rtol=1e-8)
