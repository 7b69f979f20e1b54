"""A render's gradient belongs to that render: what the renderers keep between calls (camera
poses, scene parameters, uploads), meshes as files store them (unwelded), the clip planes, and
the inputs the render API checks (probe 47 of stop 44 found each of these wrong)."""

import re

import numpy as np
import pytest
import torch
import trimesh

import drlab
from drlab import Camera, DiffScene, MeshRenderer, PointLight, RenderSettings, look_at, orbit_rig
from drlab.framework.render import backend
from drlab.framework.render.cameras import PinholeCamera
from drlab.framework.render.edge_gradient import coincident_vertices
from drlab.framework.render.rigs import hierarchical_rig


def _sphere(sub=3, r=0.7):
    m = trimesh.creation.icosphere(sub, r)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _uv(V, r=0.7):
    return np.c_[
        0.5 + np.arctan2(V[:, 0], V[:, 2]) / (2 * np.pi),
        0.5 + np.arcsin(np.clip(V[:, 1] / r, -1, 1)) / np.pi,
    ]


# ---------------------------------------------------------------- cameras kept with a render
@pytest.mark.parametrize("boundary", ["edge", "projective"])
def test_mask_gradient_uses_the_cameras_of_its_own_render(boundary):
    """Render at rig A, render through the same renderer at rig B (a second rig of the step, a
    target), then the rig-A loss's backward: its silhouette gradient is rig A's. Before, the
    boundary term read the latest poses (x-translation derivative -62 instead of +37)."""
    V, F = _sphere()
    cam_a = [Camera("c", look_at((0.3, 0.5, 2.5), (0, 0, 0)), 40, 24, 24)]
    cam_b = [cam_a[0].with_to_world(look_at((-1.5, 0.2, 2.0), (0.1, 0, 0)))]
    r = MeshRenderer(F, len(V), cam_a, ["mask"], settings=RenderSettings(spp=8, boundary=boundary))
    v = torch.tensor(V, dtype=torch.float32)
    w = torch.rand(24, 24, 1, generator=torch.Generator().manual_seed(0))

    def grad_at_a(render_b_between: bool) -> torch.Tensor:
        a = v.clone().requires_grad_(True)
        loss = (r.render(a, seed=4, cameras=cam_a)[0]["mask"] * w).sum()
        if render_b_between:
            with torch.no_grad():
                r.render(v, seed=4, cameras=cam_b)
        loss.backward()
        return a.grad

    solo, interleaved = grad_at_a(False), grad_at_a(True)
    assert float(solo.abs().max()) > 0
    assert torch.allclose(interleaved, solo, rtol=1e-5, atol=1e-6 * float(solo.abs().max()))


# ------------------------------------------------ texture gradients across several renders
def _linear_check(grad, tex, total):
    """The shaded image is linear in the albedo: <d sum / d tex, tex> = sum (MC noise apart:
    the gradient's re-render uses its own seed)."""
    return float((grad * tex.detach()).sum()) / float(total.detach())


@pytest.mark.parametrize("follow", [False, True])
def test_albedo_texture_gradient_of_every_render_and_view(follow):
    """Two renders before one backward, and (lights_follow_cameras) one Mitsuba call per view:
    each keeps its texture gradient. Before, every render but the last had a gradient of
    exactly zero (a 3-channel bitmap's data, restored for the backward, left the graph)."""
    V, F = _sphere()
    r = MeshRenderer(
        F,
        len(V),
        orbit_rig(3, 20),
        ["shaded"],
        uvs=_uv(V),
        albedo_shape=(4, 4),
        settings=RenderSettings(spp=16),
        lights=[PointLight((1, 2, 3), (10, 10, 10))],
        lights_follow_cameras=follow,
    )
    v = torch.tensor(V, dtype=torch.float32)
    tex = torch.full((4, 4, 3), 0.5, requires_grad=True)
    first = r.render(v, albedo_texture=tex, seed=2)
    second = r.render(v, albedo_texture=tex * 1.0, seed=3)
    for views in (first, second):
        total = sum(x["shaded"].sum() for x in views)
        (g,) = torch.autograd.grad(total, [tex], retain_graph=True)
        assert _linear_check(g, tex, total) == pytest.approx(1.0, abs=0.03)
        for x in views:  # every lit view, not only the last Mitsuba call
            if float(x["shaded"].sum()) < 0.1 * float(total):
                continue  # (a view that sees little light: its gradient is mostly noise)
            (gv,) = torch.autograd.grad(x["shaded"].sum(), [tex], retain_graph=True)
            assert _linear_check(gv, tex, x["shaded"].sum()) == pytest.approx(1.0, abs=0.1)


