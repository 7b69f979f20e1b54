"""Cameras: the one camera type of drlab, in Mitsuba's convention.

A `Camera` is a pinhole perspective camera (or an orthographic one) whose `to_world` is the 4x4
camera-to-world matrix (rigid, no scale): the camera looks along its local +z, x points left in
the image, exactly as `mi.ScalarTransform4f().look_at(origin, target, up)` builds it; `fov_deg`
is measured along `fov_axis` ("x" by default, as in Mitsuba). An orthographic camera
(`projection="orthographic"`) sees the rectangle of half extents `ortho_half` (world units)
around its axis instead of a field of view. `framework.render.mitsuba_objects.sensor_dict` is
the one place a Camera becomes a Mitsuba sensor.

`Camera.unnormalized` maps a camera placed in a mesh's normalised frame (centred, inside the
unit sphere; `framework.geometry.mesh.normalize_unit_sphere`) back to the input mesh's
coordinates (a rigid transform: the uniform scale only changes the camera distance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping, Optional

import numpy as np


def look_at(origin, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """4x4 camera-to-world matrix (float64) with Mitsuba's look_at convention.

    Columns: x = normalize(cross(up, dir)), y = cross(dir, x), z = dir, translation = origin.
    `up` defaults to +y (faces: y up); pass (0, 0, 1) for z-up set-ups (skin patches, light
    rigs). Raises ValueError when `up` is parallel to the viewing direction.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(target, dtype=np.float64) - o
    n = np.linalg.norm(d)
    if n == 0:
        raise ValueError("look_at: origin and target coincide")
    d /= n
    x = np.cross(np.asarray(up, dtype=np.float64), d)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, d, o
    return m


