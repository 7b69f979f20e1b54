"""DiffScene inputs that are mesh arrays other than positions: a `mesh_attribute` albedo
(`vertex_color`, read from a PLY as a scan would bring it) and texture coordinates. The render is
checked against an independent barycentric interpolation, gradients against central FD."""

import numpy as np
import pytest
import torch

from drlab import DiffScene
from drlab.framework.render import backend
from drlab.framework.testing import directional_derivatives, gradient_agreement

# a four-sided pyramid seen from above (apex towards the camera): convex, so under a constant
# environment every point sees the whole sky and a diffuse surface returns its albedo
V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0, 0, 0.3]], np.float32)
F = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
UV = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9], [0.5, 0.5]], np.float32)
C = np.random.default_rng(0).uniform(0.2, 0.8, (5, 3)).astype(np.float32)
RES = 16
# BSDF sampling only: for a diffuse surface under a constant emitter each sample's weight is the
# albedo itself, so the only noise left is where in the pixel a sample lands
INTEGRATOR = {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1}


def _write_ply(path, colours=True, normals=False):
    props = (
        "property float x\nproperty float y\nproperty float z\nproperty float u\nproperty float v\n"
    )
    if colours:
        props += "property float r\nproperty float g\nproperty float b\n"
    head = f"ply\nformat ascii 1.0\nelement vertex {len(V)}\n{props}"
    head += f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    rows = [" ".join(map(str, [*v, *uv, *(c if colours else [])])) for v, uv, c in zip(V, UV, C)]
    path.write_text(
        head + "\n".join(rows) + "\n" + "\n".join("3 " + " ".join(map(str, f)) for f in F) + "\n"
    )
    return str(path)


def _scene(ply, reflectance, face_normals=False):
    mi = backend.mitsuba()
    sensor_to_world = mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0])
    return {
        "type": "scene",
        "q": {
            "type": "ply",
            "filename": ply,
            "face_normals": face_normals,
            "bsdf": {"type": "diffuse", "reflectance": reflectance},
        },
        "e": {"type": "constant"},
        "s": {
            "type": "orthographic",  # looks down -z at [-1, 1]^2: pixel rows from +y down
            "to_world": sensor_to_world,
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
        },
    }


def _barycentric_image(colours, sub=8):
    """(RES, RES, 3): each pixel's mean over sub x sub points of the colours interpolated
    barycentrically on the pyramid's projection (independent of Mitsuba)."""
    t = (np.arange(RES * sub) + 0.5) / (RES * sub) * 2 - 1
    X, Y = np.meshgrid(t, -t)
    P = np.stack([X, Y], -1).reshape(-1, 2)
    out = np.zeros((len(P), 3))
    for f in F:
        a, b, c = V[f, :2].astype(np.float64)
        lam12 = np.linalg.solve(np.array([b - a, c - a]).T, (P - a).T).T
        lam = np.c_[1 - lam12.sum(1), lam12]
        inside = (lam >= -1e-12).all(1)
        out[inside] = lam[inside] @ colours[f]
    return out.reshape(RES, sub, RES, sub, 3).mean((1, 3))


@pytest.fixture(scope="module")
def colour_scene(tmp_path_factory):
    backend.init()
    ply = _write_ply(tmp_path_factory.mktemp("ply") / "pyramid.ply")
    albedo = {"type": "mesh_attribute", "name": "vertex_color"}
    return DiffScene(_scene(ply, albedo), {"c": "q.vertex_color"}, integrator=INTEGRATOR)


def test_vertex_colour_input_renders_its_barycentric_interpolation(colour_scene):
    other = C[::-1].copy()  # another set of colours: the input, not the file's, is rendered
    with torch.no_grad():
        img = colour_scene.render({"c": torch.tensor(other)}, spp=256).numpy()
    err = np.abs(img - _barycentric_image(other))
    # the image mirrored in x (what a wrong row/column order of the array would give) is 0.14 off
    assert err.mean() < 0.012 and err.max() < 0.06, (err.mean(), err.max())
    flat = colour_scene.render({"c": torch.tensor(other).reshape(-1)}, spp=256)
    assert torch.allclose(flat, torch.tensor(img), atol=1e-6)


def _slope_and_correlation(ds, name, at, scale, seed):
    """AD against central FD (6 random directions of size `scale` around the array `at`) of a
    fixed random weighting of the image rendered with input `name` = the moved array."""
    g = torch.Generator().manual_seed(seed)
    W = torch.rand(RES, RES, 3, generator=g)
    dirs = torch.randn(6, *at.shape, generator=g, dtype=torch.float64) * scale

    def loss(theta):
        x = torch.tensor(at, dtype=torch.float64) + torch.einsum("k,kij->ij", theta, dirs)
        return (ds.render({name: x.float()}, spp=16, seed=3) * W).sum()

    ad, fd = directional_derivatives(loss, 6, 1e-2)
    slope, corr, _ = gradient_agreement(ad, fd)
    return slope, corr


