"""The render bridge: passes against an independent ray caster (trimesh) and gradients against
central finite differences; no kernel recompilation and bounded memory across steps."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from drlab.framework import testing
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mesh_renderer import MeshRenderer
from drlab.framework.render.settings import PointLight, RenderSettings

RES = 32


def sphere(sub=3, r=0.5):
    m = trimesh.creation.icosphere(sub, radius=r)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def two_spheres():
    """Two spheres, one partly behind the other: occlusion and depth discontinuities."""
    v1, f1 = sphere(3, 0.4)
    v2, f2 = sphere(3, 0.3)
    v1 = v1 + np.array([-0.15, 0.05, 0.1], np.float32)
    v2 = v2 + np.array([0.35, -0.1, -0.3], np.float32)
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])


def cams(res=RES):
    return [
        Camera("front", look_at((0.1, 0.2, 2.5), (0, 0, 0)), 40.0, res, res),
        Camera("side", look_at((2.2, 0.3, 1.0), (0, 0, 0)), 35.0, res + 8, res),
    ]


def trimesh_cast(v, f, cam):
    """Independent reference: hit mask and ray distance at pixel centres (trimesh, no Mitsuba)."""
    mesh = trimesh.Trimesh(v, f, process=False)
    ys, xs = np.mgrid[0 : cam.height, 0 : cam.width]
    d = cam.ray_directions(xs.ravel() + 0.5, ys.ravel() + 0.5)
    o = np.repeat(cam.origin[None], len(d), 0)
    locs, ray_idx, _ = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_location(
        o, d, multiple_hits=False
    )
    depth = np.zeros(len(d))
    depth[ray_idx] = np.linalg.norm(locs - o[ray_idx], axis=1)
    hit = np.zeros(len(d), bool)
    hit[ray_idx] = True
    return hit.reshape(cam.height, cam.width), depth.reshape(cam.height, cam.width)


def test_mask_and_depth_match_independent_ray_caster():
    v, f = two_spheres()
    cs = cams()
    r = MeshRenderer(f, len(v), cs, ["mask", "depth", "normals"], settings=RenderSettings(spp=256))
    out = r.render(torch.tensor(v))
    for cam, o in zip(cs, out):
        hit, depth = trimesh_cast(v, f, cam)
        mask = o["mask"][..., 0].numpy()
        pred = mask > 0.5
        iou = (pred & hit).sum() / (pred | hit).sum()
        assert iou >= 0.99, (cam.name, iou)
        # depth where the pixel is fully covered and away from depth discontinuities
        ours = o["depth"][..., 0].numpy()
        interior = (mask > 0.999) & hit
        rel = np.abs(ours[interior] - depth[interior]) / depth[interior]
        assert np.median(rel) < 0.002 and np.mean(rel[rel < 0.05]) <= 0.01, (cam.name, np.mean(rel))
        near_hit = torch.nn.functional.max_pool2d(
            torch.tensor(hit, dtype=torch.float32)[None, None], 3, 1, 1
        )[0, 0].numpy()
        assert (ours[near_hit == 0] == 0).all()  # background, away from the silhouette
        n = o["normals"].numpy()
        norms = np.linalg.norm(n[interior], axis=-1)
        assert np.allclose(norms, 1, atol=1e-4)


def test_hit_search_follows_a_moving_mesh_like_a_ray_triangle_test():
    """The hit-search BVH is rebuilt whenever the vertices move: after each of three uploads
    of other vertices, every ray's hit triangle equals the nearest hit of a brute-force
    ray-triangle test over all triangles (trimesh, no BVH of Mitsuba's)."""
    from drlab.framework.render.raycast import BatchedRayCast

    v0, f = two_spheres()
    cs = cams(16)
    caster = BatchedRayCast(f, len(v0), cs, spp=2, with_normals_depth=False)
    g = np.random.default_rng(3)
    for k in range(3):
        v = (v0 * (1 + 0.2 * k) + g.normal(0, 0.01, v0.shape)).astype(np.float32)
        o, d, prim = caster.hit_search(torch.tensor(v), seed=k)
        mesh = trimesh.Trimesh(v, f, process=False)
        tri, ray_idx = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_id(
            o.numpy().astype(np.float64), d.numpy().astype(np.float64), multiple_hits=False
        )
        ref = np.full(len(o), -1)
        ref[ray_idx] = tri
        ours = prim.numpy()
        assert (ours >= 0).mean() > 0.2  # the spheres fill part of the views
        # rays through a shared edge or vertex may name either triangle: 1 in 2,000 allowed
        assert (ours != ref).mean() < 5e-4, (k, int((ours != ref).sum()))


def test_hit_search_scene_stays_out_of_the_current_variant():
    """The casters' Mitsuba scenes are built in the `*_ad_mono` sibling variant, so their
    shapegroups and instances never join the virtual calls of the user's own renders in the
    current variant (`backend.geometry_variant` says why); the current variant is unchanged."""
    from drlab.framework.render import backend
    from drlab.framework.render.raycast import BatchedRayCast

    mi = backend.mitsuba()
    current = mi.variant()
    sibling = backend.geometry_variant()
    if current.endswith("_ad_mono"):  # DRLAB_VARIANT chose the sibling itself
        assert sibling is None
        return
    assert sibling == current.split("_")[0] + "_ad_mono"
    v, f = two_spheres()
    caster = BatchedRayCast(f, len(v), cams(8), spp=1, with_normals_depth=False)
    assert mi.variant() == current
    assert isinstance(caster._scene, getattr(mi, sibling).Scene)
    assert not isinstance(caster._scene, mi.Scene)


def test_normals_point_outward_on_sphere():
    v, f = sphere(4, 0.5)
    cam = cams()[0]
    out = MeshRenderer(
        f, len(v), [cam], ["normals", "depth"], settings=RenderSettings(spp=4)
    ).render(torch.tensor(v))[0]
    hit, depth = trimesh_cast(v, f, cam)
    ys, xs = np.mgrid[0 : cam.height, 0 : cam.width]
    d = cam.ray_directions(xs.ravel() + 0.5, ys.ravel() + 0.5).reshape(cam.height, cam.width, 3)
    p = cam.origin + d * depth[..., None]
    expected = p / np.linalg.norm(p, axis=-1, keepdims=True)
    inner = hit & (out["depth"][..., 0].numpy() > 0)
    cos = (out["normals"].numpy()[inner] * expected[inner]).sum(-1)
    assert np.median(cos) > 0.999 and cos.min() > 0.95


def assert_slope(ad, fd, corr_min=0.98, tol=0.1, what=""):
    """AD vs finite differences over several directional derivatives: the least-squares slope
    of AD on FD within `tol` of 1 (scale errors fail) and their correlation >= `corr_min`."""
    ad, fd = np.asarray(ad, float), np.asarray(fd, float)
    slope = float(ad @ fd / (fd @ fd))
    corr = float(np.corrcoef(ad, fd)[0, 1])
    assert abs(slope - 1) < tol and corr >= corr_min, (what, slope, corr, ad, fd)
    assert np.abs(fd).max() > 0


def _directional_check(
    passes, make_loss, params, settings, res=RES, interior_only=False, seed=3, eps=None
):
    """AD vs central finite differences of loss(render(T(theta) v)) for a few scalar thetas.

    theta: translation x, translation y, uniform scale about the origin.
    """
    v, f = two_spheres()
    cs = cams(res)
    r = MeshRenderer(f, len(v), cs, passes, settings=settings, **params)
    v0 = torch.tensor(v, dtype=torch.float64)

    def deform(theta):
        return (
            v0 * (1 + theta[2])
            + torch.stack([theta[0], theta[1], torch.zeros((), dtype=theta.dtype)])
        ).float()

    def loss(theta):
        return make_loss(r.render(deform(theta), seed=seed))

    return testing.directional_derivatives(loss, 3, eps or 1.0 / res)


def _weights(res, seed, channels=1, widths=None):
    """Smooth random weight images (bilinear 4x4 noise) for the two views of `cams`: smooth
    weights keep finite differences of Monte Carlo coverage well conditioned."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for w in widths or (res, res + 8):
        lo = torch.rand(1, channels, 4, 4, generator=g) * 2 - 0.7
        out.append(
            torch.nn.functional.interpolate(
                lo, size=(res, w), mode="bilinear", align_corners=False
            )[0].permute(1, 2, 0)
        )
    return out


# boundary estimators and the settings their FD checks use (edge: dense stratified edge samples;
# projective: many primary-silhouette samples)
BOUNDARY = {
    "edge": RenderSettings(spp=256, boundary="edge", edge_density=16),
    "projective": RenderSettings(spp=256, boundary="projective", sppp=64),
}


@pytest.mark.parametrize("boundary", list(BOUNDARY))
def test_mask_gradient_matches_finite_differences_at_silhouette(boundary):
    """The mask's gradient is entirely the silhouette boundary term (coverage is flat inside)."""
    ads, fds = [], []
    for k in range(4):
        w = _weights(RES, k)
        loss = lambda out: sum((wi * o["mask"]).sum() for wi, o in zip(w, out))
        ad, fd = _directional_check(["mask"], loss, {}, BOUNDARY[boundary], seed=k)
        ads += list(ad)
        fds += list(fd)
    assert_slope(ads, fds, what=f"mask/{boundary}")
    assert np.abs(ads).max() > 1.0  # a non-trivial gradient


@pytest.mark.parametrize("boundary", list(BOUNDARY))
def test_segments_gradient_matches_finite_differences(boundary):
    v, _ = two_spheres()
    labels = (v[:, 1] > 0.0).astype(np.int64) + 2 * (v[:, 0] > 0.2)
    ads, fds = [], []
    for k in range(3 if boundary == "edge" else 2):  # (the projective path costs more)
        w = _weights(RES, 10 + k, channels=4)
        loss = lambda out: sum((wi * o["segments"]).sum() for wi, o in zip(w, out))
        ad, fd = _directional_check(
            ["segments"],
            loss,
            {"labels": labels, "label_names": list("abcd")},
            BOUNDARY[boundary],
            seed=k,
        )
        ads += list(ad)
        fds += list(fd)
    assert_slope(ads, fds, what=f"segments/{boundary}")


def test_face_occluding_contours_jittered_cameras_edge_vs_fd_and_projective():
    """The built-in face seen 3/4 (the nose's contour lies over the cheek, inside the face) and
    from another side, both cameras jittered: mask and segments directional derivatives of the
    edge estimator match finite differences (slope and correlation) and Mitsuba's projective
    integrator (correlation >= 0.98); moving the nose alone changes segments, not the mask."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.render.cameras import spherical_position

    res = 48
    m = builtin_face(13)
    V = m.template.double()
    nose = m.pivots["nose"].double()
    rng = np.random.default_rng(5)

    def cam(name, az, el, fov, dist, target):
        da, de = rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1)
        pos = spherical_position(dist, az + da, el + de, center=np.asarray(target))
        return Camera(name, look_at(pos, target), fov, res, res)

    cs = [
        cam("threequarter", np.pi / 2 - 0.5, 0.1, 30.0, 1.5, nose.numpy()),
        cam("other", np.pi / 2 + 0.6, -0.1, 50.0, 2.0, (0.0, 0.0, 0.0)),
    ]
    # directions: the nose alone sideways and forward, a uniform scale, a smooth random field
    wn = torch.exp(-((V - nose) ** 2).sum(1) / (2 * 0.08**2))[:, None]
    c = torch.randn(6, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    dirs = [
        wn * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
        wn * torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64),
        V.clone(),
        torch.sin(V @ c[:3].T * 3) @ c[3:] * 0.5,
    ]

    def deform(th):
        return (V + sum(th[i] * d for i, d in enumerate(dirs))).float()

    kw = {"labels": m.labels.numpy(), "label_names": list(m.label_names)}
    n_lab = len(m.label_names)
    nose_sideways = {}
    for key, ch in (("segments", n_lab), ("mask", 1)):
        grads = {}
        fds = []
        for boundary, settings in BOUNDARY.items():
            r = MeshRenderer(m.faces.numpy(), len(V), cs, [key], settings=settings, **kw)
            ads = []
            for k in range(2):
                w = _weights(res, 40 + k, ch, widths=(res, res))

                def loss(th, w=w, k=k):
                    out = r.render(deform(th), seed=k)
                    return sum((wi * o[key]).sum() for wi, o in zip(w, out))

                if boundary == "edge":
                    ad, fd = testing.directional_derivatives(loss, len(dirs), 1.0 / res)
                    fds += list(fd)
                else:  # compared with the edge estimator's AD only
                    th = torch.zeros(len(dirs), dtype=torch.float64, requires_grad=True)
                    loss(th).backward()
                    ad = th.grad.numpy()
                ads += list(ad)
            grads[boundary] = np.array(ads)
            if boundary == "edge":
                r_edge = r
        assert_slope(grads["edge"], fds, what=f"face {key}: edge vs FD")
        corr = np.corrcoef(grads["edge"], grads["projective"])[0, 1]
        assert corr >= 0.98, (key, corr, grads)
        # the nose moved sideways, seen 3/4 only: its contour lies over the cheek
        w = [torch.ones(res, res, 1) * torch.arange(1.0, ch + 1), torch.zeros(res, res, ch)]
        th = torch.zeros(len(dirs), dtype=torch.float64, requires_grad=True)
        sum((wi * o[key]).sum() for wi, o in zip(w, r_edge.render(deform(th)))).backward()
        nose_sideways[key] = float(th.grad[0])
    # an interior contour: label areas change, the coverage does not
    assert abs(nose_sideways["segments"]) > 10.0, nose_sideways
    assert abs(nose_sideways["mask"]) < 0.01 * abs(nose_sideways["segments"]), nose_sideways


def _interior_weights(res, seed, channels):
    """Weights that vanish near silhouettes, so FD sees no visibility jumps (interior gradients)."""
    v, f = two_spheres()
    ws = []
    for cam, w in zip(cams(res), _weights(res, seed, channels)):
        hit, depth = trimesh_cast(v, f, cam)
        t = torch.tensor(hit, dtype=torch.float32)[None, None]
        inner = -torch.nn.functional.max_pool2d(-t, 7, 1, 3)[0, 0]  # eroded by 3 pixels
        dep = torch.tensor(depth, dtype=torch.float32)[None, None]
        jump = torch.nn.functional.max_pool2d(dep, 7, 1, 3) + torch.nn.functional.max_pool2d(
            -dep, 7, 1, 3
        )
        inner = inner * (jump[0, 0] < 0.1)
        ws.append(w * inner[..., None])
    return ws


@pytest.mark.parametrize("pname,channels", [("normals", 3), ("depth", 1)])
def test_interior_pass_gradients_match_finite_differences(pname, channels):
    ads, fds = [], []
    for k in range(2):
        w = _interior_weights(RES, 20 + k, channels)
        loss = lambda out: sum((wi * o[pname]).sum() for wi, o in zip(w, out))
        ad, fd = _directional_check([pname], loss, {}, RenderSettings(spp=4), seed=k, eps=1e-3)
        ads += list(ad)
        fds += list(fd)
    ads, fds = np.array(ads), np.array(fds)
    assert_slope(ads, fds, corr_min=0.99, tol=0.05, what=pname)
    assert np.allclose(ads, fds, rtol=0.05, atol=0.02 * np.abs(fds).max()), (ads, fds)


def test_shaded_gradients_match_finite_differences():
    w = _interior_weights(RES, 30, 3)
    loss = lambda out: sum((wi * o["shaded"]).sum() for wi, o in zip(w, out))
    params = {"lights": [PointLight((1.0, 2.0, 3.0), (12.0, 12.0, 12.0))]}
    ad, fd = _directional_check(["shaded"], loss, params, RenderSettings(spp=64), eps=2e-3)
    assert_slope(ad, fd, corr_min=0.95, what="shaded")
    assert np.corrcoef(ad, fd)[0, 1] > 0.95 and np.allclose(
        ad, fd, rtol=0.15, atol=0.05 * np.abs(fd).max()
    ), (ad, fd)


def test_shaded_light_intensity_and_bump_gradients():
    """d(image)/d(intensity) is the image / intensity (linear); bump gradients match FD."""
    res = 24
    n = 16
    g = np.stack(
        np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n), indexing="xy"), -1
    ).reshape(-1, 2)
    v = np.concatenate([g, np.zeros((len(g), 1))], 1).astype(np.float32)
    q = np.arange(n * n).reshape(n, n)
    f = np.concatenate(
        [
            np.stack([q[:-1, :-1], q[:-1, 1:], q[1:, :-1]], -1).reshape(-1, 3),
            np.stack([q[1:, :-1], q[:-1, 1:], q[1:, 1:]], -1).reshape(-1, 3),
        ]
    )  # normals +z
    uv = (g + 0.5).astype(np.float32)
    cam = Camera("top", look_at((0, 0, 1.5), (0, 0, 0)), 30.0, res, res)
    r = MeshRenderer(
        f,
        len(v),
        [cam],
        ["shaded"],
        uvs=uv,
        bump_shape=(32, 32),
        bump_scale=1.0,
        lights=[PointLight((0.3, 0.2, 1.0), (2.0, 2.0, 2.0))],
        settings=RenderSettings(spp=16),
    )
    vt = torch.tensor(v)
    bump = (0.02 * torch.rand(32, 32, generator=torch.Generator().manual_seed(0))).requires_grad_(
        True
    )
    inten = torch.tensor([2.0, 2.0, 2.0], requires_grad=True)
    w = torch.rand(res, res, 3, generator=torch.Generator().manual_seed(1))
    img = r.render(vt, bump=bump, light_intensity=[inten], seed=5)[0]["shaded"]
    (w * img).sum().backward()
    expected = float((w * img).sum().detach()) / 2.0
    assert expected > 1.0  # the patch is lit and seen
    # radiance is linear in the intensity: d(loss)/d(each channel's intensity) = loss / 2
    assert abs(float(inten.grad.sum()) - expected) < 1e-3 * abs(expected)
    direction = torch.randn(32, 32, generator=torch.Generator().manual_seed(2)) * 0.01
    with torch.no_grad():
        lp = (
            w
            * r.render(vt, bump=bump + 1e-1 * direction, light_intensity=[inten], seed=5)[0][
                "shaded"
            ]
        ).sum()
        lm = (
            w
            * r.render(vt, bump=bump - 1e-1 * direction, light_intensity=[inten], seed=5)[0][
                "shaded"
            ]
        ).sum()
    fd = float(lp - lm) / 0.2
    ad = float((bump.grad * direction).sum())
    assert abs(ad - fd) <= 0.1 * abs(fd) + 1e-6 and abs(fd) > 1e-4, (ad, fd)


_RECOMPILE_SCRIPT = """
import json, sys
import numpy as np, torch, trimesh
from drlab.framework.render import backend
backend.init()
import drjit as dr
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mesh_renderer import MeshRenderer
from drlab.framework.render.settings import RenderSettings

m = trimesh.creation.icosphere(3, radius=0.5)
v = np.asarray(m.vertices, np.float32)
f = np.asarray(m.faces)
labels = (v[:, 0] > 0).astype(np.int64)
rng = np.random.default_rng(0)

def rig():  # every step a freshly jittered rig, as LeGO's
    out = []
    for name, pos, fov, res in (("a", (0.1, 0.2, 2.5), 40.0, 16), ("b", (2.2, 0.3, 1.0), 35.0, 24)):
        p = np.asarray(pos) + rng.uniform(-0.2, 0.2, 3)
        out.append(Camera(name, look_at(p, rng.uniform(-0.05, 0.05, 3)), fov, res, 16))
    return out

renderers = [
    MeshRenderer(f, len(v), rig(), ["normals", "depth", "segments", "mask", "shaded"],
                 labels=labels, label_names=["l", "r"], settings=RenderSettings(spp=2)),
    MeshRenderer(f, len(v), rig(), ["mask"],
                 settings=RenderSettings(spp=2, boundary="projective")),
    MeshRenderer(f, len(v), rig(), ["segments"], labels=labels, label_names=["l", "r"],
                 settings=RenderSettings(spp=2, boundary="projective")),
]
base = torch.tensor(v)

def step(i):
    for r in renderers:
        x = (base * (1 + 0.01 * i)).requires_grad_(True)
        out = r.render(x, seed=i, cameras=rig())
        sum((o[p] * torch.rand_like(o[p])).mean() for o in out for p in o).backward()
        assert x.grad is not None and bool(x.grad.abs().sum() > 0)

dr.set_flag(dr.JitFlag.KernelHistory, True)
counts = []
for i in range(5):
    dr.kernel_history_clear()
    step(i)
    hist = dr.kernel_history()
    # compiled = not found in this process's kernel cache: a disk-cache hit counts too
    jit = [h for h in hist if h["type"] == dr.KernelType.JIT]
    counts.append([len(jit), sum(not h["cache_hit"] for h in jit),
                   sum(bool(h.get("cache_disk")) for h in jit)])
print(json.dumps(counts))
"""


def test_no_recompilation_after_first_iteration(tmp_path):
    """With an EMPTY kernel cache (a fresh DRJIT_CACHE_DIR in a fresh process, so disk-cache
    hits cannot hide compilations), cameras jittered at every step, new seeds and new
    vertices: kernels are compiled in the first steps only, for every pass and both boundary
    estimators."""
    env = {**os.environ, "DRJIT_CACHE_DIR": str(tmp_path / "drjit"), "DRLAB_THREADS": "2"}
    env["OMP_WAIT_POLICY"] = "PASSIVE"  # the script imports torch before drlab
    out = subprocess.run(
        [sys.executable, "-c", _RECOMPILE_SCRIPT],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    launched, compiled, disk = zip(*counts)
    assert compiled[0] > 0 and sum(disk) == 0, counts  # the cache really was empty
    assert all(n > 0 for n in launched), counts
    assert compiled[2:] == (0, 0, 0), f"kernels compiled per step (launched, compiled): {counts}"


_MEMORY_SCRIPT = """
import json
import numpy as np, torch, trimesh
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mesh_renderer import MeshRenderer
from drlab.framework.render.settings import RenderSettings

def rss_mb():  # CURRENT resident set (not the peak)
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith("VmRSS:")) / 1024

