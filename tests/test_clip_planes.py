"""Silhouette gradients (edge sampling, the default boundary) of meshes that reach the clip
planes or behind the camera: against central finite differences of the rendered mask."""

import numpy as np
import pytest
import torch

from drlab import Camera, MeshRenderer, RenderSettings
from drlab.framework.render.cameras import look_at


def _grid(xs, zs, y):
    X, Z = np.meshgrid(xs, zs)
    V = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], 1)
    n, m = len(xs), len(zs)
    F = []
    for i in range(m - 1):
        for j in range(n - 1):
            a = i * n + j
            F += [[a, a + n + 1, a + 1], [a, a + n, a + n + 1]]
    return V, np.array(F)


def _loss(renderer, v, weights, seed):
    return (renderer.render(v.float(), seed=seed)[0]["mask"].double() * weights).sum()


def test_triangles_reaching_behind_the_camera_get_their_silhouette_gradient():
    """A floor of two big triangles runs from in front of the camera to behind it. The sampler
    had decided which side of a projected edge a face lies on by projecting the face's third
    vertex, which behind the camera projects mirrored: the floor's far edge got a gradient of
    the wrong sign (AD/FD -0.48), its side edges none."""
    V, F = _grid(np.array([-2.0, 2.0]), np.array([-3.0, 6.0]), -0.5)
    v0 = torch.tensor(V)
    cam = Camera("c", look_at((0, 0, 2.5), (0, -0.3, 0), (0, 1, 0)), 60.0, 24, 24)
    w = torch.rand(24, 24, 1, generator=torch.Generator().manual_seed(2)).double()
    d = torch.zeros_like(v0)
    d[:, 1] = 1.0  # the floor moves up

    ad_r = MeshRenderer(F, len(V), [cam], ["mask"], settings=RenderSettings(spp=16))
    fd_r = MeshRenderer(F, len(V), [cam], ["mask"], settings=RenderSettings(spp=256))
    ad = []
    for s in range(4):
        v = v0.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(_loss(ad_r, v, w, s), v)
        ad.append(float((g.double() * d).sum()))
    eps = 0.01
    with torch.no_grad():
        fd = [
            float(_loss(fd_r, v0 + eps * d, w, 100 + s) - _loss(fd_r, v0 - eps * d, w, 100 + s))
            / (2 * eps)
            for s in range(2)
        ]
    ratio = np.mean(ad) / np.mean(fd)
    assert abs(np.mean(fd)) > 10  # the far edge crosses the image
    assert 0.85 < ratio < 1.15, (ad, fd)


def test_edges_beyond_the_far_plane_have_no_gradient():
    """A quad wholly beyond the far clip plane renders nothing and had still sent its
    silhouette gradient to its vertices."""
    near_q, _ = _grid(np.array([-0.3, 0.3]), np.array([-0.3, 0.3]), 0.0)
    near_q = near_q[:, [0, 2, 1]]  # a quad facing the camera at z = 0
    far_q = near_q + np.array([0.0, 0.0, -5.0])  # at depth 7.5: beyond far_clip 5
    V = np.concatenate([near_q, far_q])
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 5, 7], [4, 7, 6]])
    cam = Camera("c", look_at((0, 0, 2.5), (0, 0, 0), (0, 1, 0)), 45.0, 16, 16, far_clip=5.0)
    r = MeshRenderer(F, len(V), [cam], ["mask"], settings=RenderSettings(spp=4))
    v = torch.tensor(V, dtype=torch.float32, requires_grad=True)
    w = torch.rand(16, 16, 1, generator=torch.Generator().manual_seed(0))
    (g,) = torch.autograd.grad((r.render(v, seed=0)[0]["mask"] * w).sum(), v)
    assert g[:4].abs().sum() > 0  # the visible quad's outline
    assert torch.equal(g[4:], torch.zeros_like(g[4:]))


