"""Micro-geometry simulation: determinism, validation, resolution independence and that the
orientation / pore-distance parameters do what they say (measured on the output)."""

import math

import numpy as np
import pytest

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.microgeometry import (
    N_PARAMS,
    PARAM_NAMES,
    RANGES,
    SimParams,
    random_params,
    simulate,
)


def test_eleven_parameters_and_derived_quantities():
    assert N_PARAMS == 11 and len(PARAM_NAMES) == 11
    p = SimParams(orient_u=0.3, orient_v=0.4)
    assert p.angle == pytest.approx(math.atan2(0.4, 0.3))
    assert p.uniform_strength == pytest.approx(0.5)


def test_deterministic_per_seed_and_seeds_differ():
    p = SimParams(pore_distance=0.1)
    a, b = simulate(p, 128, seed=3), simulate(p, 128, seed=3)
    c = simulate(p, 128, seed=4)
    assert a.dtype == np.float32 and a.shape == (128, 128)
    assert np.array_equal(a, b)
    assert np.abs(a - c).mean() > 0.1 * a.std()
    assert np.isfinite(a).all()


@pytest.mark.parametrize(
    "kw,word",
    [
        ({"pore_distance": 0.5}, "pore_distance"),
        ({"noise_frequency": 100.0}, "noise_frequency"),
        ({"pore_blend": -0.1}, "pore_blend"),
        ({"orient_u": 0.9, "orient_v": 0.9}, "orient"),
        ({"wrinkle_width": float("nan")}, "wrinkle_width"),
    ],
)
def test_invalid_parameters_raise_clear_errors(kw, word):
    with pytest.raises(DrlabInputError, match=word):
        simulate(SimParams(**kw), 64)


def test_unit_cube_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = random_params(rng)
        q = SimParams.from_unit(p.to_unit())
        assert np.allclose(p.to_vector(), q.to_vector())
    z = SimParams.from_unit(np.ones(11))  # corner: (u, v) projected onto the unit disk
    assert math.hypot(z.orient_u, z.orient_v) == pytest.approx(1.0)
    for n in PARAM_NAMES:
        lo, hi = RANGES[n]
        assert lo <= getattr(z, n) <= hi


def test_256_and_512_are_the_same_map():
    p = SimParams(pore_distance=0.1)
    a = simulate(p, 256, seed=1)
    b = simulate(p, 512, seed=1).reshape(256, 2, 256, 2).mean((1, 3))
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99


def _grad_energy(h):
    gx = np.roll(h, -1, 1) - h
    gy = np.roll(h, -1, 0) - h
    return (gx**2).mean(), (gy**2).mean()


def test_orientation_controls_wrinkle_direction():
    base = dict(pore_distance=0.08, continuation=0.8, noise_strength=0.0, pore_width=0.08)
    horiz = simulate(SimParams(orient_u=0.95, orient_v=0.0, **base), 128, seed=0)  # angle 0
    vert = simulate(SimParams(orient_u=0.0, orient_v=0.95, **base), 128, seed=0)  # angle 90
    ex, ey = _grad_energy(horiz)
    assert ey > 1.5 * ex  # horizontal lines: height changes across rows
    ex, ey = _grad_energy(vert)
    assert ex > 1.5 * ey
    iso = simulate(SimParams(orient_u=0.0, orient_v=0.0, **base), 128, seed=0)
    ex, ey = _grad_energy(iso)
    assert 0.6 < ex / ey < 1.6


