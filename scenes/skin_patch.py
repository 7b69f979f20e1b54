"""A square skin patch whose micro-geometry is a displacement map, lit by a point light.

Coordinates (shared with scenes.light_rig): the patch lies in the z = 0 plane, centred at the
origin, side `side` world units, +z towards camera and light. Height maps are (H, W) arrays in
image convention: row 0 is the top edge (+y), column 0 the left edge (-x); world height is
`height_scale * h` along +z.

Two modes (`mode=`):
- "bump": a `rectangle` with Mitsuba's `bumpmap` BSDF (shading only, no cast shadows); with the
  rectangle's uv spanning the patch, the bump normal is that of the surface z = scale * h.
- "geometry": a grid mesh (one vertex per texel) displaced along +z (cast shadows, vertex
  normals recomputed by Mitsuba).

Sensor 0 is an orthographic camera looking straight down that frames the patch exactly, so
pixel (r, c) sees the texel (r, c) (`pixel_points()` gives the world points). Extra cameras
(`framework.render.cameras.Camera`s) can be added with `cameras=[...]`.

Renders are linear radiance (H, W, 3) torch tensors, differentiable w.r.t. the height map and the
light intensity (through `drlab.DiffScene` / dr.wrap). The light position is moved in
place without recompilation. Skin albedo is given in sRGB and decoded with colour-science.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError
from drlab.framework.imaging.srgb import srgb_to_linear
from drlab.framework.lab.registry import register_scene
from drlab.framework.render.backend import init
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mitsuba_objects import (
    bitmap_dict,
    mesh_object,
    point_light_dict,
    rgb,
    sensors,
)

MODES = ("bump", "geometry")
INTEGRATOR = "direct"


def albedo_to_linear(rgb) -> np.ndarray:
    """An sRGB-encoded albedo (3 values in [0, 1]) -> linear RGB (`imaging.srgb`)."""
    a = np.asarray(rgb, dtype=np.float64)
    if a.shape != (3,) or np.any(a < 0) or np.any(a > 1):
        raise DrlabInputError(f"albedo_srgb must be 3 values in [0, 1], got {rgb!r}")
    return srgb_to_linear(a)


def analytic_shading(
    height,
    light_pos,
    side: float = 0.6,
    height_scale: float = 0.004,
    intensity: float = 4.0,
    albedo: float = 1.0,
) -> torch.Tensor:
    """Lambert radiance (..., H, W) of the surface z = height_scale * height (torch, batched
    over leading dims, differentiable) under a point light, with the normals of periodic central
    differences and the pixel points of `SkinPatch.pixel_points` (the torch twin of
    `SkinPatch.shading`, independent of Mitsuba). light_pos: (3,) or (..., 3)."""
    h = torch.as_tensor(height, dtype=torch.float32) * float(height_scale)
    n = h.shape[-1]
    px = side / n
    dx = (torch.roll(h, -1, -1) - torch.roll(h, 1, -1)) / (2 * px)
    dy = (torch.roll(h, 1, -2) - torch.roll(h, -1, -2)) / (2 * px)
    nrm = torch.rsqrt(dx * dx + dy * dy + 1.0)
    c = (torch.arange(n, dtype=torch.float32) + 0.5) / n
    xs = ((c - 0.5) * side)[None, :]
    ys = ((0.5 - c) * side)[:, None]
    P = torch.as_tensor(light_pos, dtype=torch.float32)
    lead = P.shape[:-1]
    P = P.reshape(*lead, 1, 1, 3)
    lx, ly, lz = P[..., 0] - xs, P[..., 1] - ys, P[..., 2]
    r2 = lx * lx + ly * ly + lz * lz
    cos = (-dx * lx - dy * ly + lz) * nrm / torch.sqrt(r2)
    return albedo / math.pi * intensity * torch.clamp(cos, min=0.0) / r2


def patch_camera(size: int, side: float) -> Camera:
    """The orthographic camera on +z looking straight down that frames the patch exactly
    (pixel (r, c) sees texel (r, c))."""
    return Camera.orthographic(
        "patch", look_at((0, 0, 5.0), (0, 0, 0), up=(0, 1, 0)), side / 2, side / 2, size, size
    )


def height_normals(height, side: float, periodic: bool = True) -> np.ndarray:
    """Unit normals (H, W, 3) of the surface z = height ((H, W) world units) over a square of
    side `side` (world units; rows top to bottom, +y up), by central differences (wrapping
    round the edges when `periodic`, one-sided there otherwise)."""
    h = np.asarray(height, np.float64)
    px = side / h.shape[1]
    if periodic:
        dx = (np.roll(h, -1, 1) - np.roll(h, 1, 1)) / (2 * px)
        dy = (np.roll(h, 1, 0) - np.roll(h, -1, 0)) / (2 * px)  # +y is up (row - 1)
    else:
        dy_r, dx = np.gradient(h, px)
        dy = -dy_r
    n = np.stack([-dx, -dy, np.ones_like(h)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def grid_mesh(n: int, side: float):
    """Vertices (n*n, 3) at texel centres (row-major, image convention) and faces."""
    c = (np.arange(n) + 0.5) / n
    xs = (c - 0.5) * side
    ys = (0.5 - c) * side
    X, Y = np.meshgrid(xs, ys)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], 1).astype(np.float32)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return v, f.astype(np.uint32)


@register_scene("skin_patch")
class SkinPatch:
    """Loaded once; `render(height, ...)` updates parameters in place."""

    def __init__(
        self,
        size: int = 256,
        mode: str = "bump",
        side: float = 0.6,
        height_scale: float = 0.004,
        albedo_srgb: Sequence[float] = (0.80, 0.62, 0.55),
        light_pos: Sequence[float] = (0.3, 0.4, 2.0),
        intensity: float = 4.0,
        cameras: Optional[Sequence[Camera]] = None,
        spp: int = 4,
        wrap: str = "repeat",
    ):
        if mode not in MODES:
            raise DrlabInputError(f"skin patch mode {mode!r}: choose one of {', '.join(MODES)}")
        if int(size) != size or size < 4:
            raise DrlabInputError(f"skin patch size {size!r} must be an integer >= 4")
        init()
        import drjit as dr
        import mitsuba as mi

        from drlab.framework.render.diff_scene import DiffScene

        self._mi, self._dr = mi, dr
        self.size, self.mode, self.side = int(size), mode, float(side)
        self.height_scale = float(height_scale)
        self.albedo_linear = albedo_to_linear(albedo_srgb)
        self.spp = int(spp)
        self.light_pos = np.asarray(light_pos, np.float64)
        self.intensity = float(intensity)
        n = self.size
        half = self.side / 2
        T = mi.ScalarTransform4f
        self.camera = patch_camera(n, self.side)
        cams = sensors([self.camera, *(cameras or [])], self.spp)
        diffuse = {"type": "diffuse", "reflectance": rgb(self.albedo_linear)}
        light = point_light_dict(self.light_pos, self.intensity)
        if mode == "bump":
            patch = {
                "type": "rectangle",
                "to_world": T().scale([half, half, 1.0]),
                "bsdf": {
                    "type": "bumpmap",
                    "scale": self.height_scale,
                    "bsdf": diffuse,
                    "texture": bitmap_dict(np.zeros((n, n, 1), np.float32), wrap_mode=wrap),
                },
            }
            keys = {"bump": "patch.bsdf.nested_texture.data", "intensity": "light.intensity.value"}
        else:
            v, f = grid_mesh(n, self.side)
            self._v0 = torch.from_numpy(v)
            patch = mesh_object("patch", v, f, None, diffuse, None)
            keys = {"verts": "patch.vertex_positions", "intensity": "light.intensity.value"}
        scene = {"type": "scene", "patch": patch, "light": light, **cams}
        self.ds = DiffScene(scene, params=keys, integrator={"type": INTEGRATOR})

    # ------------------------------------------------------------------------------------
    def set_light(self, position) -> None:
        """Move the point light (no recompilation)."""
        p = np.asarray(position, np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            raise DrlabInputError(f"light position {position!r} is not finite")
        self.light_pos = p
        self.ds.set("light.position", self._mi.Point3f(*[float(x) for x in p]))

    def render(
        self,
        height,
        light_pos=None,
        intensity=None,
        sensor: int = 0,
        spp: Optional[int] = None,
        seed: int = 0,
    ) -> torch.Tensor:
        """Linear radiance (H, W, 3) of the patch with height map `height` (size x size, torch
        or numpy, image convention). Differentiable w.r.t. `height` and `intensity` (torch)."""
        h = torch.as_tensor(height, dtype=torch.float32)
        if h.shape != (self.size, self.size):
            raise DrlabInputError(
                f"height map shape {tuple(h.shape)} != ({self.size}, {self.size})"
            )
        if light_pos is not None:
            self.set_light(light_pos)
        inten = torch.as_tensor(
            self.intensity if intensity is None else intensity, dtype=torch.float32
        )
        inten = inten.reshape(-1)
        if inten.numel() == 1:
            inten = inten.expand(3)
        if self.mode == "bump":
            tex = torch.flip(h, [0])[..., None]  # bitmap row 0 is v = 0 (bottom)
        else:
            z = h.reshape(-1) * self.height_scale
            tex = torch.cat([self._v0[:, :2], z[:, None]], 1)
        spp = self.spp if spp is None else int(spp)
        geo = "bump" if self.mode == "bump" else "verts"
        # DiffScene renders without AD (and faster) when nothing requires a gradient
        return self.ds.render({geo: tex, "intensity": inten}, sensor=sensor, spp=spp, seed=seed)

    # ------------------------------------------------------------------------------------
    def pixel_points(self) -> np.ndarray:
        """(H, W, 3) world points seen by the pixel centres of sensor 0 (on z = 0)."""
        v, _ = grid_mesh(self.size, self.side)
        return v.reshape(self.size, self.size, 3).astype(np.float64)

    def normals(self, height, periodic: bool = True) -> np.ndarray:
        """Reference unit normals (H, W, 3) of z = height_scale * h by central differences."""
        return height_normals(
            np.asarray(height, np.float64) * self.height_scale, self.side, periodic
        )

    def shading(self, height, light_pos, intensity=None) -> np.ndarray:
        """Analytic Lambert shading (H, W, 3) of `normals(height)` under the point light
        (independent reference for the renderer)."""
        n = self.normals(height)
        x = self.pixel_points()
        d = np.asarray(light_pos, np.float64) - x
        r2 = np.sum(d * d, -1, keepdims=True)
        l = d / np.sqrt(r2)
        cos = np.maximum(np.sum(n * l, -1, keepdims=True), 0.0)
        inten = self.intensity if intensity is None else intensity
        return self.albedo_linear / np.pi * inten * cos / r2
