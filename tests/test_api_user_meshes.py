"""The Python API on a user's own meshes and scenes, as a render test relies on it: every pass is
bit-for-bit deterministic (in one process and across processes), seeds matter, `render_many`
equals separate renders, the mask gradient matches finite differences, `DiffScene` gives
gradients of a user's scene dict, and bad inputs raise errors that name the problem."""

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from drlab import DiffScene, MeshRenderer, RenderSettings, front_rig, render_many

PASSES = ["normals", "depth", "mask", "segments", "shaded"]


def _sphere(subdivisions=2):
    """A user's mesh: trimesh icosphere (faces, float32 vertices)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.6)
    return m.faces, torch.tensor(m.vertices, dtype=torch.float32)


def _torus():
    """A user's mesh with a hole: trimesh torus."""
    m = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25)
    return m.faces, torch.tensor(m.vertices, dtype=torch.float32)


def _renderer(faces, verts, passes=PASSES, res=16, spp=2):
    """Every pass; segments label the vertices by the sign of x."""
    labels = (verts[:, 0] > 0).long().numpy()
    return MeshRenderer(
        faces,
        len(verts),
        front_rig(res),
        passes,
        labels=labels,
        label_names=["l", "r"],
        settings=RenderSettings(spp=spp),
    )


def _digest(views) -> dict:
    """sha1 of every (view, pass) image's bytes."""
    return {
        f"{i}/{k}": hashlib.sha1(t.detach().numpy().tobytes()).hexdigest()
        for i, v in enumerate(views)
        for k, t in sorted(v.items())
    }


@pytest.mark.parametrize("spp", [1, 3, 8])
def test_every_pass_is_bit_for_bit_repeatable_and_seeded(spp):
    faces, v = _torus()
    r = _renderer(faces, v, spp=spp)
    a, b, c = (_digest(r.render(v, seed=s)) for s in (4, 4, 5))
    assert a == b
    assert all(a[k] != c[k] for k in a), [k for k in a if a[k] == c[k]]


_CHILD = """
import drlab, hashlib, sys, torch
sys.path.insert(0, {here!r})
import test_api_user_meshes as t
faces, v = t._torus()
print(sorted(t._digest(t._renderer(faces, v, spp=4).render(v, seed=9)).items()))
"""


