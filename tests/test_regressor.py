"""The VGG-11+GAP regressor: label transforms (orientation sign, rotations and mirrors of the
map), size-agnostic inference, and a tiny training run that learns the pore distance."""

import numpy as np
import pytest
import torch

from drlab.runs.wrinkles.microgeometry import SimParams, simulate
from drlab.runs.wrinkles.regressor import (
    VGGGAP,
    _dihedral_labels,
    from_target,
    to_target,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _orientation(h):
    """Dominant line angle (radians, +y up, modulo pi) of a map from its structure tensor."""
    gx = (np.roll(h, -1, 1) - np.roll(h, 1, 1)) / 2
    gy = -(np.roll(h, -1, 0) - np.roll(h, 1, 0)) / 2  # +y up
    jxx, jyy, jxy = (gx * gx).mean(), (gy * gy).mean(), (gx * gy).mean()
    grad_angle = 0.5 * np.arctan2(2 * jxy, jxx - jyy)
    return grad_angle + np.pi / 2  # lines run across the dominant gradient


def _angle_diff(a, b):
    d = (a - b) % np.pi
    return min(d, np.pi - d)


def test_targets_round_trip_and_ignore_the_orientation_sign():
    rng = np.random.default_rng(0)
    z = rng.uniform(size=(20, 11))
    z[:, 1:3] = 0.5 + 0.3 * (z[:, 1:3] - 0.5)  # inside the disk
    back = from_target(to_target(z))
    same = np.isclose(back[:, 1:3], z[:, 1:3], atol=1e-9).all(1)
    flipped = np.isclose(back[:, 1:3], 1 - z[:, 1:3], atol=1e-9).all(1)
    assert (same | flipped).all() and np.allclose(
        back[:, [0, *range(3, 11)]], z[:, [0, *range(3, 11)]]
    )
    zf = z.copy()
    zf[:, 1:3] = 1 - z[:, 1:3]  # (u, v) -> (-u, -v)
    assert np.allclose(to_target(zf), to_target(z))


def test_dihedral_label_transform_follows_the_map():
    """Rotating / mirroring a strongly oriented map turns its measured line angle exactly as
    the transformed labels say."""
    p = SimParams(
        orient_u=0.85, orient_v=0.35, continuation=0.9, noise_strength=0.0, pore_width=0.08
    )
    h = simulate(p, 96, seed=1).astype(np.float64)
    t = torch.tensor(to_target(p.to_unit())[None], dtype=torch.float32)
    a0 = _orientation(h)
    assert _angle_diff(a0, p.angle) < 0.35
    for k in range(4):
        for flip in (False, True):
            hh = np.flip(h, 1) if flip else h
            hh = np.rot90(hh, k)  # counter-clockwise as displayed
            lab = _dihedral_labels(t, torch.tensor([k]), torch.tensor([flip]))
            z = from_target(lab.numpy()[0])
            ang = np.arctan2(2 * z[2] - 1, 2 * z[1] - 1)
            assert _angle_diff(_orientation(np.ascontiguousarray(hh)), ang) < 0.35


def test_network_is_size_agnostic():
    net = VGGGAP(width=4, fc=16).eval()
    with torch.no_grad():
        a = net(torch.randn(2, 1, 32, 32))
        b = net(torch.randn(2, 1, 96, 96))
    assert a.shape == b.shape == (2, 11) and ((a > 0) & (a < 1)).all()
    s = VGGGAP(width=4, fc=16, extra=3).eval()
    assert s(torch.randn(1, 1, 64, 64), torch.randn(1, 3)).shape == (1, 11)


def test_tiny_training_learns_the_pore_distance():
    """60 maps at 32 px, pore distance the only varying parameter: held-out error well below
    that of predicting the mean."""
    from drlab.runs.wrinkles.database import Database
    from drlab.runs.wrinkles.regressor import RegressorConfig, train_network

    rng = np.random.default_rng(0)
    d = rng.uniform(0.06, 0.2, size=70)
    z = np.stack([SimParams(pore_distance=float(x), noise_strength=0.05).to_unit() for x in d])
    maps = np.stack([simulate(SimParams.from_unit(zz), 32, seed=i) for i, zz in enumerate(z)])
    db = Database(maps.astype(np.float16), z, np.arange(70), {})
    cfg = RegressorConfig(width=4, fc=32, crop=32, steps=150, batch=16, lr=3e-3)
    net, losses = train_network(db, "map", cfg, 60)
    from drlab.runs.wrinkles.regressor import standardise_map

    with torch.no_grad():
        pred = net(standardise_map(torch.as_tensor(maps[60:]))).numpy()[:, 0]
    err = np.abs(pred - z[60:, 0]).mean()
    base = np.abs(z[:60, 0].mean() - z[60:, 0]).mean()
    print(f"pore distance error {err:.3f} vs mean predictor {base:.3f}")
    assert err < 0.6 * base


def test_canonical_light_frame_commutes_with_shading():
    """Shading a mirrored / rotated map under the transformed light equals transforming the
    shading image (so the shading network may only see lights at azimuth 0-45 degrees)."""
    import math

    from drlab.runs.wrinkles.regressor import canonical_transform, dihedral_image, transform_light
    from drlab.scenes.skin_patch import analytic_shading

    h = torch.as_tensor(simulate(SimParams(orient_u=0.7, orient_v=0.2), 64, seed=2))
    for light in ([0.8, 0.1, 1.5], [-0.4, 0.7, 1.6], [-0.5, -0.6, 1.7], [0.3, -0.9, 1.2]):
        light = np.asarray(light)
        k, flip = canonical_transform(light)
        lt = transform_light(light, k, flip)
        assert -1e-9 <= math.atan2(lt[1], lt[0]) <= math.pi / 4 + 1e-9
        a = dihedral_image(analytic_shading(h, light), k, flip)
        b = analytic_shading(dihedral_image(h, k, flip), lt)
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7)