def _line_angle_deg(h):
    """The dominant line direction of a height map, degrees in [0, 180), +y up (row 0 at the
    top): the structure tensor's minor eigenvector (lines run across the height gradient)."""
    gx = (np.roll(h, -1, 1) - np.roll(h, 1, 1)) / 2
    gy = -(np.roll(h, -1, 0) - np.roll(h, 1, 0)) / 2
    jxx, jyy, jxy = (gx * gx).mean(), (gy * gy).mean(), (gx * gy).mean()
    return math.degrees((0.5 * np.arctan2(2 * jxy, jxx - jyy) + np.pi / 2) % np.pi)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_oblique_orientations_point_the_lines_and_the_pores_their_way(sign):
    """At (u, v) = (0.7, +-0.7) (45 / -45 degrees, +y up) the wrinkle lines (graph
    continuation) and, alone, the stretched pores (continuation 0, pore_skew 1) run at 45 / 135
    degrees, within 3 (measured 44.1-45.1 and 133.7-134.9 over three seeds). 0 and 90 degrees
    (the test above) cannot tell a mirrored convention."""
    want = 45.0 if sign > 0 else 135.0
    u, v = 0.67, 0.67 * sign
    lines = SimParams(
        orient_u=u, orient_v=v, pore_distance=0.08, continuation=0.8, noise_strength=0.0,
        pore_width=0.08,
    )  # fmt: skip
    pores = SimParams(
        orient_u=u, orient_v=v, continuation=0.0, wrinkle_width=0.02, pore_blend=0.0,
        pore_skew=1.0, pore_width=0.3, noise_strength=0.0,
    )  # fmt: skip
    for p in (lines, pores):
        for seed in (0, 1):
            got = _line_angle_deg(simulate(p, 128, seed=seed).astype(np.float64))
            assert abs(got - want) < 3.0, (p, seed, got)


def _mean_frequency(h):
    f = np.abs(np.fft.fft2(h - h.mean())) ** 2
    k = np.fft.fftfreq(h.shape[0]) * h.shape[0]
    kr = np.sqrt(k[None, :] ** 2 + k[:, None] ** 2)
    return (f * kr).sum() / f.sum()


def test_pore_distance_sets_the_feature_scale():
    kw = dict(noise_strength=0.0)
    fine = _mean_frequency(simulate(SimParams(pore_distance=0.04, **kw), 128, seed=0))
    coarse = _mean_frequency(simulate(SimParams(pore_distance=0.16, **kw), 128, seed=0))
    assert fine > 1.5 * coarse


def test_second_level_adds_finer_detail():
    p = SimParams(pore_distance=0.12, noise_strength=0.0)
    one = simulate(p, 128, seed=0, levels=1)
    two = simulate(p, 128, seed=0, levels=2)
    assert _mean_frequency(two) > _mean_frequency(one)


# ---------------------------------------------------------------- preset library (seed C)
def test_preset_save_load_round_trip(tmp_path):
    from drlab.runs.wrinkles.presets import load_library, load_preset, save_preset

    p = SimParams(pore_distance=0.07, orient_u=0.2, orient_v=-0.5)
    d = save_preset(tmp_path / "cheek", p, meta={"source": "test"})
    q, meta = load_preset(d)
    assert np.allclose(p.to_vector(), q.to_vector()) and meta == {"source": "test"}
    from PIL import Image

    assert Image.open(d / "preview.png").size == (256, 128)
    assert set(load_library(tmp_path)) == {"cheek"}


def test_uv_interpolation_is_smooth_and_respects_anchors():
    from drlab.runs.wrinkles.presets import face_displacement, interpolate_params

    a = SimParams(pore_distance=0.05, orient_u=0.9, orient_v=0.0)
    b = SimParams(pore_distance=0.15, orient_u=-0.9, orient_v=0.0)  # same line direction as a
    anchors = [((0.1, 0.5), a), ((0.9, 0.5), b)]
    xs = np.linspace(0.1, 0.9, 9)
    ps = interpolate_params(anchors, np.stack([xs, np.full(9, 0.5)], 1), radius=0.2)
    d = np.array([p.pore_distance for p in ps])
    assert d[0] == pytest.approx(0.05, abs=0.005) and d[-1] == pytest.approx(0.15, abs=0.005)
    assert np.all(np.diff(d) > 0)
    # doubled-angle interpolation: 0 and 180 degrees do not cancel into "no orientation"
    assert all(p.uniform_strength < 0.2 for p in ps)
    m = face_displacement(anchors, size=128, tile=64, radius=0.2)
    assert m.shape == (128, 128) and np.isfinite(m).all()
    # fine pores on the left (u ~ 0.1), coarse on the right (u ~ 0.9)
    fl = np.mean([_mean_frequency(m[r : r + 32, :32]) for r in (0, 32, 64, 96)])
    fr = np.mean([_mean_frequency(m[r : r + 32, -32:]) for r in (0, 32, 64, 96)])
    assert fl > fr
    # v runs up the map (row 0 = v = 1): anchors at the bottom (v 0.1) and top (v 0.9)
    m = face_displacement([((0.5, 0.1), a), ((0.5, 0.9), b)], size=128, tile=64, radius=0.2)
    bottom = np.mean([_mean_frequency(m[-32:, c : c + 32]) for c in (0, 32, 64, 96)])
    top = np.mean([_mean_frequency(m[:32, c : c + 32]) for c in (0, 32, 64, 96)])
    assert bottom > top  # the fine pores (anchor a, v = 0.1) in the bottom rows