def test_vertex_colour_gradient_matches_central_differences(colour_scene):
    slope, corr = _slope_and_correlation(colour_scene, "c", C, 0.1, seed=1)
    assert abs(slope - 1) < 0.02 and corr > 0.999, (slope, corr)


def test_texcoord_gradient_matches_central_differences(tmp_path):
    backend.init()
    mi = backend.mitsuba()
    u, v = np.meshgrid(np.linspace(0, 1, 32), np.linspace(0, 1, 32))
    tex = np.stack([0.5 + 0.4 * np.sin(6 * u), 0.5 + 0.4 * np.cos(5 * v), 0.5 + 0.3 * u * v], -1)
    ply = _write_ply(tmp_path / "pyramid.ply", colours=False)
    bitmap = {"type": "bitmap", "bitmap": mi.Bitmap(tex.astype(np.float32)), "raw": True}
    ds = DiffScene(_scene(ply, bitmap), {"uv": "q.vertex_texcoords"}, integrator=INTEGRATOR)
    slope, corr = _slope_and_correlation(ds, "uv", UV, 0.05, seed=2)
    assert abs(slope - 1) < 0.1 and corr > 0.99, (slope, corr)


def test_mesh_array_inputs_of_the_wrong_layout_are_refused(colour_scene, tmp_path):
    with pytest.raises(
        ValueError, match=r"'c' \(q.vertex_color\) has shape \(3, 5\); it takes shape \(5, 3\)"
    ):
        colour_scene.render({"c": torch.tensor(C.T.copy())})
    with pytest.raises(ValueError, match="has 12 values"):
        colour_scene.render({"c": torch.zeros(4, 3)})
    # an array the mesh does not have (face normals: no vertex normals) cannot be an input
    ply = _write_ply(tmp_path / "flat.ply", colours=False)
    scene = _scene(ply, {"type": "rgb", "value": 0.5}, face_normals=True)
    with pytest.raises(ValueError, match="'q.vertex_normals' has no values"):
        DiffScene(scene, {"n": "q.vertex_normals"}, integrator=INTEGRATOR)


def _face_colour_ply(path, colours):
    """The pyramid with one RGB colour per FACE (a PLY face property: Mitsuba's face_color)."""
    head = f"ply\nformat ascii 1.0\nelement vertex {len(V)}\n"
    head += "property float x\nproperty float y\nproperty float z\n"
    head += f"element face {len(F)}\nproperty list uchar int vertex_indices\n"
    head += "property float r\nproperty float g\nproperty float b\nend_header\n"
    rows = [" ".join(map(str, v)) for v in V]
    rows += ["3 " + " ".join(map(str, f)) + " " + " ".join(map(str, c)) for f, c in zip(F, colours)]
    path.write_text(head + "\n".join(rows) + "\n")
    return str(path)


def test_a_per_face_array_is_an_input_laid_out_by_the_face_count(tmp_path):
    """A mesh's `face_*` array (a face colour read by `mesh_attribute`) is an input of shape
    (F, C): the render shows each face in its input colour (each pixel's mean over its
    samples, against an independent per-face rasterisation), and a (N, C) array is refused."""
    backend.init()
    fc = np.random.default_rng(0).uniform(0.2, 0.9, (len(F), 3))
    ply = _face_colour_ply(tmp_path / "faces.ply", fc)
    albedo = {"type": "mesh_attribute", "name": "face_color"}
    ds = DiffScene(_scene(ply, albedo), {"c": "q.face_color"}, integrator=INTEGRATOR)
    other = fc[::-1].copy()
    with torch.no_grad():
        img = ds.render({"c": torch.tensor(other, dtype=torch.float32)}, spp=256).numpy()
    # each face's colour at its own corners is the barycentric image of per-face colours
    sub = 8
    t = (np.arange(RES * sub) + 0.5) / (RES * sub) * 2 - 1
    X, Y = np.meshgrid(t, -t)
    P = np.stack([X, Y], -1).reshape(-1, 2)
    ref = np.zeros((len(P), 3))
    for k, f in enumerate(F):
        a, b, c = V[f, :2].astype(np.float64)
        lam12 = np.linalg.solve(np.array([b - a, c - a]).T, (P - a).T).T
        inside = (lam12 >= -1e-12).all(1) & (lam12.sum(1) <= 1 + 1e-12)
        ref[inside] = other[k]
    ref = ref.reshape(RES, sub, RES, sub, 3).mean((1, 3))
    err = np.abs(img - ref)
    assert err.mean() < 0.012 and err.max() < 0.08, (err.mean(), err.max())
    with pytest.raises(ValueError, match=r"q.face_color"):
        ds.render({"c": torch.zeros(len(V), 3)})
