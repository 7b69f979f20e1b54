"""Meshes whose faces are not all wound the same way (scans, exports, trimesh assemblies): the
renderer winds them consistently first (`geometry.topology.winding_flips`), so the silhouette
gradient, the normals and the shading are those of the consistently wound mesh. Before, with 30 %
of an icosphere's faces turned over, the mask gradient's AD/FD slope was 0.62 (projective 2.41)
and the normals pass was off by a median 10.9 degrees, with the forward mask unchanged."""

import numpy as np
import pytest
import torch
import trimesh

from drlab import MeshRenderer, RenderSettings
from drlab.framework.geometry.topology import consistently_wound, oriented_rows, winding_flips
from drlab.framework.render.cameras import Camera, look_at

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _turn_over(faces, frac, seed):
    f = np.asarray(faces).copy()
    flip = np.random.default_rng(seed).random(len(f)) < frac
    f[flip] = f[flip][:, ::-1]
    return f, flip


def test_winding_flips_restores_a_consistent_winding():
    """Against trimesh's own consistency test: random turn-overs are undone, each piece keeps
    its majority's winding (an inward box stays inward), a consistent mesh is untouched."""
    ico = trimesh.creation.icosphere(3)
    f = ico.faces
    assert not winding_flips(f).any() and consistently_wound(f) is not None
    mixed, _ = _turn_over(f, 0.3, 1)
    assert not trimesh.Trimesh(ico.vertices, mixed, process=False).is_winding_consistent
    fixed = consistently_wound(mixed)
    assert np.array_equal(oriented_rows(fixed), oriented_rows(f))
    assert np.array_equal(fixed[:, 0], mixed[:, 0])  # corner 0 stays first
    mostly, _ = _turn_over(f, 0.8, 2)  # the majority is turned over: all end turned over
    assert np.array_equal(oriented_rows(consistently_wound(mostly)), oriented_rows(f[:, ::-1]))
    box = trimesh.creation.box()
    inward = box.faces[:, ::-1] + len(ico.vertices)
    both = np.concatenate([mixed, inward])
    out = consistently_wound(both)
    assert np.array_equal(oriented_rows(out[: len(f)]), oriented_rows(f))
    assert np.array_equal(oriented_rows(out[len(f) :]), oriented_rows(inward))
    # an edge of three faces (a fin) is not followed; the rest still becomes consistent
    fin = np.concatenate([mixed, [[f[0, 0], f[0, 1], len(ico.vertices) + 8]]])
    assert np.array_equal(oriented_rows(consistently_wound(fin)[: len(f)]), oriented_rows(f))


def test_the_majority_winding_wins_whichever_face_comes_first():
    """Exactly the minority is turned over, whether face 0 is in it or not: face 0 alone turned
    over (only it flips back), a few faces other than face 0 turned over, and the majority
    turned over with face 0 among the faces that kept their winding (the rest then follow the
    majority: face 0 and the others not turned are the ones flipped)."""
    f = trimesh.creation.icosphere(2).faces
    g = f.copy()
    g[0] = g[0, ::-1]
    assert np.flatnonzero(winding_flips(g)).tolist() == [0]
    some = np.array([5, 17, 40, 41, 300])
    g = f.copy()
    g[some] = g[some][:, ::-1]
    assert np.flatnonzero(winding_flips(g)).tolist() == some.tolist()
    most = np.ones(len(f), bool)
    most[[0, 9, 77]] = False
    g = f.copy()
    g[most] = g[most][:, ::-1]
    assert np.flatnonzero(winding_flips(g)).tolist() == [0, 9, 77]


@pytest.mark.parametrize("boundary", ["edge", "projective"])
def test_mixed_winding_renders_and_differentiates_as_the_consistent_mesh(boundary):
    """30 % of an icosphere's faces turned over: the mask, its gradient (edge-sampled or
    projective) and the normals equal those of the consistently wound icosphere."""
    m = trimesh.creation.icosphere(2, radius=0.5)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    mixed, flip = _turn_over(m.faces, 0.3, 7)
    assert flip.sum() > 50
    w = torch.linspace(0.2, 1.8, 32 * 32).reshape(32, 32, 1)
    res = {}
    for name, faces in (("good", m.faces), ("mixed", mixed)):
        cams = [Camera("a", look_at((0.3, 0.2, 2.2), (0, 0, 0)), 40.0, 32, 32)]
        s = RenderSettings(spp=16, edge_density=4, boundary=boundary)
        r = MeshRenderer(faces, len(v), cams, ["mask", "normals"], settings=s)
        vr = v.clone().requires_grad_(True)
        (view,) = r.render(vr, seed=3)
        (g,) = torch.autograd.grad((view["mask"] * w).sum(), vr)
        res[name] = (view["mask"].detach(), view["normals"].detach(), g)
    (ma, na, ga), (mb, nb, gb) = res["good"], res["mixed"]
    assert torch.equal(ma, mb)
    assert torch.allclose(na, nb, atol=1e-5)
    scale = float(ga.abs().max())
    assert scale > 0 and float((ga - gb).abs().max()) <= 1e-4 * scale, (
        float((ga - gb).abs().max()),
        scale,
    )


@pytest.mark.parametrize("scale", [1e-6, 1e-8])
def test_normals_of_a_tiny_mesh_are_those_of_the_unit_mesh(scale):
    """The vertex normals' epsilon (1e-12 on summed normals that scale with the area) shortened
    the normals of a mesh 1e-6 across (the normals pass off by 1e-2) and zeroed those of one
    1e-9 across (NaN). Through the Python API (`drlab render` normalises the mesh first)."""
    m = trimesh.creation.icosphere(2, radius=0.5)
    out = []
    for s in (1.0, scale):
        v = torch.tensor(m.vertices * s, dtype=torch.float32)
        cams = [Camera("a", look_at((0.3 * s, 0.2 * s, 2.2 * s), (0, 0, 0)), 40.0, 24, 24,
                       near_clip=1e-3 * s, far_clip=1e2 * s)]  # fmt: skip
        r = MeshRenderer(m.faces, len(v), cams, ["normals", "mask"], settings=RenderSettings(spp=4))
        (view,) = r.render(v, seed=1)
        out.append(view)
    full = (out[0]["mask"][..., 0] > 0.999) & (out[1]["mask"][..., 0] > 0.999)
    assert int(full.sum()) > 100
    n0, n1 = out[0]["normals"][full], out[1]["normals"][full]
    assert torch.isfinite(n1).all() and float((n0 - n1).abs().max()) < 1e-3