def _lit_quad(channels: int) -> dict:
    mi = backend.mitsuba()
    T = mi.ScalarTransform4f
    dr = __import__("drjit")
    data = mi.TensorXf(dr.full(mi.Float, 0.5, 16 * channels), shape=(4, 4, channels))
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {
            "type": "perspective",
            "fov": 40,
            "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
        },
        "lamp": {
            "type": "point",
            "position": [0, 0, 2],
            "intensity": {"type": "rgb", "value": 5.0},
        },
        "quad": {
            "type": "rectangle",
            "bsdf": {
                "type": "diffuse",
                "reflectance": {"type": "bitmap", "raw": True, "data": data},
            },
        },
    }


@pytest.mark.parametrize("channels", [1, 3])
def test_diff_scene_texture_gradient_of_two_renders(channels):
    backend.init()
    s = DiffScene(_lit_quad(channels), {"tex": "quad.bsdf.reflectance.data"})
    tex = torch.full((4, 4, channels), 0.5, requires_grad=True)
    a = s.render({"tex": tex}, seed=1).sum()
    b = s.render({"tex": tex * 1.0}, seed=2).sum()
    for loss in (a, b):
        (g,) = torch.autograd.grad(loss, [tex], retain_graph=True)
        assert _linear_check(g, tex, loss) == pytest.approx(1.0, abs=0.02)


def test_diff_scene_set_after_a_render_keeps_that_renders_gradient():
    """`set` on a key for the first time after a render: that render's backward still sees the
    value it was rendered with (before, it got the moved light's gradient: 24 instead of 264)."""
    backend.init()
    mi = backend.mitsuba()
    sd = _lit_quad(1)
    del sd["quad"]["bsdf"]["reflectance"]
    sd["quad"]["bsdf"]["reflectance"] = {"type": "rgb", "value": 0.5}
    ds = DiffScene(sd, {"rho": "quad.bsdf.reflectance.value"})
    rho = torch.tensor([0.5], requires_grad=True)
    img = ds.render({"rho": rho}, seed=1)
    ds.set("lamp.position", mi.Point3f(3.0, 0, 0.5))  # moved after the render
    img.sum().backward()
    assert float(rho.grad) == pytest.approx(float(img.sum()) / 0.5, rel=0.02)


# ---------------------------------------------------------------- render_many, one renderer
def test_render_many_with_one_renderer_twice_equals_separate_renders():
    """A prediction and its target through one renderer: before, the first mesh was shaded with
    the second's hits (coverage 455 instead of 194)."""
    V, F = _sphere(2)
    cams = orbit_rig(2, 24)
    r = MeshRenderer(F, len(V), cams, ["mask", "depth", "normals"], settings=RenderSettings(spp=2))
    pred = torch.tensor(V * 0.6, dtype=torch.float32)
    target = torch.tensor(V * 1.3 + [0.1, 0, 0], dtype=torch.float32)
    many = drlab.render_many([r, r], [pred, target], seed=5)
    alone = [r.render(pred, seed=5), r.render(target, seed=5)]
    for got, want in zip(many, alone):
        for gv, wv in zip(got, want):
            for k in wv:
                assert torch.equal(gv[k], wv[k]), k


# ------------------------------------------------------------------- unwelded meshes (STL)
def test_coincident_vertices_finds_the_copies():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert coincident_vertices(v).tolist() == [0, 1, 0, 1, 4]
    assert coincident_vertices(v[[0, 1, 4]]) is None


