"""The `shaded`, `normals` and `depth` passes of `MeshRenderer` against an independent model.

A diffuse surface (albedo a) under one point light of intensity I (W/sr) placed at the camera
centre (a headlight: every point the camera sees is lit, so there is no cast shadow, and with
`shading_max_depth` 2 no interreflection) has radiance

    L = a / pi * I * max(0, n . l) / r^2,

with l the unit direction to the light, r its distance and n the shading normal: the
barycentric interpolation of the unit area-weighted vertex normals, renormalised. The
reference evaluates that with its own numpy ray caster (`reference_caster`, 8 x 8 rays per
pixel) and its own normals (numpy, one face at a time), and averages over each pixel, as the
box filter of drlab's sensors does. Both passes must read the same normals: before, `shaded`
was lit with Mitsuba's own angle-weighted normals, which differ from the area-weighted ones by
up to 39 % of the shading at a cube's corners. `depth` is the ray distance averaged over the
pixel's HITS, so a pixel the silhouette cuts reads the surface's depth, not a blend with the
background's zero."""

import numpy as np
import pytest
import torch
import trimesh
from reference_caster import reference_hits, unit

from drlab import MeshRenderer, RenderSettings
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.settings import PointLight

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ALBEDO, INTENSITY, K = 0.6, 5.0, 8


def area_weighted_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N, 3) unit vertex normals: each face adds cross(b - a, c - a) (twice its area times its
    unit normal) to its corners."""
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for j in range(3):
        np.add.at(n, f[:, j], fn)
    return unit(n)


def reference_passes(v: np.ndarray, f: np.ndarray, cam) -> tuple:
    """(shaded (H, W), normals (H, W, 3), coverage (H, W), depth (H, W)) of the headlight model
    above, each the mean over the pixel's K x K rays (normals: over its hits, renormalised;
    depth: the hit distance over its hits, 0 without any)."""
    h = reference_hits(v, f, cam, K)
    vn = area_weighted_normals(v, f)
    n = unit(np.einsum("hk,hkc->hc", h["bary"], vn[f[h["face"]]]))
    # the light sits at the ray origin: its direction is -d, its distance the hit distance
    radiance = ALBEDO / np.pi * INTENSITY * np.maximum(0.0, -(n * h["dirs"]).sum(-1)) / h["t"] ** 2
    P = cam.width * cam.height
    shaded, cover, normals = np.zeros(P), np.zeros(P), np.zeros((P, 3))
    np.add.at(shaded, h["pixel"], radiance / K**2)
    np.add.at(cover, h["pixel"], 1.0 / K**2)
    np.add.at(normals, h["pixel"], n)
    depth = np.zeros(P)
    np.add.at(depth, h["pixel"], h["t"])
    depth = depth / np.maximum(cover * K**2, 1)
    shape = (cam.height, cam.width)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-30)
    return (
        shaded.reshape(shape),
        normals.reshape(*shape, 3),
        cover.reshape(shape),
        depth.reshape(shape),
    )


def _cube():
    """trimesh's unit box (8 vertices, 12 faces): at a corner, one of its three sides brings
    two triangles and the others one or two, so area and angle weighting part ways."""
    m = trimesh.creation.box()
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _bumpy_sphere():
    """An icosphere with its vertices pushed in and out: irregular triangles everywhere."""
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    v = np.asarray(m.vertices, np.float64)
    v = v * (1.0 + 0.12 * np.sin(7.0 * v[:, :1]) * np.cos(5.0 * v[:, 1:2]))
    return v, np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("name", ["cube", "bumpy_sphere"])
def test_shaded_and_normals_passes_match_a_headlight_lambert_model(name):
    v, f = _cube() if name == "cube" else _bumpy_sphere()
    cams = []
    for i, eye in enumerate([(1.6, 1.3, 2.0), (-1.9, 0.7, 1.4)]):
        m = look_at(np.array(eye), np.zeros(3))
        cams.append(Camera(f"c{i}", m, 40.0, 40, 40))
    for i, cam in enumerate(cams):
        # the light at this camera's centre: one renderer per view
        r = MeshRenderer(
            f,
            len(v),
            [cam],
            ["normals", "depth", "mask", "shaded"],
            albedo=(ALBEDO,) * 3,
            lights=[PointLight(tuple(cam.to_world[:3, 3]), (INTENSITY,) * 3)],
            settings=RenderSettings(spp=256),
        )
        (out,) = r.render(torch.tensor(v, dtype=torch.float32), seed=3)
        shaded, normals, cover, depth = reference_passes(v, f, cam)
        inside = cover == 1.0  # pixels wholly on the surface
        assert inside.sum() > 300, (name, i, int(inside.sum()))
        ours = out["shaded"].numpy()
        assert np.allclose(ours[..., 0], ours[..., 2]), "grey albedo, grey light"
        rel = np.abs(ours[..., 0][inside] - shaded[inside]) / shaded[inside].max()
        what = (name, i, float(np.median(rel)), float(np.quantile(rel, 0.99)), float(rel.max()))
        # sampling noise (256 random positions against the 8 x 8 grid) stays below 1 % of the
        # brightest pixel; the angle-weighted normals were 10-39 % off at the cube's corners
        assert np.median(rel) < 0.005 and rel.max() < 0.03, what
        cos = (out["normals"].numpy()[inside] * normals[inside]).sum(-1)
        deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        # a pixel's normals spread by up to ~6 degrees near the cube's edges: its mean over 256
        # random positions is that far from the 8 x 8 grid's only at a few pixels (measured
        # max 6.8 / 2.5 / 1.6 degrees at spp 64 / 256 / 1024, median 0.19 / 0.10 / 0.04)
        assert np.median(deg) < 0.25 and deg.max() < 4.0, (name, i, np.median(deg), deg.max())
        # depth over the hits, at every pixel a quarter covered or more (silhouette pixels too)
        mask = out["mask"].numpy()[..., 0]
        seen = (cover >= 0.25) & (mask >= 0.25)
        edge = seen & (cover < 0.9)
        assert edge.sum() > 20, (name, i, int(edge.sum()))
        rel = np.abs(out["depth"].numpy()[..., 0][seen] - depth[seen]) / depth[seen]
        assert rel.max() < 0.02, (name, i, float(rel.max()))
