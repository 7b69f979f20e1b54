"""The held-out target family `hatchgen` (cross-hatched furrows): deterministic per seed, the
same geometry at every resolution, furrows where its parameters put them, bad parameters
refused in one line."""

import math

import numpy as np
import pytest

from drlab.framework.errors import DrlabInputError
from drlab.runs.wrinkles.hatchgen import HatchParams, hatch_height, random_hatch_params


def test_deterministic_per_seed_and_seeds_differ():
    p = random_hatch_params(np.random.default_rng(3))
    a, b = hatch_height(p, 64, seed=5), hatch_height(p, 64, seed=5)
    assert np.array_equal(a, b)
    assert not np.allclose(a, hatch_height(p, 64, seed=6))
    assert a.dtype == np.float32 and a.shape == (64, 64) and a.max() <= 0.0


def test_same_geometry_at_every_resolution():
    # pixel (i, j) of a 64-px map has the centre of pixel (3i+1, 3j+1) of the 192-px map
    p = random_hatch_params(np.random.default_rng(11))
    lo, hi = hatch_height(p, 64, seed=2), hatch_height(p, 192, seed=2)
    np.testing.assert_allclose(hi[1::3, 1::3], lo, atol=1e-5)


def test_one_straight_set_puts_furrows_at_its_spacing():
    # one set along x (angle 0): furrows at up = phase offset + k * spacing, depth where asked
    p = HatchParams(
        angles=[0.0], spacings=[0.125], depths=[0.7], widths=[0.01], waviness=0.0, breakup=0.0
    )
    h = hatch_height(p, 256, seed=0)
    assert np.allclose(h, h[:, :1], atol=1e-6), "furrows along x vary along x"
    col = h[:, 0]
    assert col.min() == pytest.approx(-0.7, abs=0.02)
    spectrum = np.abs(np.fft.rfft(col - col.mean()))
    assert int(np.argmax(spectrum)) == 8  # 1 / 0.125 furrows per patch
    # rotated by 90 degrees: the same profile across the columns
    q = HatchParams(
        angles=[math.pi / 2],
        spacings=[0.125],
        depths=[0.7],
        widths=[0.01],
        waviness=0.0,
        breakup=0.0,
    )
    r = hatch_height(q, 256, seed=0)
    assert np.allclose(r, r[:1, :], atol=1e-6)


def test_an_oblique_set_runs_at_its_angle_with_y_up():
    """A set at +45 degrees (+y up, row 0 the top) rises to the right: the height is constant
    along the steps (row - 1, column + 1) on the 45-degree lines and not along the
    other diagonal; at -45 degrees the other way round."""
    for a in (math.pi / 4, -math.pi / 4):
        p = HatchParams(
            angles=[a], spacings=[0.1], depths=[0.7], widths=[0.01], waviness=0.0, breakup=0.0
        )
        h = hatch_height(p, 128, seed=0)
        up_right = float(np.abs(h[:-1, 1:] - h[1:, :-1]).max())  # h[r - 1, c + 1] vs h[r, c]
        down_right = float(np.abs(h[1:, 1:] - h[:-1, :-1]).max())  # h[r + 1, c + 1] vs h[r, c]
        along, across = (up_right, down_right) if a > 0 else (down_right, up_right)
        assert along < 1e-5 and across > 0.1, (a, along, across)


@pytest.mark.parametrize(
    "kw,words",
    [
        ({"spacings": [0.05]}, "one entry per furrow set"),
        ({"widths": [0.0, 0.01]}, "must be > 0"),
        ({"breakup": 1.5}, "breakup 1.5"),
    ],
)
def test_bad_parameters_are_refused(kw, words):
    with pytest.raises(DrlabInputError, match=words):
        hatch_height(HatchParams(**kw), 64)