def _tilted_plane(size, n, near=None, far=None):
    """A plane tilted by 50 degrees about x, n x n quads of `size`, and a 24 px camera 2.5 in
    front of its centre: the near plane (2.0) cuts its top part off inside the image, or the
    far one (2.6) its bottom part."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    V, F = _grid(xs, xs, 0.0)
    V = V[:, [0, 2, 1]]
    th = np.radians(50)
    rot = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    clips = {k: v for k, v in (("near_clip", near), ("far_clip", far)) if v is not None}
    cam = Camera("c", look_at((0, 0, 2.5), (0, 0, 0), (0, 1, 0)), 45.0, 24, 24, **clips)
    return torch.tensor(V @ rot.T), F, cam


@pytest.mark.parametrize(
    "size,clip",
    [(30.0, {"near": 2.0}), (3.0, {"near": 2.0}), (3.0, {"far": 2.6})],
    ids=["near_cut_only", "near_cut_and_outline", "far_cut_and_outline"],
)
def test_the_outline_a_clip_plane_cuts_has_its_gradient(size, clip):
    """Where a clip plane cuts the mesh inside the image, the coverage's outline is no mesh
    edge; its motion had no term (AD/FD -0.24 for the near plane, 0.0 with the far plane and
    nothing else moving). Against central differences of the coverage (uniform weights: a
    cut that moves 16 px per unit would carry a finite step across pixels of other weight)."""
    v0, F, cam = _tilted_plane(size, 4, **clip)
    d_z, d_y = torch.zeros_like(v0), torch.zeros_like(v0)
    d_z[:, 2], d_y[:, 1] = 1.0, 1.0
    w = torch.ones(24, 24, 1, dtype=torch.float64)
    ad_r = MeshRenderer(F, len(v0), [cam], ["mask"], settings=RenderSettings(spp=4))
    fd_r = MeshRenderer(F, len(v0), [cam], ["mask"], settings=RenderSettings(spp=1024))
    v = v0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(sum(_loss(ad_r, v, w, s) for s in range(4)), v)
    eps = 0.01
    for d in (d_z, d_y):
        ad = float((g.double() * d).sum()) / 4
        with torch.no_grad():
            fd = sum(
                float(_loss(fd_r, v0 + eps * d, w, s) - _loss(fd_r, v0 - eps * d, w, s))
                for s in range(2)
            ) / (4 * eps)
        assert abs(fd) > 20, fd  # the cut moves
        assert abs(ad / fd - 1) < 0.05, (ad, fd)


def _uv_sphere(nu=48, nv=24):
    th = np.pi * np.arange(1, nv) / nv
    ph = 2 * np.pi * np.arange(nu) / nu
    ring = np.stack(
        [
            np.outer(np.sin(th), np.cos(ph)),
            np.outer(np.sin(th), np.sin(ph)),
            np.outer(np.cos(th), 0 * ph + 1),
        ],
        -1,
    ).reshape(-1, 3)
    V = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    F = [[0, 1 + j, 1 + (j + 1) % nu] for j in range(nu)]
    for i in range(nv - 2):
        for j in range(nu):
            a, b = 1 + i * nu + j, 1 + i * nu + (j + 1) % nu
            F += [[a, a + nu, b + nu], [a, b + nu, b]]
    last, base = len(V) - 1, 1 + (nv - 2) * nu
    F += [[last, base + (j + 1) % nu, base + j] for j in range(nu)]
    return V, np.array(F)


@pytest.mark.parametrize("clip", [{"near_clip": 1.46}, {"far_clip": 1.8}], ids=["near", "far"])
def test_a_cut_near_the_contour_or_behind_the_surface_is_not_counted_twice(clip):
    """A unit sphere 2 in front of the camera: its contour lies at depth 1.5. A near cut just
    before it runs within a fraction of a pixel of the silhouette, and reading its clipped side
    1e-2 px away had counted the silhouette's jump again (AD/FD 1.17-1.43); a far cut at 1.8
    lies on the hidden back, and a hidden cut had been given a jump against nothing. And the
    cut's rays are the render's cameras', not those of a later render (its term had been 0)."""
    V, F = _uv_sphere()
    v0 = torch.tensor(V[:, [0, 2, 1]] + np.array([0.0, 0.0, -2.0]))
    cam = Camera("c", look_at((0, 0, 0), (0, 0, -1), (0, 1, 0)), 60.0, 32, 32, **clip)
    other = Camera("o", look_at((0.3, 0, 0), (0, 0, -1), (0, 1, 0)), 60.0, 32, 32, **clip)
    w = torch.ones(32, 32, 1, dtype=torch.float64)
    d = torch.zeros_like(v0)
    d[:, 2] = 1.0
    ad_r = MeshRenderer(F, len(v0), [cam], ["mask"], settings=RenderSettings(spp=4))
    fd_r = MeshRenderer(F, len(v0), [cam], ["mask"], settings=RenderSettings(spp=1024))
    ad = 0.0
    for s in range(4):
        v = v0.clone().requires_grad_(True)
        loss = (ad_r.render(v.float(), seed=s, cameras=[cam])[0]["mask"].double() * w).sum()
        with torch.no_grad():
            ad_r.render(v0.float(), seed=9, cameras=[other])  # another rig in between
        (g,) = torch.autograd.grad(loss, v)
        ad += float((g.double() * d).sum()) / 4
    eps = 0.002
    with torch.no_grad():
        fd = sum(
            float(_loss(fd_r, v0 + eps * d, w, s) - _loss(fd_r, v0 - eps * d, w, s))
            for s in range(2)
        ) / (4 * eps)
    assert abs(ad / fd - 1) < 0.05, (ad, fd)


def test_label_borders_seen_from_inside_a_closed_mesh():
    """A camera inside an outward-wound closed mesh sees only faces turned away from it; label
    borders counted only where one of their faces faced the camera, so none was sampled
    (segments gradient 0.000 against FD 532)."""
    V, F = _uv_sphere(32, 16)
    V, F = V[:, [0, 2, 1]], F[:, ::-1].copy()  # the axes swapped: faces wound outward again
    labels = (V[:, 0] > 0.01).astype(int)
    v0 = torch.tensor(V)
    cam = Camera("c", look_at((0, 0, 0), (0, 0, -1), (0, 1, 0)), 60.0, 24, 24, near_clip=0.01)
    w = torch.zeros(24, 24, 2, dtype=torch.float64)
    w[..., 0] = 1.0
    d = torch.zeros_like(v0)
    d[:, 0] = 1.0

    def make(spp):
        return MeshRenderer(
            F, len(V), [cam], ["segments"], labels=labels, label_names=["a", "b"],
            settings=RenderSettings(spp=spp),
        )  # fmt: skip

    def loss(r, v, s):
        return (r.render(v.float(), seed=s)[0]["segments"].double() * w).sum()

    ad_r, fd_r = make(4), make(1024)
    ad = 0.0
    for s in range(4):
        v = v0.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(loss(ad_r, v, s), v)
        ad += float((g.double() * d).sum()) / 4
    eps = 0.002
    with torch.no_grad():
        fd = sum(
            float(loss(fd_r, v0 + eps * d, s) - loss(fd_r, v0 - eps * d, s)) for s in range(2)
        ) / (4 * eps)
    assert abs(fd) > 100 and abs(ad / fd - 1) < 0.05, (ad, fd)