def test_silhouette_gradient_of_an_unwelded_mesh_is_the_welded_ones():
    """A triangle soup (every vertex its own copy, as STL stores a mesh) renders the same image
    as the welded mesh, and now has the same silhouette gradient: by index every edge had one
    face, so every copy counted as a silhouette (AD/FD 2.24)."""
    V, F = _sphere()
    Vs = V[F.ravel()]
    Fs = np.arange(len(Vs)).reshape(-1, 3)
    cam = [Camera("c", look_at((0.5, 0.6, 2.6), (0, 0, 0)), 40.0, 32, 32)]
    w = torch.rand(32, 32, 1, generator=torch.Generator().manual_seed(0))
    slopes = {}
    for name, (verts, faces) in {"welded": (V, F), "soup": (Vs, Fs)}.items():
        r = MeshRenderer(faces, len(verts), cam, ["mask"], settings=RenderSettings(spp=32))
        v0 = torch.tensor(verts, dtype=torch.float64)
        d = v0 - v0.mean(0)
        t = torch.zeros((), dtype=torch.float64, requires_grad=True)
        (r.render((v0 + t * d).float(), seed=3)[0]["mask"] * w).sum().backward()
        slopes[name] = float(t.grad)
        # the copies share a welded point's gradient equally
        a = torch.tensor(verts, dtype=torch.float32, requires_grad=True)
        (r.render(a, seed=3)[0]["mask"] * w).sum().backward()
        if name == "soup":
            rep = coincident_vertices(a.detach())
            summed = torch.zeros_like(a.grad).index_add_(0, rep, a.grad)
            counts = torch.bincount(rep, minlength=len(rep)).index_select(0, rep)
            assert torch.allclose(a.grad * counts[:, None], summed.index_select(0, rep), atol=1e-4)
    assert slopes["soup"] / slopes["welded"] == pytest.approx(1.0, abs=0.08)


def test_projective_boundary_warns_about_an_unwelded_mesh():
    V, F = _sphere(1)
    Vs, Fs = V[F.ravel()], np.arange(F.size).reshape(-1, 3)
    cam = [Camera("c", look_at((0, 0, 2.6), (0, 0, 0)), 40.0, 16, 16)]
    r = MeshRenderer(
        Fs, len(Vs), cam, ["mask"], settings=RenderSettings(spp=4, boundary="projective")
    )
    a = torch.tensor(Vs, dtype=torch.float32, requires_grad=True)
    with pytest.warns(UserWarning, match="coincident vertices"):
        r.render(a, seed=1)[0]["mask"].sum().backward()


# ---------------------------------------------------------------------------- clip planes
def test_geometry_before_the_near_plane_is_clipped_in_every_pass():
    """A sheet 0.2 in front of a camera with near_clip 0.5: the ray-cast passes show the sphere
    behind it, as the shaded pass (Mitsuba) does; before, they were blank."""
    sphere = trimesh.creation.icosphere(3, 0.6)
    sheet = trimesh.creation.box((0.3, 0.3, 1e-3))
    sheet.vertices += [0, 0, 1.8]
    V = np.vstack([sphere.vertices, sheet.vertices])
    F = np.vstack([sphere.faces, sheet.faces + len(sphere.vertices)])
    cam = Camera("c", look_at((0, 0, 2.0), (0, 0, 0)), 40.0, 32, 32, near_clip=0.5)
    r = MeshRenderer(F, len(V), [cam], ["mask", "depth"], settings=RenderSettings(spp=4))
    rs = MeshRenderer(sphere.faces, len(sphere.vertices), [cam], ["mask", "depth"])
    with torch.no_grad():
        both = r.render(torch.tensor(V, dtype=torch.float32))[0]
        alone = rs.render(torch.tensor(sphere.vertices, dtype=torch.float32))[0]
    assert float(alone["mask"].sum()) > 100
    assert torch.equal(both["mask"], alone["mask"])
    assert torch.allclose(both["depth"], alone["depth"], atol=1e-5)


def test_far_clip_is_a_plane_in_the_ray_cast_passes():
    """A plane filling a 90-degree view at z-distance 2 with far_clip 2.2: every pixel is
    covered (Mitsuba clips at the plane z = far); before, rays past distance 2.2 missed."""
    quad = np.array([[-3.0, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]])
    cam = Camera("c", look_at((0, 0, 2.0), (0, 0, 0)), 90.0, 16, 16, far_clip=2.2)
    r = MeshRenderer([[0, 1, 2], [0, 2, 3]], 4, [cam], ["mask"], settings=RenderSettings(spp=4))
    with torch.no_grad():
        m = r.render(torch.tensor(quad, dtype=torch.float32))[0]["mask"]
    assert float(m.min()) == 1.0


# ------------------------------------------------------------------------------- seeds
@pytest.mark.parametrize("seed", [542_363, 10**12, -1])
def test_any_integer_seed_renders(seed):
    V, F = _sphere(1)
    cams = orbit_rig(2, 12)
    r = MeshRenderer(F, len(V), cams, ["mask", "shaded"], settings=RenderSettings(spp=2))
    a = torch.tensor(V, dtype=torch.float32, requires_grad=True)
    out = r.render(a, seed=seed)
    sum(o["mask"].sum() + o["shaded"].sum() for o in out).backward()
    assert float(out[0]["mask"].sum()) > 0 and torch.isfinite(a.grad).all()


