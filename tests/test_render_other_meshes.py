"""`mask` and `segments` on meshes the renderer was not designed around (not the built-in face):
an open icosphere (a cap removed: mesh boundary edges), two disconnected boxes with one partly
hiding the other (an occluding contour inside the image), a thin torus (silhouettes a few pixels
apart), a sphere cut into flat sliver triangles, the same crinkled (every sliver's apex pushed
into the surface: sub-pixel creases, silhouette edges stacked), a mesh of radius 50 centred at
(100, -20, 5), and a blob seen through a rolled, off-centre, wide-angle camera that crops it at
the image border.

For each: (a) directional derivatives of a weighted mask sum, edge-sampled AD vs central finite
differences (least-squares slope AD/FD within 0.1 of 1, correlation, and every direction within
a fraction of the case's typical size); (b) the same for `segments` with per-vertex labels;
(c) forward mask and segments against an independent ray caster (Moller-Trumbore in numpy on an
8 x 8 grid of rays per pixel, its own pinhole model); and (a) again with the projective
estimator (`boundary="projective"`). Two real defects are strict xfails (see their reasons).

FD steps move the fastest vertex by half a pixel (so the step is the same in pixels at any mesh
scale), and both sides of a difference use the same seed (the same jittered rays), so a
difference counts the ray samples that the moving silhouettes sweep: 256 spp keeps that count
large."""

import functools

import numpy as np
import pytest
import torch
import trimesh
from reference_caster import camera_frame as _camera_frame
from reference_caster import reference_hits
from reference_caster import unit as _unit

from drlab import MeshRenderer, RenderSettings
from drlab.framework import testing
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.testing import gradient_agreement

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RES = 48
#: the FD checks: many primal samples (FD counts swept samples), dense stratified edge samples
SETTINGS = RenderSettings(spp=256, edge_density=8)
#: an FD step moves the fastest vertex by this many pixels in its fastest view
EPS_PX = 0.5


# ------------------------------------------------------------------------------ meshes
def _compact(v, f):
    """Drop unreferenced vertices: (V (n, 3) float64, F (m, 3) int64)."""
    used = np.unique(f)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(v, np.float64)[used], remap[f]


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _roll_cam(name, pos, target, fov, roll, w=RES, h=RES):
    """look_at with the up vector turned by `roll` radians about the viewing direction."""
    d = np.asarray(target, float) - np.asarray(pos, float)
    d /= np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0])
    up = up - d * (up @ d)
    up /= np.linalg.norm(up)
    side = np.cross(d, up)
    return Camera(name, look_at(pos, target, np.cos(roll) * up + np.sin(roll) * side), fov, w, h)


def _sliver_sphere(sub, lift):
    """Icosphere (radius 0.5) whose every face (a, b, c) is split into (a, b, p), (b, c, p),
    (c, a, p) with p = 0.4995 (a + b) + 0.001 c moved along the face normal by `lift` times
    |ab| (sign: outward). The apexes p are the last F vertices. Returns (V, F)."""
    m = trimesh.creation.icosphere(sub, radius=0.5)
    v0, f0 = np.asarray(m.vertices), np.asarray(m.faces)
    a, b, c = (v0[f0[:, k]] for k in range(3))
    p = 0.4995 * (a + b) + 0.001 * c
    p = p + lift * np.linalg.norm(b - a, axis=1)[:, None] * _unit(np.cross(b - a, c - a))
    ip = len(v0) + np.arange(len(f0))
    f = np.concatenate(
        [
            np.stack([f0[:, 0], f0[:, 1], ip], 1),  # the sliver
            np.stack([f0[:, 1], f0[:, 2], ip], 1),
            np.stack([f0[:, 2], f0[:, 0], ip], 1),
        ]
    )
    return np.concatenate([v0, p]), f


def _generic_dirs(v, rng):
    """Vertex fields (N, 3): a translation, a uniform scale and a small rotation about the
    centre, and a smooth random field."""
    c = v.mean(0)
    size = np.abs(v - c).max()
    x = (v - c) / size
    a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    omega = rng.normal(size=3)
    return [
        np.tile(rng.normal(size=3), (len(v), 1)),
        v - c,
        np.cross(omega, v - c),
        np.sin(2.5 * x @ a.T) @ b,
    ]


