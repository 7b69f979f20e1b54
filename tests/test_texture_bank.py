"""The texture loss's filter bank (`losses/texture.py`) is what its docstring says: on images
whose derivatives are known in closed form, the steered channels are the directional first and
second derivatives, G1(t) = cos(t - t0) and G2(t) = cos^2(t - t0), at every orientation."""

import math

import pytest
import torch

from drlab.losses.texture import filter_bank


@pytest.mark.parametrize("t0", [0.3, 1.1, 2.5])
def test_steered_channels_are_directional_derivatives(t0):
    """f = u.p (a ramp along u = (cos t0, sin t0), p = (column, row) in pixels) has the
    directional derivative cos(t - t0) along angle t; f = (u.p)^2 / 80 (scaled down to keep
    its float32 values small) has the second directional derivative cos^2(t - t0) / 40.
    Central differences are exact on both, so the interior of level 0 must give them to float
    precision (the low-pass blur changes a quadratic by a constant only)."""
    n_orient = 6
    r, c = torch.meshgrid(
        torch.arange(40, dtype=torch.float64), torch.arange(40, dtype=torch.float64), indexing="ij"
    )
    u = (math.cos(t0) * c + math.sin(t0) * r).float()
    th = torch.arange(n_orient, dtype=torch.float64) * math.pi / n_orient
    inner = (slice(None), slice(12, 28), slice(12, 28))
    for img, order, want in (
        (u, 1, torch.cos(th - t0)),
        (0.5 * u * u / 40, 2, torch.cos(th - t0) ** 2 / 40),
    ):
        f = filter_bank(img[None, None], n_scales=1, n_orient=n_orient)[0][0].double()
        ch = f[1 : 1 + n_orient] if order == 1 else f[1 + n_orient :]
        got = ch[inner].mean((1, 2))
        spread = (ch[inner] - got[:, None, None]).abs().max()
        assert spread < 1e-4, (order, float(spread))  # constant over the interior
        torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4, msg=f"order {order}")
    # the ramp's second-order channels vanish
    ramp = filter_bank(u[None, None], n_scales=1, n_orient=n_orient)[0][0]
    assert ramp[1 + n_orient :][inner].abs().max() < 1e-4


def test_texture_statistics_describe_each_image_alone():
    """`texture_statistics` of a batch is the stack of each image's own descriptor (no image's
    features depend on the others in its batch), and scaling one image's intensity leaves its
    descriptor unchanged (each is divided by its own mean)."""
    from drlab.losses.texture import texture_statistics

    g = torch.Generator().manual_seed(0)
    imgs = torch.rand(3, 3, 64, 64, generator=g)  # (B, C, H, W)
    imgs[1] = imgs[1] ** 3 + 0.5  # another intensity and contrast
    batch = texture_statistics(imgs)
    alone = torch.cat([texture_statistics(imgs[i : i + 1]) for i in range(3)])
    assert batch.shape[0] == 3 and torch.allclose(batch, alone, rtol=1e-5, atol=1e-6)
    brighter = imgs.clone()
    brighter[2] *= 7.0
    assert torch.allclose(texture_statistics(brighter), batch, rtol=1e-4, atol=1e-6)