m = trimesh.creation.icosphere(2, radius=0.5)
v = torch.tensor(np.asarray(m.vertices, np.float32))
cams = [Camera("a", look_at((0.1, 0.2, 2.5), (0, 0, 0)), 40.0, 16, 16),
        Camera("b", look_at((2.2, 0.3, 1.0), (0, 0, 0)), 35.0, 24, 16)]
r = MeshRenderer(np.asarray(m.faces), len(v), cams, ["normals", "mask"],
                 settings=RenderSettings(spp=1))
opt_v = v.clone().requires_grad_(True)
opt = torch.optim.Adam([opt_v], lr=1e-4)
rng = np.random.default_rng(0)
marks = {}
for i in range(260):
    if i in (60, 259):
        marks[i] = rss_mb()
    opt.zero_grad()
    jit = [c.with_to_world(look_at(c.origin + rng.uniform(-0.1, 0.1, 3), (0, 0, 0))) for c in cams]
    out = r.render(opt_v, seed=i, cameras=jit)
    loss = sum(o["mask"].mean() + o["normals"].abs().mean() for o in out)
    loss.backward()
    opt.step()
print(json.dumps(marks))
"""


def test_memory_stays_bounded_over_many_steps():
    """Current RSS of a FRESH process (earlier tests cannot hide a leak behind the peak) grows
    by < 25 MB over 200 steps with moving cameras, after 60 warm-up steps."""
    out = subprocess.run(
        [sys.executable, "-c", _MEMORY_SCRIPT],
        capture_output=True,
        text=True,
        env={**os.environ, "DRLAB_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    marks = json.loads(out.stdout.strip().splitlines()[-1])
    growth = marks["259"] - marks["60"]
    assert growth < 25, f"RSS grew by {growth:.1f} MB over 200 steps ({marks})"


_KEPT_UNTIL_EXIT_SCRIPT = """
import drlab
import numpy as np, torch, trimesh
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mesh_renderer import MeshRenderer
from drlab.framework.render.settings import RenderSettings

