"""Light calibration from mirror spheres: exact geometry on synthetic rays, then the full
pipeline on rigs rendered by Mitsuba (mirror spheres + small sphere emitter)."""

import numpy as np
import pytest

from drlab.framework.render.cameras import Camera, look_at
from drlab.runs.wrinkles.lightcal import (
    closest_point_to_rays,
    estimate_point_light,
    pixel_rays,
    project,
    refine_point_light,
    reflected_ray,
)
from drlab.scenes.light_rig import LightRig


def test_closest_point_to_rays_is_exact_for_concurrent_rays():
    rng = np.random.default_rng(0)
    P = np.array([0.3, -0.2, 1.7])
    O = rng.normal(size=(4, 3))
    L = (P - O) / np.linalg.norm(P - O, axis=1, keepdims=True)
    assert np.allclose(closest_point_to_rays(O, L), P, atol=1e-10)


def test_projection_round_trip_and_reflection_law():
    cam = Camera("witness", look_at([0.5, -2.0, 1.5], [0, 0, 0.2], up=(0, 0, 1)), 35.0, 320, 200)
    pix = np.array([[10.5, 20.25], [160.0, 100.0], [300.0, 190.0]])
    o, d = pixel_rays(cam, pix[:, 0], pix[:, 1])
    assert np.allclose(project(cam, o + 2.5 * d), pix, atol=1e-9)
    sphere = {"center": [0.0, 0.0, 0.2], "radius": 0.3}
    c = project(cam, np.array(sphere["center"]))
    O, L = reflected_ray(cam, sphere, c)
    # at the sphere's image centre the normal points (almost) at the camera: L ~ V
    V = cam.origin - O
    V /= np.linalg.norm(V)
    assert np.dot(L, V) > 0.999
    # reflection law: angle(N, V) == angle(N, L) and N, V, L coplanar
    O, L = reflected_ray(cam, sphere, c + [25.0, -10.0])
    N = (O - sphere["center"]) / 0.3
    V = cam.origin - O
    V /= np.linalg.norm(V)
    assert np.dot(N, V) == pytest.approx(np.dot(N, L), abs=1e-12)
    assert abs(np.dot(np.cross(N, V), L)) < 1e-12


@pytest.fixture(scope="module")
def rig():
    return LightRig(spp=8)


LIGHTS = [np.array([0.3, 0.4, 2.0]), np.array([-0.6, 0.7, 1.5])]


@pytest.mark.parametrize("P", LIGHTS)
def test_light_from_rendered_rig_within_half_a_percent(rig, P):
    imgs = rig.render(P, seed=3)
    assert len(imgs) == 2 and imgs[0].shape == (rig.height, rig.width, 3)
    est = estimate_point_light(imgs, rig.cameras, rig.spheres)
    rel = np.linalg.norm(est - P) / np.linalg.norm(P)
    print(f"light {P}: estimate {est}, relative error {rel:.4%}")
    assert est.shape == (3,)
    assert rel < 0.005


def test_refinement_keeps_the_estimate_within_one_percent(rig):
    P = LIGHTS[0]
    imgs = rig.render(P, seed=11)
    p0 = estimate_point_light(imgs, rig.cameras, rig.spheres) + np.array([0.02, -0.015, 0.03])
    est, info = refine_point_light(imgs, rig, p0, iters=2, seed=5, verify_seeds=1, verify_spp=8)
    hist = info["history"]
    rel0 = np.linalg.norm(p0 - P) / np.linalg.norm(P)
    rel = np.linalg.norm(est - P) / np.linalg.norm(P)
    print(f"perturbed start {rel0:.3%} -> refined {rel:.3%}; rms px {hist}; {info}")
    assert hist[-1] < hist[0]
    assert rel < 0.01 < rel0
    assert info["kept"] == "refined"
    assert info["rerender_error_refined"] < 0.8 * info["rerender_error_plain"]


class _FakeRig:
    """A 'rig' whose renders are the light position itself; `detect_all` is patched so that a
    render's highlight is A p plus Monte Carlo-like noise that depends on (seed, spp)."""

    cameras, spheres, spp = [None], [None], 8

    def render(self, p, spp=None, seed=0):
        return [np.array([*p, seed, spp or self.spp], np.float64)]


def _fake_detect(imgs, cams, sph):
    x = imgs[0]
    p, seed, spp = x[:3], int(x[3]), x[4]
    A = np.array([[40.0, 3, 1], [-2, 35, 4], [1, -3, 30], [20, 10, -5]])
    noise = np.random.default_rng(seed).normal(size=4) * 0.5 / np.sqrt(spp / 8)
    c = A @ p + noise
    return [(0, 0, c[:2]), (0, 1, c[2:])]


