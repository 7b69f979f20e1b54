"""`DiffScene` on a researcher's own Mitsuba scene dicts (scenes drlab does not ship): the
gradient of every kind of input (a diffuse colour, all three channels and a broadcast scalar; a
bitmap texture; a point light's intensity and an area emitter's radiance; mesh vertices, interior
shading with `direct` and a moving silhouette with `direct_projective`) has the SCALE of central
finite differences, with two shapes in one scene only the differentiated one moves, two renders
of one DiffScene each get their own gradient, and bad inputs raise one-line errors.

Gradient checks: one render, the input gradient contracted with several perturbation directions
for several loss weight images (torch.autograd.grad with retain_graph), against central
differences of renders with the SAME seed at +/- eps along each direction. Slope AD ~ FD by least
squares must lie in [0.9, 1.1] and their correlation be high. The AD gradients are all taken
before any finite-difference render (a later render of the same DiffScene changes what an earlier
output's backward sees, see the two-render tests)."""

import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
import torch

from drlab import DiffScene
from drlab.framework.render import backend
from drlab.framework.render.mitsuba_objects import bitmap_dict, mesh_object
from drlab.framework.testing import gradient_agreement

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RES = 16
LIGHT = [0.3, 0.2, 1.5]


def _mi():
    backend.init()
    return backend.mitsuba()


def _cam(res=RES, spp=4):
    T = _mi().ScalarTransform4f
    return {
        "type": "perspective",
        "fov": 40,
        "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
        "film": {
            "type": "hdrfilm",
            "width": res,
            "height": res,
            "rfilter": {"type": "box"},
            "sample_border": True,
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": spp},
    }


def _rgb(v):
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(v, 3)]}


def _point(intensity=5.0):
    return {"type": "point", "position": LIGHT, "intensity": _rgb(intensity)}


def _weights(k, shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(shape, generator=g) for _ in range(k)]


def _ad_fd(ds, base, name, dirs, eps, spp, seed=3, n_weights=3):
    """(AD, FD) directional derivatives of sum(w * render) for every (weight image, direction)."""
    x = base[name].clone().requires_grad_(True)
    img = ds.render({**base, name: x}, spp=spp, seed=seed)
    weights = _weights(n_weights, img.shape, seed=11)
    ad = []
    for w in weights:
        (g,) = torch.autograd.grad(img, x, w, retain_graph=True)
        assert g.shape == x.shape
        ad += [float((g * d).sum()) for d in dirs]
    del img
    fd_img = []
    with torch.no_grad():
        for d in dirs:
            hi = ds.render({**base, name: base[name] + eps * d}, spp=spp, seed=seed)
            lo = ds.render({**base, name: base[name] - eps * d}, spp=spp, seed=seed)
            fd_img.append((hi - lo) / (2 * eps))
    fd = [float((di * w).sum()) for w in weights for di in fd_img]
    return np.array(ad), np.array(fd)


def _check_scale(ad, fd, label, min_corr=0.99):
    slope, corr, _ = gradient_agreement(ad, fd)
    print(f"{label}: AD/FD slope {slope:.4f}  corr {corr:.4f}  (n={len(ad)})")
    assert np.all(np.isfinite(ad)) and np.abs(fd).max() > 0, (ad, fd)
    assert 0.9 <= slope <= 1.1, f"{label}: AD/FD slope {slope:.4f}\nAD {ad}\nFD {fd}"
    assert corr >= min_corr, f"{label}: AD/FD correlation {corr:.4f}\nAD {ad}\nFD {fd}"
    return slope, corr


def _dirs3(seed=0, k=3):
    g = torch.Generator().manual_seed(seed)
    return [torch.eye(3)[i] for i in range(3)] + [torch.randn(3, generator=g) for _ in range(k)]


# -------------------------------------------------------------------------------- scenes
@pytest.fixture(scope="module")
def lit_plane():
    """A diffuse rectangle (Color3f albedo) under a point light, `direct`."""
    scene = {
        "type": "scene",
        "cam": _cam(),
        "plane": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": _rgb(0.5)}},
        "light": _point(),
    }
    keys = {"alb": "plane.bsdf.reflectance.value", "I": "light.intensity.value"}
    return DiffScene(scene, keys, integrator={"type": "direct"})


