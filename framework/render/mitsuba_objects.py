"""The one place drlab objects become Mitsuba objects: meshes from arrays, sensors from
`Camera`s, point lights, float bitmaps and the coverage materials.

Every scene drlab builds (mesh renders, skin patches, light rigs, benches) goes through these
functions, so a convention (film filter, border sampling, float32 raw bitmaps) is set once.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera

#: BSDF of a surface that only emits or occludes (coverage renders)
BLACK = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}


def rgb(value) -> dict:
    """A constant linear-RGB spectrum dict from a scalar or 3 values."""
    return {
        "type": "rgb",
        "value": [float(x) for x in np.broadcast_to(np.asarray(value, np.float64), 3)],
    }


def area_emitter(radiance=1.0) -> dict:
    """Area emitter dict of constant linear-RGB `radiance`."""
    return {"type": "area", "radiance": rgb(radiance)}


def mesh_object(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    uvs: Optional[np.ndarray] = None,
    bsdf: Optional[dict] = None,
    emitter: Optional[dict] = None,
):
    """A `mi.Mesh` built from arrays: vertices (N, 3), faces (F, 3), optional uvs (N, 2).

    Vertex normals are on: Mitsuba recomputes them, differentiably, whenever positions change."""
    import drjit as dr

    mi = backend.mitsuba()
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(
        name,
        int(len(vertices)),
        int(len(faces)),
        props=props,
        has_vertex_normals=True,
        has_vertex_texcoords=uvs is not None,
    )
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(
        mi.Point3f(np.ascontiguousarray(np.asarray(vertices, np.float32).T))
    )
    p["faces"] = dr.ravel(mi.Vector3u(np.ascontiguousarray(np.asarray(faces, np.uint32).T)))
    if uvs is not None:
        p["vertex_texcoords"] = dr.ravel(
            mi.Point2f(np.ascontiguousarray(np.asarray(uvs, np.float32).T))
        )
    p.update()
    return mesh


def sensor_matrix(cam: Camera) -> np.ndarray:
    """The sensor's 4x4 to_world (float64): the camera's pose, and for orthographic cameras the
    scale that frames `ortho_half` (Mitsuba's orthographic film spans x in [-1, 1] and y in
    [-1/aspect, 1/aspect] of the camera frame)."""
    m = np.asarray(cam.to_world, dtype=np.float64)
    if cam.is_orthographic:
        hx, hy = cam.ortho_half
        m = m @ np.diag([float(hx), float(hy) * cam.width / cam.height, 1.0, 1.0])
    return m


def to_world_transform(cam: Camera):
    """The sensor's `mi.ScalarTransform4f` (see `sensor_matrix`)."""
    return backend.mitsuba().ScalarTransform4f(sensor_matrix(cam).tolist())


def sensor_dict(cam: Camera, spp: int) -> dict:
    """Mitsuba sensor dict of a `Camera`: box filter, float RGB film, border sampling on (the
    projective integrators need it at the image edges), an independent sampler of `spp`."""
    d = {
        "type": cam.projection,
        "to_world": to_world_transform(cam),
        "near_clip": float(cam.near_clip),
        "far_clip": float(cam.far_clip),
        "film": {
            "type": "hdrfilm",
            "width": int(cam.width),
            "height": int(cam.height),
            "rfilter": {"type": "box"},
            "sample_border": True,
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    if not cam.is_orthographic:
        d.update(fov=float(cam.fov_deg), fov_axis=cam.fov_axis)
    return d


def sensors(cameras: Sequence[Camera], spp: int, prefix: str = "cam") -> dict:
    """``{f"{prefix}{i}": sensor_dict(camera_i)}``: sensor i of the scene is camera i."""
    return {f"{prefix}{i}": sensor_dict(c, spp) for i, c in enumerate(cameras)}


def point_light_dict(position, intensity) -> dict:
    """Point emitter at `position` (3,) with linear-RGB `intensity` (scalar or (3,), W/sr)."""
    return {
        "type": "point",
        "position": [float(x) for x in np.asarray(position, np.float64).reshape(3)],
        "intensity": rgb(intensity),
    }


def bitmap_dict(data: np.ndarray, wrap_mode: str = "clamp") -> dict:
    """Differentiable float32 bitmap texture dict of (H, W, C) `data` (raw: no sRGB decoding)."""
    mi = backend.mitsuba()
    return {
        "type": "bitmap",
        "data": mi.TensorXf(np.ascontiguousarray(data, dtype=np.float32)),
        "raw": True,
        "filter_type": "bilinear",
        "wrap_mode": wrap_mode,
    }
