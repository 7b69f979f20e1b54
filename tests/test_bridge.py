"""The render bridge: passes against an independent ray caster (trimesh) and gradients against
central finite differences; no kernel recompilation and bounded memory across steps."""

import resource

import numpy as np
import pytest
import torch
import trimesh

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

    theta = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    loss = make_loss(r.render(deform(theta), seed=seed))
    loss.backward()
    ad = theta.grad.numpy().copy()
    eps = eps or 1.0 / res
    fd = []
    with torch.no_grad():
        for k in range(3):
            e = torch.zeros(3, dtype=torch.float64)
            e[k] = eps
            lp = make_loss(r.render(deform(e), seed=seed))
            lm = make_loss(r.render(deform(-e), seed=seed))
            fd.append(float(lp - lm) / (2 * eps))
    return ad, np.array(fd)


def _weights(res, seed, channels=1):
    """Smooth random weight images (bilinear 4x4 noise) for the two views of `cams`: smooth
    weights keep finite differences of Monte Carlo coverage well conditioned."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for w in (res, res + 8):
        lo = torch.rand(1, channels, 4, 4, generator=g) * 2 - 0.7
        out.append(
            torch.nn.functional.interpolate(
                lo, size=(res, w), mode="bilinear", align_corners=False
            )[0].permute(1, 2, 0)
        )
    return out


def test_mask_gradient_matches_finite_differences_at_silhouette():
    """The mask's gradient is entirely the silhouette boundary term (coverage is flat inside)."""
    ads, fds = [], []
    for k in range(4):
        w = _weights(RES, k)
        loss = lambda out: sum((wi * o["mask"]).sum() for wi, o in zip(w, out))
        ad, fd = _directional_check(["mask"], loss, {}, RenderSettings(spp=256, sppp=64), seed=k)
        ads += list(ad)
        fds += list(fd)
    ads, fds = np.array(ads), np.array(fds)
    corr = np.corrcoef(ads, fds)[0, 1]
    assert corr >= 0.95, (corr, ads, fds)
    assert np.abs(ads).max() > 1.0  # a non-trivial gradient


def test_segments_gradient_matches_finite_differences():
    v, _ = two_spheres()
    labels = (v[:, 1] > 0.0).astype(np.int64) + 2 * (v[:, 0] > 0.2)
    ads, fds = [], []
    for k in range(3):
        w = _weights(RES, 10 + k, channels=4)
        loss = lambda out: sum((wi * o["segments"]).sum() for wi, o in zip(w, out))
        ad, fd = _directional_check(
            ["segments"],
            loss,
            {"labels": labels, "label_names": list("abcd")},
            RenderSettings(spp=256, sppp=64),
            seed=k,
        )
        ads += list(ad)
        fds += list(fd)
    corr = np.corrcoef(ads, fds)[0, 1]
    assert corr >= 0.95, (corr, ads, fds)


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
    assert np.allclose(ads, fds, rtol=0.05, atol=0.02 * np.abs(fds).max()), (ads, fds)


def test_shaded_gradients_match_finite_differences():
    w = _interior_weights(RES, 30, 3)
    loss = lambda out: sum((wi * o["shaded"]).sum() for wi, o in zip(w, out))
    params = {"lights": [PointLight((1.0, 2.0, 3.0), (12.0, 12.0, 12.0))]}
    ad, fd = _directional_check(["shaded"], loss, params, RenderSettings(spp=64), eps=2e-3)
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


def test_no_recompilation_after_first_iteration():
    import drjit as dr

    v, f = sphere(3)
    labels = (v[:, 0] > 0).astype(np.int64)
    r = MeshRenderer(
        f,
        len(v),
        cams(16),
        ["normals", "depth", "segments", "mask", "shaded"],
        labels=labels,
        label_names=["l", "r"],
        settings=RenderSettings(spp=2),
    )
    base = torch.tensor(v)

    def step(i):
        x = (base * (1 + 0.01 * i)).requires_grad_(True)
        out = r.render(
            x,
            seed=i,
            cameras=[c.with_to_world(look_at(c.origin + 0.01 * i, (0, 0, 0))) for c in r.cameras],
        )
        sum(o[p].mean() for o in out for p in o).backward()

    step(0)
    step(1)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history_clear() if hasattr(dr, "kernel_history_clear") else dr.kernel_history()
    try:
        for i in range(2, 5):
            step(i)
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    compiled = [
        h for h in hist if h.get("type") == dr.KernelType.JIT and not h.get("cache_hit", True)
    ]
    assert len(hist) > 0 and not compiled, (
        f"{len(compiled)} kernels compiled after warm-up",
        [(h.get("cache_disk"), h["ir"].getvalue()[:300]) for h in compiled[:2]],
    )


def test_memory_stays_bounded_over_many_steps():
    v, f = sphere(2)
    r = MeshRenderer(f, len(v), cams(16), ["normals", "mask"], settings=RenderSettings(spp=1))
    base = torch.tensor(v)
    opt_v = base.clone().requires_grad_(True)
    opt = torch.optim.Adam([opt_v], lr=1e-3)

    def rss_mb():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    for i in range(300):
        if i == 60:
            start = rss_mb()
        opt.zero_grad()
        out = r.render(opt_v, seed=i)
        loss = sum(o["mask"].mean() + o["normals"].abs().mean() for o in out)
        loss.backward()
        opt.step()
    growth = rss_mb() - start
    assert growth < 40, f"max RSS grew by {growth:.1f} MB over 240 steps"