m = trimesh.creation.icosphere(2, radius=0.5)
v = torch.tensor(np.asarray(m.vertices, np.float32)).requires_grad_(True)
cams = [Camera("a", look_at((0.1, 0.2, 2.5), (0, 0, 0)), 40.0, 16, 16)]
r = MeshRenderer(np.asarray(m.faces), len(v), cams, ["normals", "mask"],
                 settings=RenderSettings(spp=1))
out = r.render(v, seed=0)  # kept, with its autograd graph, until the interpreter exits
kept = r.render(v, seed=1)
kept[0]["normals"].sum().backward(retain_graph=True)
print("rendered")
"""


_MANY_TRAVERSALS_SCRIPT = """
import drlab
import json, torch
from drlab.framework.faces.builtin import builtin_face
from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

fm = builtin_face()
cfg = HierarchicalFaceConfig(32, 32, 32)
scene = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, cfg)
g = torch.Generator().manual_seed(0)
v = [(fm.template * s).requires_grad_(True) for s in (1.0, 0.98)]
cams = scene.jittered(0)

def draw(x):
    meshes = [(fm.template * 1.01, "f"), (x[0], "a"), (x[1], "b")]
    return scene.render_many(meshes, seed=1, cameras=cams)

outs = draw(v)
ws = [[[torch.randn(o["normals"].shape, generator=g) for o in r] for r in outs[1:]]
      for _ in range(5)]

