"""Skin patch scene: bump-map shading against an analytic Lambert reference, geometry vs bump
mode, gradients w.r.t. the displacement map (finite differences) and the light intensity."""

import numpy as np
import pytest
import torch

from drlab.framework.imaging.srgb import srgb_to_linear
from drlab.scenes.skin_patch import SkinPatch

N = 48


def _smooth_height(n=N):
    ys, xs = np.mgrid[0:n, 0:n] / n
    return (8.0 * np.sin(2 * np.pi * 2 * xs) * np.cos(2 * np.pi * 3 * ys)).astype(np.float32)


@pytest.fixture(scope="module")
def bump():
    return SkinPatch(N, mode="bump", spp=16)


def test_srgb_albedo_is_decoded():
    lin = srgb_to_linear([0.8, 0.5, 0.02])
    ref = [((0.8 + 0.055) / 1.055) ** 2.4, ((0.5 + 0.055) / 1.055) ** 2.4, 0.02 / 12.92]
    assert np.allclose(lin, ref, rtol=1e-4)


def test_bump_render_matches_analytic_lambert_and_light_moves_in_place(bump):
    h = _smooth_height()
    for L in ([0.3, 0.4, 2.0], [-0.8, 0.2, 1.2]):
        img = bump.render(h, light_pos=L).numpy()
        ref = bump.shading(h, L)
        assert img.shape == (N, N, 3)
        assert np.abs(img - ref).mean() / ref.mean() < 0.02
        assert np.corrcoef(img[..., 0].ravel(), ref[..., 0].ravel())[0, 1] > 0.99


def test_geometry_mode_agrees_with_bump_mode_on_smooth_relief(bump):
    geo = SkinPatch(N, mode="geometry", spp=16)
    h = _smooth_height()
    a = geo.render(h).numpy()[3:-3, 3:-3]
    b = bump.render(h, light_pos=geo.light_pos).numpy()[3:-3, 3:-3]
    assert np.corrcoef(a[..., 1].ravel(), b[..., 1].ravel())[0, 1] > 0.98


def test_intensity_gradient_is_image_over_intensity(bump):
    h = torch.as_tensor(_smooth_height())
    E = torch.tensor(3.0, requires_grad=True)
    img = bump.render(h, intensity=E, light_pos=[0.3, 0.4, 2.0])
    img.sum().backward()
    assert E.grad.item() == pytest.approx(img.sum().item() / 3.0, rel=1e-3)


def test_height_gradient_matches_finite_differences(bump):
    """Directional derivative along a random bump perturbation: autograd (dr.wrap) vs central
    differences, both averaged over 4 sample seeds (the per-seed estimates are noisy because
    the bilinear bump gradient is piecewise constant inside a pixel)."""
    h0 = torch.as_tensor(_smooth_height())
    w = torch.as_tensor(np.random.default_rng(0).uniform(size=(N, N, 3)).astype(np.float32))
    rng = np.random.default_rng(1)
    dirn = np.zeros((N, N), np.float32)
    dirn[10:30, 12:32] = rng.normal(size=(20, 20))
    dirn = torch.as_tensor(dirn)
    eps = 0.05
    ad, fd = [], []
    for seed in range(4):
        h = h0.clone().requires_grad_(True)
        (bump.render(h, seed=seed, spp=64) * w).sum().backward()
        ad.append(float((h.grad * dirn).sum()))
        with torch.no_grad():
            fp = float((bump.render(h0 + eps * dirn, seed=seed, spp=64) * w).sum())
            fm = float((bump.render(h0 - eps * dirn, seed=seed, spp=64) * w).sum())
        fd.append((fp - fm) / (2 * eps))
    print(f"AD {np.mean(ad):.4f} +- {np.std(ad):.4f}   FD {np.mean(fd):.4f} +- {np.std(fd):.4f}")
    assert abs(np.mean(ad) - np.mean(fd)) < 0.1 * abs(np.mean(fd))


def test_torch_analytic_shading_matches_the_numpy_reference(bump):
    """`analytic_shading` (torch, batched, used to train the shading regressor) equals
    `SkinPatch.shading` (numpy) and follows Mitsuba's bump render."""
    from drlab.scenes.skin_patch import analytic_shading

    h = _smooth_height()
    L = [0.3, 0.4, 2.0]
    ref = bump.shading(h, L)[..., 0] / bump.albedo_linear[0]
    a = analytic_shading(torch.as_tensor(h), L, bump.side, bump.height_scale, bump.intensity)
    assert np.allclose(a.numpy(), ref, rtol=1e-4, atol=1e-7)
    both = analytic_shading(
        torch.stack([torch.as_tensor(h)] * 2), torch.tensor([L, [-0.8, 0.2, 1.2]])
    )
    assert both.shape == (2, N, N) and torch.allclose(both[0], a, rtol=1e-5)
    img = bump.render(h, light_pos=L).numpy()[..., 0] / bump.albedo_linear[0]
    assert np.abs(img - a.numpy()).mean() / a.numpy().mean() < 0.02


@pytest.mark.parametrize("mode", ["bump", "geometry"])
def test_renders_under_several_lights_before_one_backward_keep_their_own_light(mode):
    """A fit's loss sums renders of one height map under each light (the light moved between
    them), then runs one backward: the height gradient is the sum of each render's own gradient
    (Mitsuba's backward re-renders the scene as it is at backward time, so before
    `torch_bridge.scene_state` every render but the last got zero; in geometry mode the mesh's
    normals, derived from the vertices, must come back too)."""
    sp = SkinPatch(24, mode=mode, spp=2)
    g = torch.Generator().manual_seed(0)
    h0 = torch.rand(24, 24, generator=g)
    lights = [(0.8, 0.0, 1.5), (-0.4, 0.7, 1.6), (0.1, -0.6, 1.2)]
    w = [torch.randn(24, 24, 3, generator=g) for _ in lights]

    def alone(k):
        h = h0.clone().requires_grad_(True)
        (gk,) = torch.autograd.grad((sp.render(h, light_pos=lights[k], seed=1) * w[k]).sum(), h)
        return gk

    refs = [alone(k) for k in range(len(lights))]
    h = h0.clone().requires_grad_(True)
    imgs = [sp.render(h, light_pos=p, seed=1) for p in lights]
    (joint,) = torch.autograd.grad(sum((i * wk).sum() for i, wk in zip(imgs, w)), h)
    scale = float(max(r.abs().max() for r in refs))
    assert float((refs[0] - refs[1]).abs().max()) > 0.1 * scale  # the lights differ
    assert torch.allclose(joint, sum(refs), atol=1e-5 * scale), float(
        (joint - sum(refs)).abs().max()
    )
    # the backward leaves the scene as the caller left it: lit by the last light (up to the
    # last bits a multi-threaded forward's film accumulation may change; another light moves
    # the image by ~50 % of its scale)
    with torch.no_grad():
        after = sp.render(h0, seed=1)
        last = sp.render(h0, light_pos=lights[-1], seed=1)
        first = sp.render(h0, light_pos=lights[0], seed=1)
    assert torch.allclose(after, last, atol=1e-5 * float(last.abs().max()))
    assert float((first - last).abs().max()) > 0.1 * float(last.abs().max())