# ---------------------------------------------------------------------- input checks
def _textured(**kw):
    V, F = _sphere(1)
    args = dict(uvs=_uv(V), albedo_shape=(8, 16), settings=RenderSettings(spp=1))
    args.update(kw)
    return V, MeshRenderer(F, len(V), orbit_rig(1, 8), ["shaded"], **args)


def test_textures_in_another_layout_are_refused():
    V, r = _textured()
    v = torch.tensor(V, dtype=torch.float32)
    with pytest.raises(ValueError, match=r"albedo_texture must be a tensor of shape \(8, 16, 3\)"):
        r.render(v, albedo_texture=torch.rand(3, 8, 16))
    V, r = _textured(albedo_shape=None, bump_shape=(8, 16))
    with pytest.raises(ValueError, match=r"bump must be a tensor of shape \(8, 16\)"):
        r.render(v, bump=torch.rand(16, 8))
    r.render(v, bump=torch.rand(8, 16, 1))  # a trailing channel of 1 is a height map too


def test_non_finite_textures_albedos_and_light_overrides_are_refused():
    """A NaN texel or albedo rendered NaN pixels, a negative light override a negative image,
    `bump_scale=nan` an all-zero shaded pass, all without a word."""
    V, r = _textured()
    v = torch.tensor(V, dtype=torch.float32)
    tex = torch.rand(8, 16, 3)
    tex[2, 5, 1] = float("nan")
    with pytest.raises(ValueError, match=r"albedo_texture has 1 non-finite entries .*\(2, 5, 1\)"):
        r.render(v, albedo_texture=tex)
    V, r = _textured(albedo_shape=None, bump_shape=(8, 16))
    bump = torch.zeros(8, 16)
    bump[0, 3] = float("inf")
    with pytest.raises(ValueError, match=r"bump has 1 non-finite entries"):
        r.render(v, bump=bump)
    with pytest.raises(ValueError, match="light_intensity\\[0\\] must be finite and >= 0"):
        r.render(v, light_intensity=[torch.tensor(-5.0)])
    V, F = _sphere(1)
    for kw, words in (
        ({"albedo": (0.5, float("nan"), 0.5)}, "albedo must be 1 or 3 finite numbers"),
        ({"albedo": (0.5, 0.5)}, "albedo must be 1 or 3 finite numbers"),
        ({"bump_shape": (4, 4), "uvs": _uv(V), "bump_scale": float("nan")}, "bump_scale"),
    ):
        with pytest.raises(ValueError, match=words):
            MeshRenderer(F, len(V), orbit_rig(1, 8), ["shaded"], **kw)


def test_uvs_of_another_length_are_refused():
    V, F = _sphere(1)
    with pytest.raises(ValueError, match=r"uvs must have shape \(42, 2\)"):
        MeshRenderer(F, len(V), orbit_rig(1, 8), ["shaded"], uvs=_uv(V)[:-1], albedo_shape=(4, 4))


def test_light_intensity_of_the_wrong_length_is_refused():
    V, F = _sphere(1)
    lights = [PointLight((1, 2, 3), (5, 5, 5)), PointLight((-1, 2, 3), (5, 5, 5))]
    r = MeshRenderer(F, len(V), orbit_rig(1, 8), ["shaded"], lights=lights)
    v = torch.tensor(V, dtype=torch.float32)
    with pytest.raises(ValueError, match="1 entries for 2 lights"):
        r.render(v, light_intensity=[torch.ones(3)])
    with pytest.raises(ValueError, match=r"light_intensity\[0\] has 2 values"):
        r.render(v, light_intensity=[torch.ones(2), None])