def loss(outs, w):
    return sum((c * o["normals"]).sum() for r, wr in zip(outs[1:], w) for o, c in zip(r, wr))

got = [torch.autograd.grad(loss(outs, w), v, retain_graph=True) for w in ws]
sum(loss(outs, w) for w in ws).backward()
errs = []
for w, gr in zip(ws, got):
    x = [t.detach().clone().requires_grad_(True) for t in v]
    ref = torch.autograd.grad(loss(draw(x), w), x)
    errs.append(max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(gr, ref)))
print(json.dumps(errs))
"""


def _fresh_process(script: str) -> subprocess.CompletedProcess:
    """`script` run by a fresh Python (a crash there fails the test instead of pytest)."""
    env = {**os.environ, "DRLAB_THREADS": "2"}
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300
    )


def test_five_gradients_through_one_face_render_then_its_backward():
    """Five per-term gradients with retain_graph through one `render_many` of two
    differentiable meshes, then the total's backward (a fresh process: the 4th traversal of a
    retained Dr.Jit graph with the shading kernel's packet gathers was a segmentation fault):
    the process exits cleanly and each gradient equals a fresh render's."""
    out = _fresh_process(_MANY_TRAVERSALS_SCRIPT)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    errs = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(errs) == 5 and max(errs) < 1e-5, errs