@functools.lru_cache(maxsize=None)
def _case(name):
    """(vertices (N, 3) float64, faces (F, 3), vertex labels (N,), label count, cameras,
    directions: list of (N, 3) vertex fields)."""
    rng = np.random.default_rng(len(name) * 7919)
    if name == "open_sphere":
        m = trimesh.creation.icosphere(3, radius=0.5)
        f = np.asarray(m.faces)
        keep = np.asarray(m.vertices)[f].mean(1)[:, 2] < 0.25  # a cap around +z removed
        v, f = _compact(m.vertices, f[keep])
        labels = (v[:, 0] > 0.1).astype(np.int64) + 2 * (v[:, 1] > 0.2)
        cams = [
            Camera("into_hole", look_at((0.8, 0.9, 2.0), (0, 0, 0)), 40.0, RES, RES),
            Camera("rim_on_outline", look_at((2.2, 0.3, 0.4), (0, 0, 0)), 35.0, RES - 8, RES),
        ]
        rim = np.exp(-((v[:, 2] - 0.25) ** 2) / (2 * 0.06**2))[:, None]
        dirs = _generic_dirs(v, rng) + [
            rim * v * [1.0, 1.0, 0.0],  # open the rim wider
            rim * [0.0, 0.0, 1.0],  # lift the rim
        ]
    elif name == "two_boxes":
        parts = []
        for ext, off in (
            ((0.45, 0.5, 0.4), (-0.2, 0.1, 0.45)),
            ((0.7, 0.5, 0.6), (0.2, -0.1, -0.3)),
        ):
            b = trimesh.creation.box(extents=ext)
            bv, bf = trimesh.remesh.subdivide(b.vertices, b.faces)
            bv, bf = trimesh.remesh.subdivide(bv, bf)
            parts.append((np.asarray(bv) @ _rotation(rng).T + off, np.asarray(bf)))
        (va, fa), (vb, fb) = parts
        v = np.concatenate([va, vb])
        f = np.concatenate([fa, fb + len(va)])
        # box A, and box B cut in two (a label border on B, part of it behind A)
        labels = np.concatenate(
            [np.zeros(len(va), np.int64), 1 + (vb[:, 0] > vb[:, 0].mean()).astype(np.int64)]
        )
        cams = [
            Camera("front", look_at((0.3, 0.35, 2.4), (0, 0, 0)), 45.0, RES, RES),
            Camera("above", look_at((-0.6, 1.9, 1.4), (0, 0, 0)), 45.0, RES, RES - 8),
        ]
        a = np.zeros((len(v), 1))
        a[: len(va)] = 1
        dirs = _generic_dirs(v, rng) + [
            a * rng.normal(size=3),  # the occluder alone slides over the occluded box
            (1 - a) * rng.normal(size=3),  # the occluded box alone slides behind it
        ]
    elif name == "thin_torus":
        m = trimesh.creation.torus(
            major_radius=0.6, minor_radius=0.05, major_sections=64, minor_sections=12
        )
        u = np.asarray(m.vertices)  # the ring lies in the xy plane
        ring = 0.6 * _unit(u * [1.0, 1.0, 0.0])
        rot = _rotation(rng)
        v, ring = u @ rot.T, ring @ rot.T
        f = np.asarray(m.faces)
        ang = np.arctan2(u[:, 1], u[:, 0])
        labels = np.floor((ang + np.pi) / (2 * np.pi) * 3).astype(np.int64).clip(0, 2)
        cams = [
            Camera("oblique", look_at((0.4, 1.2, 2.0), (0, 0, 0)), 45.0, RES, RES),
            Camera("grazing", look_at((2.3, 0.2, 0.3), (0, 0, 0)), 40.0, RES, RES),
        ]
        dirs = _generic_dirs(v, rng) + [v - ring]  # inflate the tube: its silhouettes part
    elif name in ("slivers", "crinkled"):
        # slivers: every face of a coarse sphere split at a point 1e-3 of the way in from one
        # of its edges (a sliver along that edge on every face, flat). crinkled: finer, and that
        # point pushed into the surface by 2 % of the edge (a sub-pixel crease on every face:
        # nearly edge-on slivers, silhouette edges stacked within 0.01 px of each other)
        v, f = _sliver_sphere(2, 0.0) if name == "slivers" else _sliver_sphere(3, -0.02)
        labels = (v[:, 1] > 0.05).astype(np.int64)
        cams = [
            Camera("front", look_at((0.3, 0.5, 2.2), (0, 0, 0)), 40.0, RES, RES),
            Camera("side", look_at((-2.0, -0.4, 0.9), (0, 0, 0)), 40.0, RES, RES),
        ]
        apex = np.zeros((len(v), 1))
        apex[len(v) - len(f) // 3 :] = 1
        dirs = _generic_dirs(v, rng) + [apex * rng.normal(size=(len(v), 3))]  # apexes only
    elif name == "far_scaled":
        m = trimesh.creation.icosphere(3, radius=1.0)
        u = np.asarray(m.vertices)
        bumps = 1 + 0.15 * np.sin(3 * u[:, 0]) * np.cos(2 * u[:, 1] + 1) + 0.1 * u[:, 2] ** 2
        centre = np.array([100.0, -20.0, 5.0])
        v = centre + 50.0 * u * bumps[:, None]
        f = np.asarray(m.faces)
        labels = (u[:, 1] + 0.4 * u[:, 0] > 0.1).astype(np.int64)
        cams = [
            Camera("a", look_at(centre + (60.0, 90.0, 230.0), centre), 35.0, RES, RES),
            Camera("b", look_at(centre + (-260.0, 20.0, 40.0), centre + (0, 5, 0)), 32.0, RES, RES),
        ]
        dirs = _generic_dirs(v, rng)
    elif name == "receding":
        # a floor strip of two triangles whose long side edges run from 0.9 to ~6.5 units in
        # front of the camera (a receding edge: its image midpoint is 15 % of the way along it
        # in 3D), partly hidden behind a box: which of an edge's samples the box hides is
        # decided at the sample's own 3D point on the edge (perspective-correct)
        floor = np.array(
            [[-0.35, -0.3, 0.3], [0.35, -0.3, 0.3], [0.35, -0.3, -5.3], [-0.35, -0.3, -5.3]]
        )
        ff = np.array([[0, 1, 2], [0, 2, 3]])
        box = trimesh.creation.box(extents=(0.25, 0.3, 0.25))
        bv = np.asarray(box.vertices) + [-0.35, -0.2, -0.9]
        v = np.concatenate([floor, bv])
        f = np.concatenate([ff, np.asarray(box.faces) + 4])
        labels = np.concatenate([np.zeros(4, np.int64), np.ones(len(bv), np.int64)])
        cams = [
            Camera("low", look_at((0.05, 0.15, 1.2), (0.0, -0.3, -2.0)), 50.0, RES, RES),
            Camera("side", look_at((0.6, 0.3, 1.0), (-0.2, -0.3, -2.0)), 50.0, RES, RES - 8),
        ]
        fl = np.zeros((len(v), 1))
        fl[:4] = 1
        dirs = _generic_dirs(v, rng) + [
            fl * [1.0, 0.0, 0.0],  # the floor alone slides sideways under the box
            (1 - fl) * [1.0, 0.0, 0.0],  # the box alone slides over the floor's edge
        ]
    elif name == "jittered_camera":
        m = trimesh.creation.capsule(height=0.6, radius=0.3, count=(16, 16))
        u = np.asarray(m.vertices)
        v = u * (1 + 0.2 * np.sin(4 * u[:, [1]]) * np.cos(3 * u[:, [0]])) @ _rotation(rng).T
        v, f = _compact(v, np.asarray(m.faces))
        labels = (v[:, 2] > 0.1).astype(np.int64) + (v[:, 0] < -0.15)
        # close, wide-angle, rolled and aimed off-centre: the blob runs off one image border
        cams = [
            _roll_cam(
                "rolled",
                (0.35, 0.25, 1.0) + rng.uniform(-0.05, 0.05, 3),
                (0.55, -0.45, 0.0),
                70.0,
                0.6,
            ),
            _roll_cam("tilted", (-1.2, -0.9, 0.8), (0.05, 0.1, 0.0), 50.0, -1.1, RES, RES - 8),
        ]
        dirs = _generic_dirs(v, rng)
    else:
        raise KeyError(name)
    return v, np.asarray(f, np.int64), labels.astype(np.int64), int(labels.max()) + 1, cams, dirs


CASES = [
    "open_sphere",
    "two_boxes",
    "thin_torus",
    "slivers",
    "crinkled",
    "far_scaled",
    "jittered_camera",
]


# -------------------------------------------------------------------- independent caster
def reference_coverage(v, f, face_channel, channels, cam, k=8):
    """Per-pixel, per-channel coverage (H, W, C) from k x k rays per pixel (cell centres),
    two-sided Moller-Trumbore in float64, nearest hit per ray (`reference_caster`)."""
    hits = reference_hits(v, f, cam, k)
    cov = np.zeros((cam.height * cam.width, channels))
    np.add.at(cov, (hits["pixel"], face_channel[hits["face"]]), 1.0 / (k * k))
    return cov.reshape(cam.height, cam.width, channels)


def _face_labels(labels, f):
    """Majority vertex label per face (the first vertex's on a three-way tie)."""
    lab = labels[f]
    a, b, c = lab[:, 0], lab[:, 1], lab[:, 2]
    return np.where((b == c) & (a != b), b, a)


@pytest.mark.parametrize("name", CASES)
def test_mask_and_segments_match_an_independent_ray_caster(name):
    """Forward coverage: every pixel within 0.2 of the reference (spp noise at 256 samples is
    <= 0.03, the reference's 8 x 8 grid <= 1/16 on an edge), at most 1 % of the pixels off by
    more than 0.1, and the covered areas within 1 %; the same per segment."""
    v, f, labels, n_lab, cams, _ = _case(name)
    r = MeshRenderer(
        f,
        len(v),
        cams,
        ["mask", "segments"],
        labels=labels,
        label_names=[f"l{i}" for i in range(n_lab)],
        settings=RenderSettings(spp=256),
    )
    out = r.render(torch.tensor(v, dtype=torch.float32), seed=1)
    fl = _face_labels(labels, f)
    for cam, o in zip(cams, out):
        ref = reference_coverage(v, f, fl, n_lab, cam)
        for key, ours, theirs in (
            ("mask", o["mask"].numpy(), ref.sum(-1, keepdims=True)),
            ("segments", o["segments"].numpy(), ref),
        ):
            diff = np.abs(ours - theirs)
            area = theirs.sum()
            what = (name, cam.name, key, diff.max(), (diff > 0.1).mean(), ours.sum(), area)
            assert area > 20 and (theirs < 0.5).mean() > 0.1, what  # something and background
            assert diff.max() <= 0.2 and (diff > 0.1).mean() <= 0.01, what
            assert abs(ours.sum() - area) <= 0.01 * area, what


# --------------------------------------------------------------------------- gradients
def _pixel_speed(cams, v, d):
    """The largest film-space speed (pixels per unit step) of any vertex moved along `d`, over
    the views (own projection, central difference)."""
    h = 1e-6 * np.abs(v).max() / np.abs(d).max()
    best = 0.0
    for cam in cams:
        o, R, foc = _camera_frame(cam)

        def proj(p):
            q = (p - o) @ R
            return foc * q[:, :2] / q[:, 2:]

        best = max(best, np.linalg.norm(proj(v + h * d) - proj(v - h * d), axis=1).max() / (2 * h))
    return best


def _weights(cam, seed, channels):
    """A fixed weight image (H, W, C): smooth bilinear noise of both signs plus per-pixel
    noise (so the gradient must land in the right pixels, not just near them)."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.rand(1, channels, 4, 4, generator=g) * 2 - 0.7
    smooth = torch.nn.functional.interpolate(
        lo, size=(cam.height, cam.width), mode="bilinear", align_corners=False
    )[0].permute(1, 2, 0)
    return (smooth + 0.4 * torch.rand(cam.height, cam.width, channels, generator=g)).double()


def directional_derivatives(name, key, settings=SETTINGS, seeds=(0, 1), eps_px=EPS_PX):
    """AD and central-FD derivatives of sum_views sum(w * pass) along each of the case's
    directions (scaled to one pixel per unit step at the fastest vertex), for two weight
    images / seeds. Returns (ad, fd), each (seeds x directions,)."""
    v, f, labels, n_lab, cams, dirs = _case(name)
    kw = {}
    channels = 1
    if key == "segments":
        kw = {"labels": labels, "label_names": [f"l{i}" for i in range(n_lab)]}
        channels = n_lab
    r = MeshRenderer(f, len(v), cams, [key], settings=settings, **kw)
    V = torch.tensor(v, dtype=torch.float64)
    D = [torch.tensor(d / _pixel_speed(cams, v, d), dtype=torch.float64) for d in dirs]

    def deform(th):
        return (V + sum(th[i] * d for i, d in enumerate(D))).float()

    ads, fds = [], []
    for s in seeds:
        w = [_weights(c, 1000 * s + 17 * i + len(name), channels) for i, c in enumerate(cams)]

        def loss(th, w=w, s=s):
            out = r.render(deform(th), seed=s)
            return sum((wi * o[key].double()).sum() for wi, o in zip(w, out))

        ad, fd = testing.directional_derivatives(loss, len(D), eps_px)
        ads += list(ad)
        fds += list(fd)
    return np.array(ads), np.array(fds)


def assert_agreement(ad, fd, what):
    slope, corr, worst = gradient_agreement(ad, fd)
    msg = (what, slope, corr, worst, np.round(ad, 3), np.round(fd, 3))
    assert np.sqrt(np.mean(fd**2)) > 0.5, msg  # a real signal (loss units per pixel of motion)
    assert abs(slope - 1) < 0.1, msg
    assert corr >= 0.98, msg
    assert worst <= 0.2, msg


#: the default beyond-the-silhouette offset (`RenderSettings.edge_side_px` = 0.01 px) on the
#: crinkled sphere: its sub-0.01 px wedges between stacked, nearly collinear silhouette edges
#: are stepped over, an inner silhouette is taken for the outline and its jump counted twice
#: (slope 1.14 for mask and segments; 1.63 on a subdivision-4 crinkled sphere). The default is
#: kept for meshes like the built-in face, where 1e-4 px moves the gradient away from FD at
#: pixel steps (settings.py); `test_crinkled_surfaces_need_the_small_side_offset` below shows
#: 1e-4 px passing here.
EDGE_STACKED_SILHOUETTES = pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="RenderSettings.edge_side_px=0.01 px (the default) is wider than the wedges between "
    "stacked silhouette edges: outline jumps counted twice (AD/FD ~1.14)",
)
#: a real defect: `boundary="projective"` renders the mesh as a one-sided area emitter
#: (`mask_gradient.ProjectiveBoundary`), so back faces seen through an opening are dark there
#: while the ray-cast mask counts them: it differentiates another image (slope 0.44 and 1.36 in
#: the two views, the rim's derivatives of the wrong sign)
PROJECTIVE_ONE_SIDED = pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="mask_gradient.ProjectiveBoundary: one-sided emitter, the mask primal is two-sided: "
    "wrong boundary gradient where back faces are visible (open meshes)",
)


def _cases(marks):
    return [pytest.param(n, marks=marks[n]) if n in marks else n for n in CASES]


@pytest.mark.parametrize("name", _cases({"crinkled": EDGE_STACKED_SILHOUETTES}))
def test_mask_gradient_matches_finite_differences(name):
    ad, fd = directional_derivatives(name, "mask")
    assert_agreement(ad, fd, (name, "mask"))


@pytest.mark.parametrize("name", _cases({"crinkled": EDGE_STACKED_SILHOUETTES}))
def test_segments_gradient_matches_finite_differences(name):
    ad, fd = directional_derivatives(name, "segments")
    assert_agreement(ad, fd, (name, "segments"))


def test_mask_gradient_of_long_receding_edges_behind_an_occluder():
    """The floor strip's long silhouette edges recede from 0.9 to ~6.5 units, and a box hides a
    stretch of one: the edge samples' visibility, tested at each sample's perspective-correct
    3D point, gives the central differences' derivative in both views."""
    ad, fd = directional_derivatives("receding", "mask")
    assert_agreement(ad, fd, ("receding", "mask"))


@pytest.mark.parametrize("key", ["mask", "segments"])
def test_crinkled_surfaces_need_the_small_side_offset(key):
    """The crinkled sphere with the beyond-the-silhouette ray 1e-4 px beside the edge: the
    stacked silhouettes are told apart and the derivative is exact."""
    settings = RenderSettings(spp=256, edge_density=8, edge_side_px=1e-4)
    ad, fd = directional_derivatives("crinkled", key, settings=settings)
    assert_agreement(ad, fd, ("crinkled", key, "edge_side_px=1e-4"))


@pytest.mark.parametrize(
    "name",
    _cases(
        {
            "open_sphere": PROJECTIVE_ONE_SIDED,
            "crinkled": pytest.mark.xfail(
                strict=True,
                raises=AssertionError,
                reason="projective: slope 2.6 on stacked sub-pixel silhouettes",
            ),
        }
    ),
)
def test_projective_mask_gradient_matches_finite_differences(name):
    """The other boundary estimator (Mitsuba's `prb_projective` on an emissive copy) on the
    same cases, one weight image."""
    settings = RenderSettings(spp=256, boundary="projective", sppp=16)
    ad, fd = directional_derivatives(name, "mask", settings=settings, seeds=(0,))
    assert_agreement(ad, fd, (name, "mask", "projective"))


@pytest.mark.parametrize("name", ["open_sphere", "two_boxes"])
def test_projective_path_warns_where_back_faces_can_show(name, recwarn):
    """The projective estimator's one-sided emitter (above) is named when the renderer is built
    for a mesh with open edges; a closed mesh (two closed boxes) builds without that warning."""
    v, f, _, _, cams, _ = _case(name)
    r = MeshRenderer(
        f, len(v), cams, ["mask"], settings=RenderSettings(spp=1, boundary="projective")
    )
    V = torch.tensor(v, dtype=torch.float32, requires_grad=True)
    sum(view["mask"].sum() for view in r.render(V, seed=0)).backward()
    said = [str(w.message) for w in recwarn if 'boundary="projective"' in str(w.message)]
    if name == "open_sphere":
        assert len(said) == 1 and "open (boundary) edges" in said[0], said
    else:
        assert said == []


def test_mask_gradient_lands_on_the_right_vertex_of_each_silhouette_edge():
    """The smooth fields above move neighbouring vertices alike, so they cannot tell which end
    of a silhouette edge a boundary sample's motion is charged to. Here a coarse icosphere
    (42 vertices, edges ~10 px long) is moved one vertex at a time (the 8 vertices nearest its
    outline, each along its own random direction): edge-sampled AD against central finite
    differences, per direction. (Fields drawn independently per vertex make the coarse outline
    switch edges within a finite step: FD then measures those events, not the derivative.)"""
    rng = np.random.default_rng(4242)
    m = trimesh.creation.icosphere(1, radius=0.6)
    v = np.asarray(m.vertices) @ _rotation(rng).T
    f = np.asarray(m.faces)
    cam = Camera("front", look_at((0.3, 0.2, 2.4), (0, 0, 0)), 40.0, RES, RES)
    # the vertices nearest the outline seen from the camera (normal ~ perpendicular to the view)
    view = np.array([0.3, 0.2, 2.4]) - v
    ndotv = np.abs(np.sum(v * view, 1)) / (np.linalg.norm(v, axis=1) * np.linalg.norm(view, axis=1))
    rim = np.argsort(ndotv)[:8]
    dirs = []
    for i in rim:
        d = np.zeros_like(v)
        d[i] = rng.normal(size=3)
        dirs.append(d)
    r = MeshRenderer(f, len(v), [cam], ["mask"], settings=SETTINGS)
    V = torch.tensor(v, dtype=torch.float64)
    D = [torch.tensor(d / _pixel_speed([cam], v, d), dtype=torch.float64) for d in dirs]
    ads, fds = [], []
    for s in (0, 1):
        w = _weights(cam, 77 + s, 1)

        def loss(th, w=w, s=s):
            out = r.render((V + sum(th[i] * d for i, d in enumerate(D))).float(), seed=s)
            return (w * out[0]["mask"].double()).sum()

        ad, fd = testing.directional_derivatives(loss, len(D), EPS_PX)
        ads += list(ad)
        fds += list(fd)
    ad, fd = np.array(ads), np.array(fds)
    assert_agreement(ad, fd, "one vertex at a time")
    # tighter than the smooth fields' bounds: measured 0.9995 and 0.077 here, while charging
    # each sample's motion to the other end of its edge gave 0.979 and 0.39
    _, corr, worst = gradient_agreement(ad, fd)
    assert corr >= 0.995 and worst <= 0.15, (corr, worst, np.round(ad, 3), np.round(fd, 3))