def test_same_bits_in_another_process():
    here = str(__import__("pathlib").Path(__file__).parent)
    out = subprocess.run(
        [sys.executable, "-c", _CHILD.format(here=here)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    faces, v = _torus()
    mine = sorted(_digest(_renderer(faces, v, spp=4).render(v, seed=9)).items())
    assert out.stdout.strip().splitlines()[-1] == str(mine)


def test_passes_are_consistent_on_a_torus():
    faces, v = _torus()
    out = _renderer(faces, v, res=24, spp=4).render(v)[0]
    mask = out["mask"]
    assert torch.equal(out["segments"].sum(-1, keepdim=True), mask)
    covered = mask[..., 0] > 0.999
    assert torch.allclose(out["normals"][covered].norm(dim=-1), torch.ones(()), atol=1e-4)
    assert out["depth"][12, 12, 0] == 0 and mask[12, 12, 0] == 0  # the hole
    assert all(torch.isfinite(t).all() for t in out.values())


def test_render_many_equals_separate_renders():
    (fa, va0), (fb, vb0) = _sphere(), _torus()
    ra, rb = (_renderer(f, v, ["normals", "mask"]) for f, v in ((fa, va0), (fb, vb0)))
    va, vb = va0.clone().requires_grad_(), vb0.clone().requires_grad_()

    def total(views_a, views_b):
        return sum(t.sum() for vs in (views_a, views_b) for t in vs[0].values())

    many = render_many([ra, rb], [va, vb], seed=3)
    g_many = torch.autograd.grad(total(*many), [va, vb])
    one = ra.render(va, seed=3), rb.render(vb, seed=3)
    g_one = torch.autograd.grad(total(*one), [va, vb])
    assert _digest(many[0]) == _digest(one[0]) and _digest(many[1]) == _digest(one[1])
    assert all(torch.equal(x, y) for x, y in zip(g_many, g_one))


def test_mask_gradient_matches_central_differences():
    """AD vs FD of a weighted mask sum, inflating a coarse sphere (measured ratio 0.98-1.00)."""
    faces, v0 = _sphere(subdivisions=1)
    r = _renderer(faces, v0, ["mask"], res=24, spp=256)
    w = torch.rand(24, 24, 1, generator=torch.Generator().manual_seed(0))

    def loss(v):
        return (r.render(v)[0]["mask"] * w).sum()

    v = v0.clone().requires_grad_()
    (grad,) = torch.autograd.grad(loss(v), v)
    d, h = v0 / v0.norm(dim=1, keepdim=True), 0.01
    with torch.no_grad():
        fd = float(loss(v0 + h * d) - loss(v0 - h * d)) / (2 * h)
    assert abs(float((grad * d).sum()) / fd - 1) < 0.1


def _plane_scene():
    """A user's scene dict: a diffuse rectangle under a point light, 12 px."""
    from drlab.framework.render import backend

    backend.init()
    look = (
        backend.mitsuba()
        .ScalarTransform4f()
        .look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
    )
    film = {"type": "hdrfilm", "width": 12, "height": 12, "rfilter": {"type": "box"}}
    rgb = {"type": "rgb", "value": [0.5, 0.5, 0.5]}
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "cam": {"type": "perspective", "fov": 40, "to_world": look, "film": film},
        "plane": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": rgb}},
        "light": {
            "type": "point",
            "position": [0, 0, 1.5],
            "intensity": {"type": "rgb", "value": [5.0, 5.0, 5.0]},
        },
    }


def test_diff_scene_on_a_user_scene_dict():
    s = DiffScene(_plane_scene(), {"albedo": "plane.bsdf.reflectance.value"})
    albedo = torch.tensor([0.5, 0.4, 0.3], requires_grad=True)
    img = s.render({"albedo": albedo}, spp=16, seed=1)
    img.sum().backward()
    expect = img.detach().sum((0, 1)) / albedo.detach()  # radiance is linear in the albedo
    assert torch.allclose(albedo.grad, expect, rtol=0.03)
    with torch.no_grad():
        assert torch.equal(s.render({"albedo": albedo}, spp=16, seed=1), img.detach())


@pytest.mark.parametrize(
    "case, match",
    [
        ("count", r"vertices must have shape \(162, 3\), got \(161, 3\)"),
        ("columns", r"got \(162, 2\)"),
        ("face_range", "face index out of range"),
        ("labels", r"labels must have shape \(162,\)"),
    ],
)
def test_bad_inputs_name_the_problem(case, match):
    faces, v = _sphere()
    with pytest.raises(ValueError, match=match):
        if case == "face_range":
            MeshRenderer(faces + 1, len(v), front_rig(8), ["mask"])
        elif case == "labels":
            MeshRenderer(faces, len(v), front_rig(8), ["segments"], labels=[0], label_names=["a"])
        else:
            _renderer(faces, v, ["mask"], res=8).render(v[:-1] if case == "count" else v[:, :2])


def test_other_float_dtypes_render_like_float32():
    faces, v = _sphere()
    r = _renderer(faces, v, ["normals", "mask"], res=8)
    assert _digest(r.render(v.double())) == _digest(r.render(v))


def _nan_vertex(v):
    """`v` with the first vertex's x set to NaN."""
    v = v.clone()
    v[0, 0] = float("nan")
    return v


@pytest.mark.parametrize(
    "case, why",
    [
        ("numpy_vertices", "must be a torch tensor"),
        ("quad_faces", "must be \\(F, 3\\) triangles"),
        ("no_faces", "at least one triangle"),
        ("float_faces", "whole-number"),
        ("spp0", "spp=0"),
        ("complex_vertices", "real numbers"),
        ("edge_density", "edge_density"),
        ("edge_side_px", "edge_side_px=0"),
        ("inf_vertices", "NaN or inf"),
        ("huge_float64_vertices", "exceed float32's range"),
    ],
)
def test_bad_inputs_raise_a_value_error_naming_the_problem(case, why):
    """Bad input from Python raises a ValueError that says what is wrong (it used to be an
    AttributeError 'to', Mitsuba's Vector3u TypeError, a silent truncation of 0.5 indices, a
    Dr.Jit 'incompatible sizes' RuntimeError, and the imaginary part dropped with a warning)."""
    faces, v = _sphere()
    calls = {
        "numpy_vertices": lambda: _renderer(faces, v, ["mask"], res=8).render(v.numpy()),
        "quad_faces": lambda: MeshRenderer(np.zeros((3, 4), int), 4, front_rig(8), ["mask"]),
        "no_faces": lambda: MeshRenderer(np.zeros((0, 3), int), 4, front_rig(8), ["mask"]),
        "float_faces": lambda: MeshRenderer(faces + 0.5, len(v), front_rig(8), ["mask"]),
        "spp0": lambda: MeshRenderer(
            faces, len(v), front_rig(8), ["mask"], settings=RenderSettings(spp=0)
        ).render(v),
        "complex_vertices": lambda: _renderer(faces, v, ["mask"], res=8).render(
            v.to(torch.complex64)
        ),
        "edge_density": lambda: RenderSettings(edge_density=float("nan")),
        "edge_side_px": lambda: RenderSettings(edge_side_px=0),
        "huge_float64_vertices": lambda: _renderer(faces, v, ["mask"], res=8).render(
            v.double().index_fill_(0, torch.tensor([2]), 1e39)
        ),
        "inf_vertices": lambda: render_many(
            [_renderer(faces, v, ["mask"], res=8)],
            [v.clone().index_fill_(0, torch.tensor([3]), float("inf"))],
        ),
    }
    with pytest.raises(ValueError, match=why):
        calls[case]()


def test_nan_vertices_are_refused_naming_the_row():
    """A NaN vertex is refused before the render: its triangles are seldom hit (here a NaN
    vertex of an icosphere leaves every pixel of an 8 px view finite), so neither the image
    nor a loss would show it."""
    faces, v = _sphere()
    with pytest.raises(ValueError, match="NaN or inf \\(first at row 0\\)"):
        _renderer(faces, v, ["normals"], res=8).render(_nan_vertex(v))


def test_diffscene_names_an_unknown_or_wrong_size_input():
    """`DiffScene.render` with an input name the scene does not have, or a colour of 2 values,
    says which input and what it takes (they were ignored / an opaque Dr.Jit error)."""
    from drlab.framework.render import backend

    backend.init()
    look = (
        backend.mitsuba()
        .ScalarTransform4f()
        .look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
    )
    scene = {
        "type": "scene",
        "integrator": {"type": "direct"},
        "plane": {
            "type": "rectangle",
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}},
        },
        "grey": {
            "type": "rectangle",
            "to_world": backend.mitsuba().ScalarTransform4f().translate([0, 0, -5]),
            "bsdf": {"type": "diffuse"},  # a uniform (one-value) reflectance
        },
        "light": {"type": "point", "position": [0, 0, 2], "intensity": {"type": "rgb", "value": 3}},
        "cam": {
            "type": "orthographic",
            "to_world": look,
            "film": {"type": "hdrfilm", "width": 4, "height": 4, "rfilter": {"type": "box"}},
        },
    }
    ds = DiffScene(
        scene, {"albedo": "plane.bsdf.reflectance.value", "grey": "grey.bsdf.reflectance.value"}
    )
    good = ds.render({"albedo": torch.tensor([0.5, 0.5, 0.5]), "grey": torch.tensor(0.3)}, spp=1)
    assert good.shape[:2] == (4, 4) and float(good.mean()) > 0
    with pytest.raises(KeyError, match="unknown inputs \\['albedoo'\\]"):
        ds.render({"albedo": torch.ones(3), "grey": torch.ones(1), "albedoo": torch.ones(3)}, spp=1)
    with pytest.raises(ValueError, match="'albedo' .* has 2 values"):
        ds.render({"albedo": torch.ones(2), "grey": torch.ones(1)}, spp=1)
    with pytest.raises(ValueError, match="'grey' .* has 3 values .* takes 1"):
        ds.render({"albedo": torch.ones(3), "grey": torch.ones(3)}, spp=1)