def test_renders_kept_until_the_interpreter_exits_do_not_crash_it():
    """Renders whose autograd graphs live until the interpreter exits (module-level variables of
    a script) let the process exit with status 0 (a shading kernel with packet gathers made
    this a segmentation fault: the AD graph was freed after Dr.Jit had shut down)."""
    out = _fresh_process(_KEPT_UNTIL_EXIT_SCRIPT)
    assert out.returncode == 0 and "rendered" in out.stdout, (out.returncode, out.stderr[-2000:])


@pytest.mark.parametrize("pname", ["normals", "shaded"])
def test_every_backward_through_a_render_gets_its_own_gradient(pname):
    """A render differentiated several times (per-term gradients with retain_graph, then the
    total, as LeGO's gradient diagnostics do) gives each loss its own gradient, equal to a
    fresh render's. Through dr.wrap every later backward returned the first one's gradient."""
    v, f = sphere(2)
    light = PointLight((1.0, 2.0, 3.0), (12.0, 12.0, 12.0))
    params = {"lights": [light]} if pname == "shaded" else {}
    r = MeshRenderer(f, len(v), cams(), [pname], settings=RenderSettings(spp=4), **params)
    gen = torch.Generator().manual_seed(0)
    out0 = r.render(torch.as_tensor(v), seed=3)
    ws = [[torch.randn(o[pname].shape, generator=gen) for o in out0] for _ in range(2)]

    def loss(out, w):
        return sum((wi * o[pname]).sum() for wi, o in zip(w, out))

    def fresh(w):
        V = torch.as_tensor(v).clone().requires_grad_(True)
        (g,) = torch.autograd.grad(loss(r.render(V, seed=3), w), V)
        return g

    refs = [fresh(w) for w in ws]
    V = torch.as_tensor(v).clone().requires_grad_(True)
    out = r.render(V, seed=3)
    parts = [loss(out, w) for w in ws]
    got = [torch.autograd.grad(p, V, retain_graph=True)[0] for p in parts]
    sum(parts).backward()
    scale = float(max(g.abs().max() for g in refs))
    assert float((refs[0] - refs[1]).abs().max()) > 0.1 * scale  # two different gradients
    for g, ref in zip(got, refs):
        assert torch.allclose(g, ref, atol=1e-4 * scale), float((g - ref).abs().max())
    assert torch.allclose(V.grad, refs[0] + refs[1], atol=1e-4 * scale)


def test_shaded_renders_before_one_backward_keep_their_own_scene():
    """Two `shaded` renders (other vertices, other cameras) before the first one's backward:
    its gradient is the one it gets alone. Mitsuba's backward re-renders the scene as it is
    when the backward runs, so the first render was differentiated with the second's vertices
    and cameras, into the second's inputs (the first's gradient: zero)."""
    v, f = sphere(2)
    light = PointLight((1.0, 2.0, 3.0), (12.0, 12.0, 12.0))
    r = MeshRenderer(f, len(v), cams(), ["shaded"], settings=RenderSettings(spp=4), lights=[light])
    gen = torch.Generator().manual_seed(1)
    w = [torch.randn(o["shaded"].shape, generator=gen) for o in r.render(torch.as_tensor(v))]

    def loss(out):
        return sum((wi * o["shaded"]).sum() for wi, o in zip(w, out))

    A = torch.as_tensor(v).clone().requires_grad_(True)
    (alone,) = torch.autograd.grad(loss(r.render(A, seed=3)), A)
    out_a = r.render(A, seed=3)
    B = (torch.as_tensor(v) * 1.2).requires_grad_(True)
    moved = [Camera(c.name, look_at(c.to_world[:3, 3] + 0.3, (0, 0, 0)), c.fov_deg, c.width,
                    c.height) for c in cams()]  # fmt: skip
    out_b = r.render(B, seed=4, cameras=moved)
    (first,) = torch.autograd.grad(loss(out_a), A)
    scale = float(alone.abs().max())
    assert scale > 0 and torch.allclose(first, alone, atol=1e-4 * scale), float(
        (first - alone).abs().max()
    )
    assert float(loss(out_b).detach()) != float(loss(out_a).detach())  # another scene indeed