def test_refinement_never_returns_a_worse_rerender_error(monkeypatch):
    """Keep-the-better: started at the true light, Gauss-Newton on one seed's noisy renders
    moves away; the independent re-render exposes it and the plain estimate is returned. From
    a clearly wrong start the refined point is kept. Either way the returned point's verified
    re-render error is the smaller one."""
    from drlab.runs.wrinkles import lightcal

    monkeypatch.setattr(lightcal, "detect_all", _fake_detect)
    rig = _FakeRig()
    P = np.array([0.3, 0.4, 2.0])
    obs_imgs = rig.render(P, spp=10**6, seed=99)  # a noise-free capture
    kept = []
    for start in (P, P + [0.05, -0.04, 0.06]):
        for seed in range(4):
            est, info = lightcal.refine_point_light(obs_imgs, rig, start, iters=3, seed=seed)
            kept.append(info["kept"])
            e_plain, e_ref = info["rerender_error_plain"], info["rerender_error_refined"]
            if info["kept"] == "plain":
                assert np.array_equal(est, start) and e_ref >= 0.8 * e_plain
            else:
                assert e_ref < 0.8 * e_plain
    assert "plain" in kept[:4] and kept[4:] == ["refined"] * 4


def test_missing_highlight_names_camera_and_sphere(rig):
    imgs = [im.copy() for im in rig.render(LIGHTS[0], seed=3)]
    from drlab.runs.wrinkles.lightcal import sphere_mask

    m = sphere_mask(rig.cameras[1], rig.spheres[0], shrink_px=0)
    imgs[1][m] = 0.01  # paint the reflection out
    with pytest.raises(ValueError, match="camera 1 on sphere 0"):
        estimate_point_light(imgs, rig.cameras, rig.spheres)


def test_weighted_triangulation_weights_each_ray_by_its_inverse_variance(monkeypatch):
    """Three rays that miss each other, with sensitivities 1, 2 and 4: the weighted point is
    the least-squares point under weights 1 / sigma^2 (solved here independently, as one
    stacked linear least-squares problem), not the unweighted one nor a 1 / sigma weighting."""
    import numpy as np

    from drlab.runs.wrinkles import lightcal

    O = np.array([[0.0, 0, 0], [1.0, 0, 0.2], [0, 1.0, -0.3]])
    L = np.array([[0.0, 0, 1], [-0.6, 0, 0.8], [0, -0.6, 0.8]])
    sig = {0: 1.0, 1: 2.0, 2: 4.0}
    monkeypatch.setattr(lightcal, "reflected_ray", lambda cam, sph, c: (O[c], L[c]))
    monkeypatch.setattr(lightcal, "ray_sensitivity", lambda cam, sph, c, P: sig[c])
    det = [(0, 0, 0), (0, 0, 1), (0, 0, 2)]

    def lsq(w):
        A = np.concatenate([np.sqrt(wi) * (np.eye(3) - np.outer(l, l)) for wi, l in zip(w, L)])
        b = np.concatenate(
            [np.sqrt(wi) * (np.eye(3) - np.outer(l, l)) @ o for wi, o, l in zip(w, O, L)]
        )
        return np.linalg.lstsq(A, b, rcond=None)[0]

    s = np.array([1.0, 2.0, 4.0])
    got = lightcal.triangulate(det, [None], [None], weighted=True)
    np.testing.assert_allclose(got, lsq(1 / s**2), atol=1e-10)
    np.testing.assert_allclose(
        lightcal.triangulate(det, [None], [None]), lsq(np.ones(3)), atol=1e-10
    )
    assert np.linalg.norm(lsq(1 / s**2) - lsq(1 / s)) > 1e-2  # the law is seen
    assert np.linalg.norm(lsq(1 / s**2) - lsq(np.ones(3))) > 1e-2


def test_median_polish_recovers_an_additive_table_with_one_outlying_cell():
    """f = row + col exactly, but for one cell off by +5 (a highlight cut by the silhouette)
    and one NaN (a highlight not found): the polish gives row + col back in every other cell
    (its split between row and column is free by a constant), the outlier's whole error stays
    in its own residual, and the NaN stays NaN. A least-squares (means) fit would spread the
    outlier over its row and column."""
    from drlab.runs.wrinkles.lightcal import median_polish

    rng = np.random.default_rng(3)
    row0, col0 = rng.normal(size=5), rng.normal(size=4)
    f = row0[:, None] + col0[None, :]
    f[2, 1] += 5.0
    f[4, 3] = np.nan
    row, col, res = median_polish(f)
    fit = row[:, None] + col[None, :]
    good = np.ones(f.shape, bool)
    good[2, 1] = good[4, 3] = False
    np.testing.assert_allclose(fit[good], (row0[:, None] + col0[None, :])[good], atol=1e-12)
    assert res[2, 1] == pytest.approx(5.0, abs=1e-12)
    assert np.isnan(res[4, 3]) and np.abs(res[good]).max() < 1e-12