def test_cameras_the_renderer_cannot_render_are_refused():
    V, F = _sphere(1)
    K = np.array([[30.0, 0, 9], [0, 32, 7], [0, 0, 1]])
    pin = PinholeCamera("cv", K, np.eye(3), np.array([0, 0, 3.0]), 16, 16)
    with pytest.raises(ValueError, match="PinholeCamera"):
        MeshRenderer(F, len(V), [pin], ["mask"])
    m = look_at((0, 0, 3), (0, 0, 0)).copy()
    m[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation and a translation"):
        MeshRenderer(F, len(V), [Camera("s", m, 40, 16, 16)], ["mask"])


def test_fractional_labels_and_missing_pivots_are_refused():
    V, F = _sphere(1)
    labels = np.zeros(len(V))
    labels[0] = 0.7
    with pytest.raises(ValueError, match="whole numbers"):
        MeshRenderer(F, len(V), orbit_rig(1, 8), ["segments"], labels=labels, label_names=["a"])
    with pytest.raises(ValueError, match="pivots lack"):
        hierarchical_rig({"left_eye": (0, 0, 0), "right_eye": (0, 0, 0), "nose": (0, 0, 0)})


@pytest.mark.parametrize("size", [(17, 17, 1), (25, 25, 4), (5, 3, 1)])
def test_images_whose_ray_count_is_not_a_multiple_of_8_render(size):
    """A packet's lanes past the last ray divided by a width of 0: SIGFPE, the process gone."""
    w, h, spp = size
    V, F = _sphere(2)
    cam = Camera("c", look_at((0, 0, 2.5), (0, 0, 0)), 40.0, w, h)
    r = MeshRenderer(F, len(V), [cam], ["mask"], settings=RenderSettings(spp=spp))
    with torch.no_grad():
        m = r.render(torch.tensor(V, dtype=torch.float32))[0]["mask"]
    assert m.shape == (h, w, 1) and float(m.sum()) > 0


def test_a_mesh_past_every_far_clip_plane_warns_once():
    """An icosphere of radius 800 at 12345 units, the camera 12000 away (a mesh in millimetres):
    past far_clip (1e4) every mask was empty, with nothing said. A warning on the first render;
    none for a mesh in front of the camera."""
    import warnings

    m = trimesh.creation.icosphere(2)
    c = np.array([12345.0, -5678.0, 9000.0])
    V = torch.tensor(m.vertices * 800.0 + c, dtype=torch.float32)
    cam = Camera("c", look_at(c + [0.0, 0.0, 12000.0], c), 10.0, 16, 16)
    r = MeshRenderer(m.faces, len(V), [cam], ["mask"], settings=RenderSettings(spp=1))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        out = r.render(V)
        r.render(V)
    said = [str(w.message) for w in seen if "clip plane" in str(w.message)]
    assert float(out[0]["mask"].sum()) == 0 and len(said) == 1, said
    assert "beyond the far clip plane" in said[0] and "far_clip" in said[0]
    near = Camera("n", look_at(c + [0.0, 0.0, 3000.0], c), 40.0, 16, 16)
    r = MeshRenderer(m.faces, len(V), [near], ["mask"], settings=RenderSettings(spp=1))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert float(r.render(V)[0]["mask"].sum()) > 0
    assert not [w for w in seen if "clip plane" in str(w.message)]


def _light_patch_scene():
    from drlab.framework.render.mitsuba_objects import mesh_object, point_light_dict

    mi = backend.mitsuba()
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}
    return {
        "type": "scene",
        "patch": mesh_object("patch", V, np.array([[0, 1, 2], [0, 2, 3]]), None, bsdf),
        "light": point_light_dict((0.5, 0.3, 1.5), 4.0),
        "sensor": {
            "type": "perspective",
            "fov": 40.0,
            "to_world": mi.ScalarTransform4f(look_at((0.0, 0.0, 3.0), (0, 0, 0), up=(0, 1, 0))),
            "film": {"type": "hdrfilm", "width": 20, "height": 16, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 4},
        },
    }


def test_diff_scene_takes_a_light_position_as_three_coordinates():
    """A point light's position as a DiffScene input: its 3 coordinates (refused, "it takes
    1", and 1 value became (v, v, v)); the render equals the light set there. Mitsuba does not
    differentiate it: an input that requires grad is refused saying so (the backward failed
    deep in the integrator)."""
    backend.init()
    mi = backend.mitsuba()
    scene = _light_patch_scene()
    ds = DiffScene(scene, {"pos": "light.position"}, integrator={"type": "prb", "max_depth": 2})
    with pytest.raises(ValueError, match="it takes 3"):
        ds.render({"pos": torch.tensor([0.8])}, spp=4, seed=1)
    ref = DiffScene(scene, {}, integrator={"type": "prb", "max_depth": 2})
    ref.set("light.position", mi.Point3f(0.8, 0.3, 1.2))
    a = ds.render({"pos": torch.tensor([0.8, 0.3, 1.2])}, spp=4, seed=1)
    assert torch.equal(a, ref.render({}, spp=4, seed=1)) and float(a.sum()) > 0
    b = ds.render({"pos": torch.tensor([0.5, 0.3, 1.5])}, spp=4, seed=1)
    assert not torch.equal(a, b)  # the input moved the light
    p = torch.tensor([0.5, 0.3, 1.5], requires_grad=True)
    with pytest.raises(ValueError, match="does not differentiate this parameter"):
        ds.render({"pos": p}, spp=4, seed=1)