def test_bridge_backward_is_exact_and_repeatable():
    """`torch_bridge.bridge` on a closed-form Dr.Jit function: each backward gives w * 2x for
    its own upstream gradient w (not the first call's, not their sum); int32 inputs pass
    through undifferentiated."""
    import drjit as dr

    from drlab.framework.render.backend import init
    from drlab.framework.render.torch_bridge import bridge

    init()

    @bridge
    def f(x, idx, scale=1.0):
        xi = dr.gather(type(x.array), x.array, idx.array)
        return type(x)(xi * xi * scale)

    x = torch.tensor([1.0, -2.0, 3.0], requires_grad=True)
    idx = torch.tensor([2, 0, 1], dtype=torch.int32)
    y = f(x, idx, scale=2.0)
    assert torch.allclose(y, 2.0 * x.detach()[[2, 0, 1]] ** 2)
    for w in (torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 5.0, -1.0])):
        (g,) = torch.autograd.grad(y, x, w, retain_graph=True)
        want = torch.zeros(3)
        want[[2, 0, 1]] = w * 4.0 * x.detach()[[2, 0, 1]]
        assert torch.allclose(g, want), (g, want)


def test_scene_slots_give_the_same_images_and_build_a_fixed_mesh_once():
    """`HierarchicalFaceScene.render(..., slot=S)`: a mesh in a slot of its own renders the
    same images (and gradients) as through the shared renderer, and its BVH is built once
    while other meshes alternate through slot 0 (counted on the renderers' scene updates)."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face()
    scene = HierarchicalFaceScene(
        fm.faces, fm.n_vertices, fm.pivots, HierarchicalFaceConfig(16, 16, 16)
    )
    g = torch.Generator().manual_seed(0)
    fixed = fm.vertices(0.8 * torch.randn(fm.n_shape, generator=g))
    builds = {}

    def counting(slot):
        caster = scene._renderer(slot)._caster
        update = caster._params.update

        def counted(*a, **k):
            builds[slot] = builds.get(slot, 0) + 1
            return update(*a, **k)

        caster._params.update = counted

    counting(0)
    counting("fixed")
    for step in range(3):
        cams = scene.jittered(step)
        other = fm.vertices(0.8 * torch.randn(fm.n_shape, generator=g)).requires_grad_(True)
        x = fixed.clone().requires_grad_(True)
        shared = scene.render(x, seed=step, cameras=cams)
        scene.render(other, seed=step, cameras=cams)  # slot 0 now holds another mesh
        own = scene.render(fixed, seed=step, cameras=cams, slot="fixed")
        assert all(torch.equal(a[p], b[p]) for a, b in zip(shared, own) for p in a)
        w = [torch.rand(a["mask"].shape, generator=g) for a in shared]
        (g_shared,) = torch.autograd.grad(sum((a["mask"] * c).sum() for a, c in zip(shared, w)), x)
        y = fixed.clone().requires_grad_(True)
        own = scene.render(y, seed=step, cameras=cams, slot="fixed")
        (g_own,) = torch.autograd.grad(sum((a["mask"] * c).sum() for a, c in zip(own, w)), y)
        assert torch.equal(g_shared, g_own) and float(g_own.abs().sum()) > 0
    assert builds["fixed"] == 1, builds
    assert builds[0] >= 6, builds  # two meshes alternating: rebuilt at (nearly) every call


def _face_gradient_bits(settings: RenderSettings, reps: int = 4) -> list:
    """Digests of the vertex gradient of one weighted normals + depth + mask loss of the
    built-in face through the 10-view hierarchical rig (48 px), `reps` backwards in a row with
    torch on 2 threads and Dr.Jit on its default pool."""
    import hashlib

    from drlab import HierarchicalRigConfig, builtin_face, hierarchical_rig

    face = builtin_face()
    rig = hierarchical_rig(face.pivots, HierarchicalRigConfig(48, 48, 48))
    r = MeshRenderer(
        face.faces, face.n_vertices, rig, ["normals", "depth", "mask"], settings=settings
    )
    V0 = face.vertices(torch.randn(face.n_shape, generator=torch.Generator().manual_seed(1)))
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    out = []
    try:
        for _ in range(reps):
            V = V0.detach().clone().requires_grad_(True)
            views = r.render(V, seed=7)
            loss = 0.0
            for k, v in enumerate(views):
                for p in ("normals", "depth", "mask"):
                    w = torch.linspace(-1.0, 1.0 + k, v[p].numel()).reshape(v[p].shape)
                    loss = loss + (w * v[p]).sum()
            loss.backward()
            out.append(hashlib.sha1(V.grad.numpy().tobytes()).hexdigest())
    finally:
        torch.set_num_threads(old)
    return out


def test_face_gradients_have_the_same_bits_in_every_backward():
    """The same render and loss give bit-identical vertex gradients every time. Two things
    had broken that (measured: four backwards, four different last bits): the normals kernel's
    Dr.Jit backward scatter-adding the samples' gradients into the vertices on several threads
    (`RenderSettings.ordered_backward` runs it on one), and torch's CPU scatter of an indexing
    gather's backward (`verts[faces]` in the vertex normals) with atomic adds on its threads
    (`numerics.pin_torch`: torch's deterministic algorithms)."""
    from drlab.framework.render.backend import init

    init()
    assert torch.are_deterministic_algorithms_enabled()
    bits = _face_gradient_bits(RenderSettings(spp=4))
    assert len(set(bits)) == 1, bits


def test_vertex_normals_backward_is_deterministic_on_two_torch_threads():
    """torch alone: the backward of `vertex_normals` (an indexing gather, whose adjoint
    scatter-adds into the vertices) gives the same bits every time on 2 threads once drlab
    has started (its deterministic mode; with torch's default, 3 patterns in 4 calls)."""
    import hashlib

    from drlab import builtin_face
    from drlab.framework.geometry.normals import vertex_normals
    from drlab.framework.render.backend import init

    init()
    face = builtin_face()
    faces = torch.as_tensor(face.faces).long()
    g = torch.randn(face.n_vertices, 3, generator=torch.Generator().manual_seed(0))
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    bits = set()
    try:
        for _ in range(6):
            V = face.vertices(torch.zeros(face.n_shape)).detach().requires_grad_(True)
            vertex_normals(V, faces).backward(g)
            bits.add(hashlib.sha1(V.grad.numpy().tobytes()).hexdigest())
    finally:
        torch.set_num_threads(old)
    assert len(bits) == 1, bits


def test_render_many_equals_separate_renders_bit_for_bit():
    """`HierarchicalFaceScene.render_many`: meshes through one jittered rig with their rays cast
    once (`raycast.hit_search_many`) give the images and gradients of separate `render` calls,
    bit for bit, for meshes with and without gradients; two meshes in one slot, or casters
    that do not share their cameras, are refused."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.render.raycast import hit_search_many
    from drlab.scenes.hierarchical_face import HierarchicalFaceConfig, HierarchicalFaceScene

    fm = builtin_face()
    cfg = HierarchicalFaceConfig(16, 16, 24)
    batched = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, cfg)
    single = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, cfg)
    g = torch.Generator().manual_seed(1)
    fixed = fm.vertices(0.8 * torch.randn(fm.n_shape, generator=g))
    for step in range(2):
        cams = batched.jittered(step)
        moving = [fm.vertices(0.8 * torch.randn(fm.n_shape, generator=g)) for _ in range(2)]
        xa = [m.clone().requires_grad_(True) for m in moving]
        xb = [m.clone().requires_grad_(True) for m in moving]
        got = batched.render_many(
            [(fixed, "fixed"), (xa[0], "a"), (xa[1], "b")], seed=step, cameras=cams
        )
        ref = [
            single.render(v, seed=step, cameras=cams, slot=s)
            for v, s in ((fixed, "fixed"), (xb[0], "a"), (xb[1], "b"))
        ]
        for a, b in zip(got, ref):
            assert all(torch.equal(x[p], y[p]) for x, y in zip(a, b) for p in x)
        w = [[torch.rand(v["mask"].shape, generator=g) for v in ref[0]] for _ in range(2)]

        def loss(rs):
            return sum(
                ((v["mask"] * c).sum() + (v["normals"] * c).sum())
                for r, ws in zip(rs[1:], w)
                for v, c in zip(r, ws)
            )

        ga = torch.autograd.grad(loss(got), xa)
        gb = torch.autograd.grad(loss(ref), xb)
        assert all(torch.equal(a, b) and float(a.abs().sum()) > 0 for a, b in zip(ga, gb))
    with pytest.raises(ValueError, match="slot of its own"):
        batched.render_many([(fixed, "a"), (fixed, "a")], seed=0)
    other = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots, cfg)
    casters = [batched._renderer("a")._caster, other._renderer(0)._caster]
    with pytest.raises(ValueError, match="do not share"):
        hit_search_many(casters, [fixed, fixed], 0)


@pytest.mark.parametrize("spp", [1, 4])
def test_shading_forward_visits_every_sample_once(spp):
    """The normals-and-depth forward (`BatchedRayCast.cast`) runs the per-sample work (the
    gathers, the re-intersection, the interpolated normal) in ONE kernel over the samples: a
    block sum reads an evaluated input, and a concatenation evaluates its parts one after the
    other, so unguarded code repeats that work once per block-summed value (four kernels of
    the whole sample count at spp 4) or once more for the depth. Its output matches a numpy
    re-computation from the same hits."""
    import drjit as dr

    from drlab.framework.geometry.normals import vertex_normals
    from drlab.framework.render.raycast import BatchedRayCast

    v, f = two_spheres()
    caster = BatchedRayCast(f, len(v), cams(), spp)
    verts = torch.tensor(v)
    with torch.no_grad():
        o, d, prim = caster.hit_search(verts, 3)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            dr.kernel_history_clear()
            _, normals, depth = caster.cast(verts, 3, (o, d, prim))
            hist = dr.kernel_history()
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
    R = prim.numel()
    # the per-sample work alone is > 100 operations (27 gathers, the intersection, the
    # normal); what follows the block sums (the pixel normal's rescale, the copy into one
    # output) is a few
    heavy = [
        h
        for h in hist
        if h["type"] == dr.KernelType.JIT and h["size"] == R and h["operation_count"] > 50
    ]
    assert len(heavy) == 1, [(h["size"], h["operation_count"]) for h in hist]
    # the same shading in float64 numpy: barycentrics of each sample's hit triangle
    vn = vertex_normals(verts, torch.as_tensor(f)).double().numpy()
    hit = prim.numpy() >= 0
    tri = f[np.where(hit, prim.numpy(), 0)]
    p0, p1, p2 = (v[tri[:, k]].astype(np.float64) for k in range(3))
    od, dd = o.double().numpy(), d.double().numpy()
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(dd, e2)
    inv = 1.0 / np.einsum("ij,ij->i", e1, pv)
    tv = od - p0
    qv = np.cross(tv, e1)
    bu, bv = np.einsum("ij,ij->i", tv, pv) * inv, np.einsum("ij,ij->i", dd, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    n = (1 - bu - bv)[:, None] * vn[tri[:, 0]] + bu[:, None] * vn[tri[:, 1]]
    n = n + bv[:, None] * vn[tri[:, 2]]
    n = np.where(hit[:, None], n / np.linalg.norm(n, axis=1, keepdims=True), 0.0)
    nsum = n.reshape(-1, spp, 3).sum(1)
    norm = np.linalg.norm(nsum, axis=1, keepdims=True)
    want_n = np.where(norm > 0, nsum / np.maximum(norm, 1e-12), 0.0)
    hits = hit.reshape(-1, spp).sum(1)
    want_d = np.where(
        hits > 0, np.where(hit, t, 0.0).reshape(-1, spp).sum(1) / np.maximum(hits, 1), 0.0
    )
    assert hits.sum() > 100
    np.testing.assert_allclose(normals.numpy(), want_n, atol=2e-5)
    np.testing.assert_allclose(depth.numpy(), want_d, atol=2e-5)


def test_ordered_forward_runs_the_film_render_on_one_thread():
    """`bridge(..., ordered_forward=True)` (the shaded pass, DiffScene: Mitsuba's film sums a
    pixel's samples by scatter-add, and 1 `drlab render --passes shaded` in ~5 had other last
    bits) traces and evaluates the function on one Dr.Jit thread, and restores the count."""
    import drjit as dr
    import mitsuba as mi

    from drlab.framework.render.backend import init
    from drlab.framework.render.torch_bridge import bridge

    init()  # the variant
    seen = []

    def fn(x):
        seen.append(dr.thread_count())
        return mi.TensorXf(x.array * 2.0)

    before = dr.thread_count()
    x = torch.ones(8)
    for ordered, want in ((False, before), (True, 1)):
        y = bridge(fn, ordered=True, ordered_forward=ordered)(x)
        assert seen[-1] == want and torch.equal(y, 2 * x)
        assert dr.thread_count() == before


def test_lights_follow_cameras_light_each_view_as_its_own_world_light_does():
    """`lights_follow_cameras`: a camera on +z sees the lights where they are given, and each
    view (image AND vertex gradient) is that of a renderer whose lights stand, for every view,
    where `turned_light_positions` puts them for that view's camera. The backward of every view
    re-renders under its own lights: were the last view's lights left in place for all of
    them, view 0's gradient would be taken under view 1's light."""
    from drlab.framework.render.settings import turned_light_positions

    front = Camera("f", look_at((0, 0, 2.5), (0, 0, 0)), 40.0, RES, RES)
    light = PointLight((1.0, 1.5, 3.0), (12.0, 12.0, 12.0))
    assert np.allclose(turned_light_positions([light], [front])[0, 0], light.position)
    # a camera behind the object, level with the pivot: the light turns 180 degrees about y
    back = Camera("b", look_at((0, 0, -2.5), (0, 0, 0)), 40.0, RES, RES)
    assert np.allclose(turned_light_positions([light], [back])[0, 0], (-1.0, 1.5, -3.0))

    v, f = sphere(2)
    cs = cams()
    pos = turned_light_positions([light], cs)
    assert not np.allclose(pos[0], pos[1])
    kw = dict(settings=RenderSettings(spp=4))
    follow = MeshRenderer(
        f, len(v), cs, ["shaded"], lights=[light], lights_follow_cameras=True, **kw
    )
    fixed = [
        MeshRenderer(f, len(v), cs, ["shaded"], lights=[PointLight(tuple(p[0]), light.intensity)],
                     **kw)
        for p in pos
    ]  # fmt: skip
    gen = torch.Generator().manual_seed(2)
    w = [torch.randn(RES, RES + 8 * i, 3, generator=gen) for i in range(2)]
    A = torch.as_tensor(v).clone().requires_grad_(True)
    out = follow.render(A, seed=3)
    (g_follow,) = torch.autograd.grad(sum((wi * o["shaded"]).sum() for wi, o in zip(w, out)), A)
    g_fixed = torch.zeros_like(A)
    for i, r in enumerate(fixed):
        B = torch.as_tensor(v).clone().requires_grad_(True)
        img = r.render(B, seed=3)[i]["shaded"]
        assert torch.equal(img, out[i]["shaded"].detach()), i  # the same view seed, same light
        (g,) = torch.autograd.grad((w[i] * img).sum(), B)
        g_fixed += g
    scale = float(g_fixed.abs().max())
    assert scale > 0
    assert torch.allclose(g_follow, g_fixed, atol=1e-4 * scale), float(
        (g_follow - g_fixed).abs().max() / scale
    )


@pytest.mark.parametrize("pname", ["shaded"])
def test_a_vertex_changed_in_place_before_the_backward_is_refused(pname):
    """The shaded pass's Dr.Jit inputs share the vertex tensor's memory: changed in place
    between the render and its backward (an optimiser step between two backwards of one
    render), the backward had read the new values into the old graph (off by 1e6 on a
    gradient of 3), silently. torch's version check refuses it now, as for the mask."""
    v, f = sphere(2)
    lights = [PointLight((0.5, 1.0, 2.0), (8.0, 8.0, 8.0))]
    r = MeshRenderer(
        f, len(v), cams(16)[:1], [pname], lights=lights, settings=RenderSettings(spp=2)
    )
    vt = torch.tensor(v, requires_grad=True)
    loss = r.render(vt, seed=3)[0][pname].sum()
    torch.autograd.grad(loss, vt, retain_graph=True)  # the untouched backward runs
    with torch.no_grad():
        vt.add_(0.01)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        torch.autograd.grad(loss, vt)


@pytest.mark.parametrize("pname", ["depth", "normals", "shaded", "mask"])
def test_a_second_derivative_is_refused_not_zero(pname):
    """The passes' gradients come from Dr.Jit, without a torch graph: a create_graph=True
    backward had returned a first gradient that torch then differentiated as a constant
    (d^T H d = 0.0 against 834.7 by finite differences, for depth). It is refused now."""
    v, f = sphere(2)
    lights = [PointLight((0.5, 1.0, 2.0), (8.0, 8.0, 8.0))]
    r = MeshRenderer(
        f, len(v), cams(16)[:1], [pname], lights=lights, settings=RenderSettings(spp=2)
    )
    vt = torch.tensor(v, requires_grad=True)
    loss = (r.render(vt, seed=3)[0][pname] ** 2).sum()
    with pytest.raises(RuntimeError, match="no second derivatives"):
        (g,) = torch.autograd.grad(loss, vt, create_graph=True)
        torch.autograd.grad(g.sum(), vt)