@dataclass(frozen=True)
class Camera:
    """Camera with `to_world` (4, 4) camera-to-world (rigid), `width` x `height` pixels.

    Perspective (default): `fov_deg` along `fov_axis`. Orthographic: `ortho_half` = (half
    width, half height) in world units of the film rectangle (`fov_deg` unused)."""

    name: str
    to_world: np.ndarray
    fov_deg: float
    width: int
    height: int
    fov_axis: str = "x"
    near_clip: float = 1e-2
    far_clip: float = 1e4
    level: str = ""  # rig level: "part", "closeup", "full", or "" outside a rig
    projection: str = "perspective"  # or "orthographic"
    ortho_half: tuple = (1.0, 1.0)

    def __post_init__(self):
        if self.projection not in ("perspective", "orthographic"):
            raise ValueError(
                f"camera {self.name}: projection must be perspective or orthographic, "
                f"got {self.projection!r}"
            )

    @staticmethod
    def orthographic(
        name: str,
        to_world: np.ndarray,
        half_width: float,
        half_height: float,
        width: int,
        height: int,
        **kw,
    ) -> "Camera":
        """Orthographic camera seeing [-half_width, half_width] x [-half_height, half_height]
        (world units) of its image plane."""
        return Camera(
            name,
            np.asarray(to_world, np.float64),
            0.0,
            int(width),
            int(height),
            projection="orthographic",
            ortho_half=(float(half_width), float(half_height)),
            **kw,
        )

    @property
    def is_orthographic(self) -> bool:
        return self.projection == "orthographic"

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.to_world)[:3, 3].copy()

    def with_resolution(self, width: int, height: Optional[int] = None) -> "Camera":
        return replace(self, width=int(width), height=int(height if height is not None else width))

    def with_to_world(self, to_world: np.ndarray) -> "Camera":
        return replace(self, to_world=np.asarray(to_world, dtype=np.float64))

    def focal_px(self) -> tuple[float, float]:
        """Focal lengths (fx, fy) in pixels for the pinhole model used by `ray_directions`."""
        if self.is_orthographic:
            raise ValueError(f"camera {self.name}: an orthographic camera has no focal length")
        if self.fov_axis == "x":
            fx = 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)
            return fx, fx
        if self.fov_axis == "y":
            fy = 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2)
            return fy, fy
        raise ValueError(f"fov_axis must be 'x' or 'y', got {self.fov_axis!r}")

    def ray_directions(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """World-space unit ray directions (K, 3) through film positions in pixels.

        `px`, `py` (K,): continuous film coordinates, (0, 0) the top-left corner. Mitsuba's
        image x runs along -camera_x (its look_at frame has x = up x dir, pointing left).
        """
        fx, fy = self.focal_px()
        x = -(np.asarray(px) - 0.5 * self.width) / fx
        y = -(np.asarray(py) - 0.5 * self.height) / fy
        d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        d = d_cam @ np.asarray(self.to_world)[:3, :3].T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Film coordinates (K, 2) in pixels of world points (K, 3) (in front of the camera)."""
        w2c = np.linalg.inv(np.asarray(self.to_world))
        p = np.asarray(points, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
        if self.is_orthographic:
            hx, hy = self.ortho_half
            return np.stack(
                [0.5 * self.width * (1 - p[:, 0] / hx), 0.5 * self.height * (1 - p[:, 1] / hy)],
                axis=-1,
            )
        fx, fy = self.focal_px()
        px = 0.5 * self.width - fx * p[:, 0] / p[:, 2]
        py = 0.5 * self.height - fy * p[:, 1] / p[:, 2]
        return np.stack([px, py], axis=-1)

    def unnormalized(self, normalization) -> "Camera":
        """The same view of the input mesh, for a camera placed in the normalised frame.

        `normalization` has `center` (3,) and `scale` (normalised = scale * (p - center)). The
        image is unchanged; clip planes scale with the distance.
        """
        m = np.array(self.to_world, dtype=np.float64)
        s = float(normalization.scale)
        m[:3, 3] = np.asarray(normalization.center, dtype=np.float64) + m[:3, 3] / s
        half = tuple(h / s for h in self.ortho_half)
        return replace(
            self,
            to_world=m,
            near_clip=self.near_clip / s,
            far_clip=self.far_clip / s,
            ortho_half=half,
        )

    def as_dict(self) -> dict:
        """Manifest entry (to_world as nested lists)."""
        d = {
            "name": self.name,
            "to_world": np.asarray(self.to_world).tolist(),
            "fov_deg": float(self.fov_deg),
            "fov_axis": self.fov_axis,
            "width": int(self.width),
            "height": int(self.height),
        }
        if self.is_orthographic:
            d.update(projection=self.projection, ortho_half=list(self.ortho_half))
        return d

    @staticmethod
    def from_dict(d: Mapping) -> "Camera":
        """Inverse of `as_dict` (also reads `drlab render` manifest views). Raises ValueError."""
        try:
            m = np.asarray(d["to_world"], dtype=np.float64)
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError("to_world must be a finite 4x4 matrix")
            if d.get("projection", "perspective") == "orthographic":
                hx, hy = (float(x) for x in d["ortho_half"])
                return Camera.orthographic(
                    str(d.get("name", "camera")), m, hx, hy, int(d["width"]), int(d["height"])
                )
            return Camera(
                name=str(d.get("name", "camera")),
                to_world=m,
                fov_deg=float(d["fov_deg"]),
                width=int(d["width"]),
                height=int(d["height"]),
                fov_axis=str(d.get("fov_axis", "x")),
            )
        except KeyError as exc:
            raise ValueError(f"camera is missing key {exc.args[0]!r}") from None


def spherical_position(
    radius: float, azimuth: float, elevation: float, center=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """LeGO's camera placement: (r cos e cos a, r sin e, r cos e sin a) + center (radians).

    azimuth pi/2 is the front (+z), 0 the left profile (+x), pi the right profile (-x).
    """
    c = np.asarray(center, dtype=np.float64)
    return c + radius * np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.sin(elevation),
            math.cos(elevation) * math.sin(azimuth),
        ]
    )