def test_a_two_sided_sheet_has_finite_normals():
    """A face and its reversed copy over the same vertices (a two-sided sheet): the corners'
    area-weighted normals cancel to 0, and normalising their interpolation gave NaN normals on
    every covered pixel (and a NaN gradient). The hit triangle's own normal, turned toward the
    camera, stands in: +z on the z = 0 quad seen from +z, the depth and mask as one-sided."""
    v = torch.tensor([[-0.5, -0.4, 0], [0.5, -0.4, 0], [0.5, 0.4, 0], [-0.5, 0.4, 0]])
    f = np.array([[0, 1, 2], [2, 3, 0]])
    out = {}
    for name, faces in (("one", f), ("two", np.concatenate([f, f[:, ::-1]]))):
        r = MeshRenderer(faces, 4, front_rig(16), ["normals", "depth", "mask"],
                         settings=RenderSettings(spp=4))  # fmt: skip
        vr = v.clone().requires_grad_(True)
        (view,) = r.render(vr, seed=1)
        (g,) = torch.autograd.grad(view["normals"].sum() + view["depth"].sum(), vr)
        assert torch.isfinite(g).all(), name
        out[name] = {k: t.detach() for k, t in view.items()}
    n, cov = out["two"]["normals"], out["two"]["mask"][..., 0] > 0.999
    assert int(cov.sum()) > 20 and torch.isfinite(n).all()
    assert torch.allclose(n[cov][:, 2], torch.ones(int(cov.sum())), atol=1e-5)
    assert torch.equal(out["two"]["mask"], out["one"]["mask"])
    assert torch.allclose(out["two"]["depth"], out["one"]["depth"], atol=1e-5)