# ------------------------------------------------------- the independent generator (targets)
def test_other_generator_is_deterministic_and_resolution_independent():
    from drlab.runs.wrinkles.othergen import other_height, random_other_params

    p = random_other_params(np.random.default_rng(3))
    a, b = other_height(p, 128, seed=2), other_height(p, 128, seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, other_height(p, 128, seed=3))
    big = other_height(p, 256, seed=2).reshape(128, 2, 128, 2).mean((1, 3))
    assert np.corrcoef(a.ravel(), big.ravel())[0, 1] > 0.97
    with pytest.raises(DrlabInputError, match="size"):
        other_height(p, 8)


def test_other_generator_grooves_follow_their_angle():
    from drlab.runs.wrinkles.othergen import OtherParams, other_height

    kw = dict(groove_count=80, groove_kappa=50.0, pore_depth=0.0, furrow_depth=0.0, noise_amp=0.0)
    horiz = other_height(OtherParams(groove_angle=0.0, **kw), 128, seed=0)
    vert = other_height(OtherParams(groove_angle=math.pi / 2, **kw), 128, seed=0)
    ex, ey = _grad_energy(horiz)
    assert ey > 3 * ex
    ex, ey = _grad_energy(vert)
    assert ex > 3 * ey
    # oblique: +-45 degrees (+y up) run at 45 / 135 degrees, which 0 and 90 cannot tell apart
    # from their mirror images
    for a, want in ((math.pi / 4, 45.0), (-math.pi / 4, 135.0)):
        h = other_height(OtherParams(groove_angle=a, **kw), 128, seed=0).astype(np.float64)
        assert abs(_line_angle_deg(h) - want) < 5.0, (a, _line_angle_deg(h))


def test_random_orientations_are_uniform_on_the_unit_disk():
    """`random_params`' (orient_u, orient_v) are uniform on the unit disk: r^2 is uniform on
    [0, 1] and the angle uniform (20,000 draws; the binomial spread of each fraction is 0.0035,
    the bounds are 0.015). Drawn with r uniform instead, P(r^2 < 0.25) would be 0.5."""
    rng = np.random.default_rng(0)
    uv = np.array([[p.orient_u, p.orient_v] for p in (random_params(rng) for _ in range(20000))])
    r2 = (uv**2).sum(1)
    assert r2.max() <= 1.0
    for a in (0.25, 0.5, 0.75):
        assert abs((r2 < a).mean() - a) < 0.015, a
    ang = np.arctan2(uv[:, 1], uv[:, 0])
    for lo in (-math.pi, -math.pi / 2, 0.0, math.pi / 2):
        assert abs(((ang >= lo) & (ang < lo + math.pi / 2)).mean() - 0.25) < 0.015, lo


def test_splat_puts_a_weight_on_its_pixel_centres():
    """`_splat` (bilinear, periodic, pixel centres at (i + 0.5) / size): a weight at a pixel's
    centre lands wholly in that pixel ((x, y) = (column, row)); at a pixel corner a quarter in
    each of the four; across the edge of the grid it wraps."""
    from drlab.runs.wrinkles.microgeometry import _splat

    size = 8
    img = _splat(np.array([[(3 + 0.5) / size, (5 + 0.5) / size]]), np.array([2.0]), size)
    assert img[5, 3] == pytest.approx(2.0) and img.sum() == pytest.approx(2.0)
    img = _splat(np.array([[3 / size, 5 / size]]), np.array([1.0]), size)
    np.testing.assert_allclose(img[4:6, 2:4], 0.25)
    img = _splat(np.array([[0.0, 0.0]]), np.array([1.0]), size)
    np.testing.assert_allclose(img[np.ix_([7, 0], [7, 0])], 0.25)
