"""The mirror-sphere helpers of the light calibration, by their defining properties: the
tangent cone's rays graze the sphere, and the sub-pixel edge search finds a known edge."""

import numpy as np
import pytest

from drlab.runs.wrinkles.lightcal import tangent_rays
from drlab.runs.wrinkles.sphere_fit import find_edges


@pytest.mark.parametrize("ratio", [0.07, 0.3, 0.8])
def test_tangent_rays_graze_the_sphere(ratio):
    """Every ray from the origin on the tangent cone passes at exactly the radius from the
    centre (|(c - o) x d| = r for unit d), evenly around the axis; widened, just outside."""
    o = np.array([0.3, -0.2, 2.0])
    c = np.array([-0.1, 0.15, -0.4])
    r = ratio * np.linalg.norm(c - o)
    d = tangent_rays(o, c, r, 64)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    miss = np.linalg.norm(np.cross(c - o, d), axis=1)
    np.testing.assert_allclose(miss, r, rtol=1e-12)
    axis = (c - o) / np.linalg.norm(c - o)
    side = d - (d @ axis)[:, None] * axis
    ang = np.unwrap(np.arctan2(side @ np.cross(axis, side[0]), side @ side[0]))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / 64, atol=1e-9)
    wide = tangent_rays(o, c, r, 64, widen=1.01)
    assert (np.linalg.norm(np.cross(c - o, wide), axis=1) > r).all()


def test_find_edges_locates_an_antialiased_disc_edge_to_a_tenth_of_a_pixel():
    """An 8x supersampled dark disc (radius 30.37 px, centre off the pixel grid) on a light
    background, searched from outlines that start up to 0.9 px off: the found edge points lie
    at the true radius, rms < 0.12 px and mean within 0.01 px (measured 0.088 px and +0.002;
    the parabola's vertex taken on the wrong side gave 0.17 px and a 0.03-0.04 px bias)."""
    H = W = 128
    cx, cy, R, ss = 64.3, 63.7, 30.37, 8
    ys, xs = (np.mgrid[0 : H * ss, 0 : W * ss] + 0.5) / ss
    outside = ((xs - cx) ** 2 + (ys - cy) ** 2 > R * R).astype(float)
    lum = 0.2 + 0.6 * outside.reshape(H, ss, W, ss).mean((1, 3))
    a = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    nrm = np.stack([np.cos(a), np.sin(a)], 1)
    for start in (R - 0.9, R - 0.3, R + 0.4):
        edges, strength = find_edges(lum, np.array([cx, cy]) + start * nrm, nrm, 3.0)
        err = np.linalg.norm(edges - [cx, cy], axis=1) - R
        assert (strength > 0).all()
        assert np.sqrt(np.mean(err**2)) < 0.12 and abs(err.mean()) < 0.01, (start, err.mean())