LIT_BASE = {"alb": torch.tensor([0.6, 0.4, 0.3]), "I": torch.tensor([5.0, 4.0, 6.0])}


@pytest.fixture(scope="module")
def area_lit_plane():
    """A diffuse rectangle lit by a visible rectangular area emitter (no point light), `prb`."""
    T = _mi().ScalarTransform4f
    scene = {
        "type": "scene",
        "cam": _cam(),
        "plane": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": _rgb(0.5)}},
        "lamp": {
            "type": "rectangle",
            "to_world": T().translate([0.5, 0.5, 1.0]).rotate([1, 0, 0], 180).scale(0.35),
            "emitter": {"type": "area", "radiance": _rgb(3.0)},
        },
    }
    keys = {"alb": "plane.bsdf.reflectance.value", "L": "lamp.emitter.radiance.value"}
    return DiffScene(scene, keys, integrator={"type": "prb", "max_depth": 2})


AREA_BASE = {"alb": torch.tensor([0.6, 0.4, 0.3]), "L": torch.tensor([3.0, 2.5, 4.0])}


# -------------------------------------------------------------------------------- (1) colours
def test_diffuse_colour_gradient_scale_under_a_point_light(lit_plane):
    ad, fd = _ad_fd(lit_plane, LIT_BASE, "alb", _dirs3(0), eps=0.05, spp=8)
    _check_scale(ad, fd, "point light, albedo Color3f (3 channels + 3 random dirs)")


def test_diffuse_colour_scalar_broadcast_gradient_scale(lit_plane):
    """A single value for a Color3f reflectance is broadcast to the three channels; its
    gradient is the sum over channels."""
    grey = torch.tensor([0.45])
    img1 = lit_plane.render({**LIT_BASE, "alb": grey}, spp=4, seed=1)
    img3 = lit_plane.render({**LIT_BASE, "alb": grey.expand(3)}, spp=4, seed=1)
    assert torch.equal(img1, img3)
    base = {**LIT_BASE, "alb": grey}
    ad, fd = _ad_fd(lit_plane, base, "alb", [torch.ones(1)], eps=0.05, spp=8, n_weights=4)
    _check_scale(ad, fd, "point light, albedo scalar broadcast")
    # a 0-d tensor works the same way
    ad0, _ = _ad_fd(
        lit_plane,
        {**LIT_BASE, "alb": torch.tensor(0.45)},
        "alb",
        [torch.ones(())],
        eps=0.05,
        spp=8,
        n_weights=4,
    )
    assert np.allclose(ad0, ad, rtol=1e-5)


def test_diffuse_colour_gradient_scale_under_an_area_emitter(area_lit_plane):
    ad, fd = _ad_fd(area_lit_plane, AREA_BASE, "alb", _dirs3(1), eps=0.05, spp=32)
    _check_scale(ad, fd, "area emitter (prb), albedo Color3f")


# -------------------------------------------------------------------------------- (2) texture
def test_bitmap_texture_gradient_scale():
    H, W = 6, 8  # not square: a transposed layout would show
    tex = np.random.default_rng(0).uniform(0.2, 0.8, (H, W, 3)).astype(np.float32)
    scene = {
        "type": "scene",
        "cam": _cam(),
        "plane": {
            "type": "rectangle",
            "bsdf": {"type": "diffuse", "reflectance": bitmap_dict(tex)},
        },
        "light": _point(),
    }
    ds = DiffScene(scene, {"tex": "plane.bsdf.reflectance.data"}, integrator={"type": "direct"})
    g = torch.Generator().manual_seed(2)
    dirs = [torch.randn(H, W, 3, generator=g) for _ in range(4)]
    ad, fd = _ad_fd(ds, {"tex": torch.from_numpy(tex)}, "tex", dirs, eps=0.02, spp=8)
    _check_scale(ad, fd, "bitmap texture (6, 8, 3)")


# -------------------------------------------------------------------------------- (3) emitters
def test_point_light_intensity_gradient_scale(lit_plane):
    ad, fd = _ad_fd(lit_plane, LIT_BASE, "I", _dirs3(3), eps=0.2, spp=8)
    _check_scale(ad, fd, "point light intensity Color3f")


