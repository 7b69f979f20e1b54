"""The checks of `drlab fit wrinkles` that need no relief model (`runs/wrinkles/selfcheck.py`):
photometric stereo's albedo, relief slope and tilt against exact answers on captures shaded
here (a Lambertian height field with analytic normals, point lights with inverse-square
fall-off), and the warnings a fit gets when its albedo, relief or depth disagree."""

import numpy as np
import pytest

from drlab.runs.wrinkles import selfcheck

LIGHTS = np.array([[0.8, 0.0, 1.5], [-0.4, 0.7, 1.6], [-0.5, -0.6, 1.7], [0.35, 0.75, 1.9]])
E = np.array([4.0, 3.0, 5.0, 2.0])
ALBEDO = np.array([0.6, 0.45, 0.4])
SIDE = 0.6


def _capture(n: int, height, grad, albedo=ALBEDO):
    """Lambert radiance (K, n, n, 3) of z = height(x, y) (world units) with exact normals from
    grad(x, y) -> (dz/dx, dz/dy), and those unit normals (n, n, 3)."""
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid((c - 0.5) * SIDE, (0.5 - c) * SIDE)
    gx, gy = grad(x, y)
    nrm = np.stack([-gx, -gy, np.ones_like(x)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    p = np.stack([x, y, height(x, y)], -1)
    imgs = []
    for l, e in zip(LIGHTS, E):
        d = l - p
        r2 = (d * d).sum(-1)
        cos = np.maximum((nrm * d).sum(-1) / np.sqrt(r2), 0)
        imgs.append(albedo / np.pi * e * (cos / r2)[..., None])
    return np.stack(imgs).astype(np.float32), nrm


def test_photometric_check_measures_albedo_slope_and_tilt_exactly():
    k = 2 * np.pi / 0.05  # grooves 0.05 wide, 0.004 deep: mean slope ~9 degrees
    a = 0.002
    imgs, nrm = _capture(
        96, lambda x, y: a * np.sin(k * x), lambda x, y: (a * k * np.cos(k * x), 0 * y)
    )
    ps, amap = selfcheck.photometric_check(list(imgs), LIGHTS, E, SIDE, q=2.0)
    assert np.abs(amap - 1).max() < 5e-3 and ps["albedo_spread"] < 5e-3  # uniform (z = 0 points)
    assert np.allclose(ps["albedo_linear"], 2.0 * ALBEDO, rtol=2e-3), ps  # times q
    true_slope, true_tilt = selfcheck.mean_slope_deg(nrm)
    assert 8 < true_slope < 12
    assert abs(ps["relief_slope_deg"] - true_slope) < 0.02 * true_slope, (ps, true_slope)
    assert ps["tilt_deg"] < 0.5 and ps["valid_fraction"] == 1.0
    # a tilted plane: no relief, a tilt of atan(0.15); photometric stereo takes the points on
    # z = 0 (the fit's frame), which is +-0.045 off here: a few per cent of the tilt
    imgs, _ = _capture(64, lambda x, y: 0.15 * x, lambda x, y: (0.15 + 0 * x, 0 * y))
    ps, _ = selfcheck.photometric_check(list(imgs), LIGHTS, E, SIDE)
    assert abs(ps["tilt_deg"] / np.degrees(np.arctan(0.15)) - 1) < 0.05, ps
    assert ps["relief_slope_deg"] < 0.5 and np.allclose(ps["albedo_linear"], ALBEDO, rtol=2e-3)
    assert selfcheck.photometric_check(list(imgs[:2]), LIGHTS[:2], E[:2], SIDE) == (None, None)


def test_photometric_check_resamples_large_captures():
    imgs, _ = _capture(600, lambda x, y: 0 * x, lambda x, y: (0 * x, 0 * y))
    ps, amap = selfcheck.photometric_check(list(imgs), LIGHTS, E, SIDE)
    assert ps["size"] == selfcheck.MAX_SIZE and amap.shape == (selfcheck.MAX_SIZE,) * 2
    assert ps["size"] == selfcheck.MAX_SIZE and np.allclose(ps["albedo_linear"], ALBEDO, rtol=3e-3)


def test_albedo_map_and_its_removal():
    """An albedo of 1 + 0.3 sin(2 pi x / 0.4) over grooves: the map is that factor over its
    mean (a relief does not leak into it), its spread the factor's robust half-range, and the
    captures divided by it are those of the mean albedo."""
    k, a = 2 * np.pi / 0.05, 0.002
    c = (np.arange(96) + 0.5) / 96
    x = np.meshgrid((c - 0.5) * SIDE, (0.5 - c) * SIDE)[0]
    f = 1 + 0.3 * np.sin(2 * np.pi * x / 0.4)
    relief = (lambda x, y: a * np.sin(k * x), lambda x, y: (a * k * np.cos(k * x), 0 * y))
    imgs, _ = _capture(96, *relief, albedo=ALBEDO * f[..., None])
    plain, _ = _capture(96, *relief, albedo=ALBEDO * f.mean())
    ps, amap = selfcheck.photometric_check(list(imgs), LIGHTS, E, SIDE)
    inner = (slice(1, -1), slice(1, -1))  # (the 3 x 3 median's edge rows)
    assert np.abs(amap - f / f.mean())[inner].max() < 0.01
    p10, p90 = np.percentile(f / f.mean(), [10, 90])
    assert ps["albedo_spread"] == pytest.approx((p90 - p10) / 2, rel=0.02)
    out = selfcheck.divide_albedo_map(list(imgs), amap)
    for o, want in zip(out, plain):
        assert np.abs(o - want)[inner].max() < 0.01 * want.max()


def test_the_albedo_map_is_removed_only_when_it_varies_and_the_patch_is_flat():
    ps = {"albedo_spread": 0.2, "tilt_deg": 0.5}
    assert selfcheck.remove_albedo_map(ps)
    assert not selfcheck.remove_albedo_map({**ps, "albedo_spread": 0.05})  # a tilt's error
    assert not selfcheck.remove_albedo_map({**ps, "tilt_deg": 8.0})
    assert not selfcheck.remove_albedo_map(None)


def test_depth_at_bound():
    b = (0.25, 4.0)
    assert selfcheck.depth_at_bound(0.25, b) == "lower"
    assert selfcheck.depth_at_bound(4.0, b) == "upper"
    assert selfcheck.depth_at_bound(0.2502, b) == "lower"  # within 1e-3 of the log range
    assert selfcheck.depth_at_bound(0.26, b) is None and selfcheck.depth_at_bound(1.0, b) is None


PS = {"albedo_linear": [0.6, 0.45, 0.4], "relief_slope_deg": 10.0, "tilt_deg": 0.5}


@pytest.mark.parametrize(
    "ps, albedo, slope, bound, n, words",
    [
        (PS, [0.59, 0.44, 0.395], 11.0, None, 0, []),  # agrees: no warning
        (None, [0.1, 0.1, 0.1], 50.0, None, 0, []),  # no photometric stereo (< 3 lights)
        (PS, [0.45, 0.34, 0.30], 11.0, None, 1, ["albedo is -25 %"]),
        (PS, [0.6, 0.45, 0.4], 2.0, None, 1, ["mean slope is 2 degrees"]),
        (PS, [0.6, 0.45, 0.4], 35.0, None, 1, ["mean slope is 35 degrees"]),
        (
            {**PS, "relief_slope_deg": 0.01},
            [0.6, 0.45, 0.4],
            0.5,
            "lower",
            2,
            ["lower end", "flat"],
        ),
        ({**PS, "tilt_deg": 8.0}, [0.6, 0.45, 0.4], 10.0, None, 1, ["8.0 degrees from +z"]),
        (None, [0.6, 0.45, 0.4], 10.0, "upper", 1, ["upper end", "deeper"]),
    ],
)
def test_fit_warnings(ps, albedo, slope, bound, n, words):
    msgs = selfcheck.fit_warnings(ps, albedo, slope, bound)
    assert len(msgs) == n, msgs
    for w in words:
        assert any(w in m for m in msgs), (w, msgs)


@pytest.mark.parametrize("loss, n", [(0.16, 0), (0.9, 1)])
def test_a_texture_loss_no_simulated_capture_reaches_warns(loss, n):
    """Probe 59's Gaussian grooves: texture loss 0.42-1.05 (0.02-0.16 on captures of the
    simulator's and other generators' reliefs), 40 % of the relief recovered, slope ratio 0.45
    and albedo 4.7 % low, inside the other checks' bounds: no warning had said so."""
    msgs = selfcheck.fit_warnings(PS, [0.59, 0.44, 0.395], 11.0, None, loss)
    assert len(msgs) == n, msgs
    assert all("texture loss is 0.9 " in m for m in msgs), msgs