def test_an_inside_out_closed_mesh_warns_for_the_shaded_pass():
    """Faces of an icosphere reversed: the one-sided shaded pass rendered it all black with no
    word (normals, depth and mask render fine); a warning now, none for the outward one."""
    import warnings

    m = trimesh.creation.icosphere(1)
    V = torch.tensor(m.vertices, dtype=torch.float32)
    cam = Camera("c", look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0)), 40.0, 12, 12)
    for faces, bad in ((m.faces[:, ::-1].copy(), True), (m.faces, False)):
        r = MeshRenderer(faces, len(V), [cam], ["shaded"], settings=RenderSettings(spp=1))
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            img = r.render(V)[0]["shaded"]
        said = [str(w.message) for w in seen if "inside out" in str(w.message)]
        assert bool(said) == bad and (float(img.sum()) == 0) == bad, (bad, said)


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"width": 0}, "width must be a whole number >= 1"),
        ({"height": -4}, "height must be a whole number >= 1"),
        ({"fov_deg": 0.0}, "fov_deg must be in (0, 180)"),
        ({"fov_deg": float("nan")}, "fov_deg must be in (0, 180)"),
        ({"fov_deg": 180.0}, "fov_deg must be in (0, 180)"),
        ({"near_clip": 0.0}, "clip planes must satisfy 0 < near_clip < far_clip"),
    ],
)
def test_cameras_with_impossible_sizes_or_fields_of_view_are_refused(kw, words):
    """Width 0 was a Dr.Jit size error, -4 a torch one, fov 0 a ZeroDivisionError, fov NaN an
    all-zero render with no word, fov 180 Mitsuba's parser message."""
    args = {"name": "c", "to_world": np.eye(4), "fov_deg": 40.0, "width": 8, "height": 8, **kw}
    with pytest.raises(ValueError, match=re.escape(f"camera c: {words}")):
        Camera(**args)


@pytest.mark.parametrize(
    "kw", [{"intensity": -10.0}, {"intensity": (1.0, 2.0)}, {"position": (0.0, 0.0, float("nan"))}]
)
def test_impossible_lights_and_a_black_shading_depth_are_refused(kw):
    """A negative intensity rendered a negative image; NaN, NaN pixels; shading_max_depth=1
    (Mitsuba's emitters only) an all-black shaded pass."""
    with pytest.raises(ValueError, match="PointLight: "):
        PointLight(**kw)
    with pytest.raises(ValueError, match="shading_max_depth=1: must be an integer >= 2"):
        RenderSettings(shading_max_depth=1)


def test_new_clip_planes_are_refused_where_mitsubas_sensors_keep_the_old_ones():
    """`render(cameras=...)` with other near/far clips: the mask, depth and normals took them
    and the shaded pass kept the first ones (half the image's coverage apart), silently."""
    m = trimesh.creation.icosphere(2, radius=0.5)
    v, f = torch.tensor(np.asarray(m.vertices), dtype=torch.float32), np.asarray(m.faces)
    old = [Camera("c", look_at((0, 0, 2.5), (0, 0, 0)), 40.0, 16, 16)]
    new = [Camera("c", look_at((0, 0, 2.5), (0, 0, 0)), 40.0, 16, 16, near_clip=2.2)]
    light = [PointLight((0, 0, 3), (8, 8, 8))]
    shaded = MeshRenderer(f, len(v), old, ["shaded"], lights=light, settings=RenderSettings(spp=2))
    with pytest.raises(ValueError, match="near_clip / far_clip cannot change"):
        shaded.render(v, cameras=new)
    projective = RenderSettings(spp=2, boundary="projective")
    with pytest.raises(ValueError, match="near_clip / far_clip cannot change"):
        MeshRenderer(f, len(v), old, ["mask"], settings=projective).render(v, cameras=new)
    mask = MeshRenderer(f, len(v), old, ["mask"], settings=RenderSettings(spp=2))
    cut = mask.render(v, cameras=new)[0]["mask"].sum()
    fresh = MeshRenderer(f, len(v), new, ["mask"], settings=RenderSettings(spp=2))
    assert torch.equal(cut, fresh.render(v)[0]["mask"].sum())