def test_area_emitter_radiance_gradient_scale(area_lit_plane):
    ad, fd = _ad_fd(area_lit_plane, AREA_BASE, "L", _dirs3(4), eps=0.2, spp=32)
    _check_scale(ad, fd, "area emitter radiance Color3f (prb)")


# -------------------------------------------------------------------------------- (4) vertices
def _grid(n, half, z=None):
    c = np.linspace(-half, half, n)
    X, Y = np.meshgrid(c, c)
    Z = np.zeros_like(X) if z is None else z(X, Y)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1).astype(np.float32)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    return v, f.astype(np.uint32)


def test_vertex_gradient_scale_interior_shading_only():
    """A gently curved mesh larger than the view (no silhouette, no cast shadow) under a point
    light: moving interior vertices along z changes only the shading."""
    n = 7
    v, f = _grid(n, 1.6, lambda X, Y: 0.15 * np.exp(-(X**2 + Y**2)))
    mesh = mesh_object("surf", v, f, None, {"type": "diffuse", "reflectance": _rgb(0.7)})
    scene = {"type": "scene", "cam": _cam(), "surf": mesh, "light": _point()}
    ds = DiffScene(scene, {"v": "surf.vertex_positions"}, integrator={"type": "direct"})
    interior = torch.zeros(n * n, 3)
    idx = np.arange(n * n).reshape(n, n)[1:-1, 1:-1].ravel()
    g = torch.Generator().manual_seed(5)
    dirs = []
    for _ in range(4):
        d = interior.clone()
        d[idx, 2] = torch.randn(len(idx), generator=g)
        dirs.append(d)
    ad, fd = _ad_fd(ds, {"v": torch.from_numpy(v)}, "v", dirs, eps=0.01, spp=64)
    _check_scale(ad, fd, "mesh vertices, interior only (direct)")


def test_vertex_gradient_scale_moving_silhouette_with_a_projective_integrator():
    """A black square over a white constant environment, `direct_projective`: translations,
    a scaling and a random in-plane motion of its vertices move only the silhouette."""
    n = 4
    v, f = _grid(n, 0.5)
    black = {"type": "diffuse", "reflectance": _rgb(0.0)}
    scene = {
        "type": "scene",
        "cam": _cam(),
        "sq": mesh_object("sq", v, f, None, black),
        "env": {"type": "constant", "radiance": _rgb(1.0)},
    }
    ds = DiffScene(
        scene,
        {"v": "sq.vertex_positions"},
        integrator={"type": "direct_projective", "guiding": "none"},
    )
    V = torch.from_numpy(v)
    g = torch.Generator().manual_seed(6)
    rnd = torch.randn(n * n, 3, generator=g) * 0.5
    rnd[:, 2] = 0
    dirs = [
        torch.tensor([1.0, 0, 0]).expand(n * n, 3),
        torch.tensor([0, 1.0, 0]).expand(n * n, 3),
        V * torch.tensor([1.0, 1.0, 0.0]),
        rnd,
    ]
    ad, fd = _ad_fd(ds, {"v": V}, "v", dirs, eps=0.04, spp=128, n_weights=3)
    _check_scale(ad, fd, "mesh vertices, silhouette (direct_projective)", min_corr=0.97)


# -------------------------------------------------------------------------------- (5) 2 shapes
def test_two_shapes_only_the_differentiated_one_gets_a_gradient():
    """Left rectangle's albedo is differentiated; the right one (a one-value reflectance) is
    an input without a gradient: its pixels do not feed the left albedo's gradient, and the
    left gradient has the finite-difference scale."""
    T = _mi().ScalarTransform4f
    scene = {
        "type": "scene",
        "cam": _cam(),
        "left": {
            "type": "rectangle",
            "to_world": T().translate([-0.55, 0, 0]).scale([0.5, 1.0, 1.0]),
            "bsdf": {"type": "diffuse", "reflectance": _rgb(0.5)},
        },
        "right": {
            "type": "rectangle",
            "to_world": T().translate([0.55, 0, 0]).scale([0.5, 1.0, 1.0]),
            "bsdf": {"type": "diffuse"},
        },
        "light": {"type": "point", "position": [0, 0, 1.5], "intensity": _rgb(5.0)},
    }
    ds = DiffScene(
        scene,
        {"left": "left.bsdf.reflectance.value", "right": "right.bsdf.reflectance.value"},
        integrator={"type": "direct"},
    )
    base = {"left": torch.tensor([0.6, 0.4, 0.3]), "right": torch.tensor(0.5)}
    ad, fd = _ad_fd(ds, base, "left", _dirs3(7), eps=0.05, spp=8)
    _check_scale(ad, fd, "two shapes, left albedo")
    x = base["left"].clone().requires_grad_(True)
    r = torch.tensor(0.5)
    img = ds.render({"left": x, "right": r}, spp=8, seed=3)
    cols = torch.arange(RES)
    right_only = (cols >= RES // 2 + 2).float()[None, :, None].expand_as(img)
    (g,) = torch.autograd.grad(img, x, right_only)
    assert float(g.abs().max()) == 0.0, g
    assert not r.requires_grad and r.grad is None
    with torch.no_grad():  # the right shape follows its own (fixed) input, the left does not move
        img2 = ds.render({"left": base["left"], "right": torch.tensor(0.25)}, spp=8, seed=3)
    m = right_only.bool()
    assert torch.allclose(img2[m], 0.5 * img.detach()[m], rtol=1e-5)
    assert torch.equal(
        img2[~m & (cols < RES // 2 - 2)[None, :, None].expand_as(img)],
        img.detach()[~m & (cols < RES // 2 - 2)[None, :, None].expand_as(img)],
    )


# -------------------------------------------------------------------------------- (6) 2 renders
def _render_grad(ds, alb, I, seed=3):
    a = torch.tensor(alb, requires_grad=True)
    i = torch.tensor(I, requires_grad=True)
    return a, i, ds.render({"alb": a, "I": i}, spp=8, seed=seed)


def test_two_renders_then_a_backward_on_each_get_their_own_gradients(lit_plane):
    """render(x1), render(x2), then backward through the first output and then the second:
    each must equal the gradient of that call alone (the albedo gradient depends on the
    intensity, so gradients computed with the other call's state would show)."""
    x1 = ([0.6, 0.4, 0.3], [5.0, 4.0, 6.0])
    x2 = ([0.2, 0.7, 0.5], [9.0, 2.0, 3.0])
    refs = []
    for alb, I in (x1, x2):
        a, i, y = _render_grad(lit_plane, alb, I)
        y.sum().backward()
        refs.append((a.grad.clone(), i.grad.clone()))
    a1, i1, y1 = _render_grad(lit_plane, *x1)
    a2, i2, y2 = _render_grad(lit_plane, *x2)
    y1.sum().backward()
    y2.sum().backward()
    got = [(a1.grad, i1.grad), (a2.grad, i2.grad)]
    for k, ((ga, gi), (ra, ri)) in enumerate(zip(got, refs)):
        print(
            f"call {k + 1}: albedo grad {ga.tolist()} (alone {ra.tolist()}), "
            f"intensity grad {gi.tolist()} (alone {ri.tolist()})"
        )
    for (ga, gi), (ra, ri) in zip(got, refs):
        assert torch.allclose(ga, ra, rtol=1e-4) and torch.allclose(gi, ri, rtol=1e-4)


def test_a_loss_over_two_renders_of_one_input_gets_both_gradients(lit_plane):
    """One input rendered with two seeds (or two sensors) and one loss over both: its gradient
    is the sum of both renders' gradients (radiance is linear in the albedo, so each is about
    the image sum over the albedo)."""
    alb = torch.tensor([0.6, 0.4, 0.3], requires_grad=True)
    I = LIT_BASE["I"]
    y1 = lit_plane.render({"alb": alb, "I": I}, spp=8, seed=1)
    y2 = lit_plane.render({"alb": alb, "I": I}, spp=8, seed=2)
    (y1.sum() + y2.sum()).backward()
    want = (y1.detach().sum((0, 1)) + y2.detach().sum((0, 1))) / alb.detach()
    print(f"summed-loss albedo grad {alb.grad.tolist()}, expected {want.tolist()}")
    assert torch.allclose(alb.grad, want, rtol=0.03)


def test_a_no_grad_render_before_the_backward_leaves_the_gradient_alone(lit_plane):
    """render(x) with a gradient, a torch.no_grad() preview render with other inputs, then the
    backward of the first output: the same gradient as without the preview."""
    a = LIT_BASE["alb"].clone().requires_grad_(True)
    lit_plane.render({**LIT_BASE, "alb": a}, spp=8, seed=3).sum().backward()
    ref = a.grad.clone()
    b = LIT_BASE["alb"].clone().requires_grad_(True)
    y = lit_plane.render({**LIT_BASE, "alb": b}, spp=8, seed=3)
    with torch.no_grad():
        lit_plane.render({**LIT_BASE, "I": 2 * LIT_BASE["I"]}, spp=8, seed=3)
    y.sum().backward()
    assert torch.allclose(b.grad, ref, rtol=1e-4), (b.grad, ref)


# -------------------------------------------------------------------------------- (7) errors
def _one_line(exc):
    msg = str(exc.value)
    assert "\n" not in msg.strip() and "jit_var" not in msg and "drjit" not in msg.lower(), msg
    return msg


def test_wrong_key_and_input_names_raise_one_line_errors(lit_plane):
    scene = {"type": "scene", "cam": _cam(), "plane": {"type": "rectangle"}, "light": _point()}
    with pytest.raises(KeyError, match="plane.bsdf.reflectanse.value") as e:
        DiffScene(scene, {"alb": "plane.bsdf.reflectanse.value"})
    _one_line(e)
    with pytest.raises(KeyError, match="unknown inputs") as e:
        lit_plane.render({**LIT_BASE, "albedo": torch.ones(3)})
    with pytest.raises(KeyError, match="missing inputs") as e:
        lit_plane.render({"alb": torch.ones(3)})
    with pytest.raises(ValueError, match="'I' .* has 2 values") as e:
        lit_plane.render({**LIT_BASE, "I": torch.ones(2)})
    _one_line(e)


def test_float64_and_int_inputs_render_like_float32_and_keep_their_gradient(lit_plane):
    ref = lit_plane.render(LIT_BASE, spp=4, seed=1)
    d = lit_plane.render({k: v.double() for k, v in LIT_BASE.items()}, spp=4, seed=1)
    assert torch.equal(ref, d)
    ints = {"alb": torch.tensor([1, 0, 1]), "I": torch.tensor([5, 4, 6])}
    fl = {k: v.float() for k, v in ints.items()}
    assert torch.equal(lit_plane.render(ints, spp=4), lit_plane.render(fl, spp=4))
    a64 = LIT_BASE["alb"].double().requires_grad_(True)
    a32 = LIT_BASE["alb"].clone().requires_grad_(True)
    lit_plane.render({**LIT_BASE, "alb": a64}, spp=4, seed=1).sum().backward()
    lit_plane.render({**LIT_BASE, "alb": a32}, spp=4, seed=1).sum().backward()
    assert a64.grad.dtype == torch.float64 and torch.allclose(a64.grad.float(), a32.grad)


def test_complex_input_is_refused_not_silently_truncated(lit_plane):
    """A complex colour must be refused (MeshRenderer says 'real numbers'); casting it drops
    the imaginary part with only a torch warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises((ValueError, TypeError)) as e:
            lit_plane.render({**LIT_BASE, "alb": torch.tensor([0.5 + 1j, 0.4, 0.3])}, spp=1)
    _one_line(e)


def test_tensor_on_another_device_gives_a_one_line_error(lit_plane):
    """No second real device on a CPU machine: a `meta` tensor (no data) stands in for it.
    (A CPU tensor on the CUDA variant, or a CUDA tensor on the CPU one, is moved.)"""
    with pytest.raises(Exception) as e:
        lit_plane.render({**LIT_BASE, "alb": torch.empty(3, device="meta")}, spp=1)
    _one_line(e)


def test_vertices_in_the_wrong_layout_are_refused(lit_plane):
    """(N, 3) vertex positions given as (3, N) (same count) must be refused, not rendered as
    another mesh; a wrong vertex count is refused naming the input."""
    n = 4
    v, f = _grid(n, 1.6)
    scene = {
        "type": "scene",
        "cam": _cam(),
        "m": mesh_object("m", v, f, None, {"type": "diffuse"}),
        "light": _point(),
    }
    ds = DiffScene(scene, {"v": "m.vertex_positions"}, integrator={"type": "direct"})
    V = torch.from_numpy(v)
    with pytest.raises(ValueError, match="'v' .* has 45 values") as e:
        ds.render({"v": V[:-1]}, spp=1)
    _one_line(e)
    ref = ds.render({"v": V}, spp=2)
    with pytest.raises(ValueError) as e:
        img = ds.render({"v": V.T.contiguous()}, spp=2)
        print(
            "(3, N) vertices rendered; max |diff| to the (N, 3) render:",
            float((img - ref).abs().max()),
        )
    _one_line(e)


_TEXTURE_SCRIPT = textwrap.dedent(
    """
    import drlab, sys
    import numpy as np, torch
    from drlab import DiffScene
    from drlab.framework.render.mitsuba_objects import bitmap_dict
    from drlab.framework.render import backend
    backend.init()
    T = backend.mitsuba().ScalarTransform4f
    cam = {"type": "perspective", "fov": 40,
           "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
           "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}}}
    light = {"type": "point", "position": [0.3, 0.2, 1.5],
             "intensity": {"type": "rgb", "value": [5.0, 5.0, 5.0]}}
    H, W = 4, 6
    tex = np.random.default_rng(0).uniform(0.2, 0.8, (H, W, 3)).astype(np.float32)
    scene = {"type": "scene", "cam": cam,
             "plane": {"type": "rectangle",
                       "bsdf": {"type": "diffuse", "reflectance": bitmap_dict(tex)}},
             "light": light}
    ds = DiffScene(scene, {"tex": "plane.bsdf.reflectance.data"}, integrator={"type": "direct"})
    t = torch.from_numpy(tex)
    bad = {"flat": t.reshape(-1), "chw": t.permute(2, 0, 1).contiguous(),
           "whc": t.permute(1, 0, 2).contiguous(), "one_channel": t.reshape(H, W * 3, 1)}
    for name in sys.argv[1:]:
        try:
            ds.render({"tex": bad[name]}, spp=1)
            print(f"RESULT {name}: rendered without an error")
        except Exception as e:
            print(f"RESULT {name}: {type(e).__name__}: {str(e).strip().splitlines()[0]}")
            print(f"LINES {name}: {len(str(e).strip().splitlines())}")
        ds.render({"tex": t}, spp=1)  # the scene must still work
        print(f"STILL OK {name}")
    """
)


@pytest.mark.parametrize("layout", ["flat", "chw", "whc", "one_channel"])
def test_texture_in_the_wrong_shape_is_refused_with_a_one_line_error(layout):
    """An (H, W, 3) texture given with the right number of values in another shape: flat,
    (3, H, W), (W, H, 3) or (H, 3W, 1). Run in a subprocess: some of these abort the process."""
    p = subprocess.run(
        [sys.executable, "-c", _TEXTURE_SCRIPT, layout], capture_output=True, text=True, timeout=120
    )
    out = p.stdout + p.stderr
    res = [ln for ln in out.splitlines() if ln.startswith(("RESULT", "LINES", "STILL"))]
    print(f"{layout}: rc={p.returncode}", *res, sep="\n  ")
    assert p.returncode == 0, f"{layout}: process died (rc {p.returncode}):\n{out[-1500:]}"
    assert f"STILL OK {layout}" in out, out[-1500:]
    result = next(ln for ln in res if ln.startswith("RESULT"))
    assert "rendered without an error" not in result, result
    assert "ValueError" in result and "'tex'" in result, result
    assert f"LINES {layout}: 1" in out, out


def test_spp_none_renders_with_the_scenes_own_sample_counts(lit_plane):
    """spp=None leaves the sample count to the scene (its sampler; a projective integrator's
    sppc / sppp / sppi, which an explicit spp overrides): the same image as spp=4 for the
    4-sample sampler of `_cam`, forward and with a gradient, and not the same as spp=1."""
    alb = LIT_BASE["alb"].clone().requires_grad_(True)
    own = lit_plane.render({**LIT_BASE, "alb": alb}, spp=None, seed=3)
    four = lit_plane.render(LIT_BASE, spp=4, seed=3)
    one = lit_plane.render(LIT_BASE, spp=1, seed=3)
    assert torch.equal(own.detach(), four) and not torch.equal(four, one)
    own.sum().backward()
    assert bool((alb.grad > 0).all())
