"""Cameras and camera rigs.

A `Camera` is a pinhole perspective camera in Mitsuba's convention: `to_world` is the 4x4
camera-to-world matrix (rigid, no scale), the camera looks along its local +z, x points left in
the image... exactly as `mi.ScalarTransform4f().look_at(origin, target, up)` builds it; `fov_deg`
is measured along `fov_axis` ("x" by default, as in Mitsuba).

Rigs are built in the normalised frame of a mesh (centred, inside the unit sphere; see
`framework.mesh.normalize_unit_sphere`): y is up and faces look toward +z. `Camera.unnormalized`
maps a camera back to the input mesh's coordinates (a rigid transform: the uniform scale of the
normalisation only changes the camera distance, not the image).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Optional, Sequence

import numpy as np


def look_at(origin, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """4x4 camera-to-world matrix (float64) with Mitsuba's look_at convention.

    Columns: x = normalize(cross(up, dir)), y = cross(dir, x), z = dir, translation = origin.
    Raises ValueError when `up` is parallel to the viewing direction.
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
    """Perspective camera. `to_world` (4, 4) camera-to-world, `fov_deg` along `fov_axis`."""

    name: str
    to_world: np.ndarray
    fov_deg: float
    width: int
    height: int
    fov_axis: str = "x"
    near_clip: float = 1e-2
    far_clip: float = 1e4
    level: str = ""  # rig level: "part", "closeup", "full", or "" outside a rig

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.to_world)[:3, 3].copy()

    def with_resolution(self, width: int, height: Optional[int] = None) -> "Camera":
        return replace(self, width=int(width), height=int(height if height is not None else width))

    def with_to_world(self, to_world: np.ndarray) -> "Camera":
        return replace(self, to_world=np.asarray(to_world, dtype=np.float64))

    def focal_px(self) -> tuple[float, float]:
        """Focal lengths (fx, fy) in pixels for the pinhole model used by `ray_directions`."""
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
        return replace(self, to_world=m, near_clip=self.near_clip / s, far_clip=self.far_clip / s)

    def as_dict(self) -> dict:
        """Manifest entry (to_world as nested lists)."""
        return {"name": self.name, "to_world": np.asarray(self.to_world).tolist(),
                "fov_deg": float(self.fov_deg), "fov_axis": self.fov_axis,
                "width": int(self.width), "height": int(self.height)}

    @staticmethod
    def from_dict(d: Mapping) -> "Camera":
        """Inverse of `as_dict` (also reads `drlab render` manifest views). Raises ValueError."""
        try:
            m = np.asarray(d["to_world"], dtype=np.float64)
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError("to_world must be a finite 4x4 matrix")
            return Camera(name=str(d.get("name", "camera")), to_world=m,
                          fov_deg=float(d["fov_deg"]), width=int(d["width"]),
                          height=int(d["height"]), fov_axis=str(d.get("fov_axis", "x")))
        except KeyError as exc:
            raise ValueError(f"camera is missing key {exc.args[0]!r}") from None


def spherical_position(radius: float, azimuth: float, elevation: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """LeGO's camera placement: (r cos e cos a, r sin e, r cos e sin a) + center (radians).

    azimuth pi/2 is the front (+z), 0 the left profile (+x), pi the right profile (-x).
    """
    c = np.asarray(center, dtype=np.float64)
    return c + radius * np.array([math.cos(elevation) * math.cos(azimuth), math.sin(elevation),
                                  math.cos(elevation) * math.sin(azimuth)])


def front_rig(res: int = 128, distance: float = 2.5, fov_deg: float = 45.0) -> list[Camera]:
    """One frontal camera on +z looking at the origin."""
    return [Camera("front", look_at((0, 0, distance), (0, 0, 0)), fov_deg, res, res, level="full")]


def orbit_rig(n: int, res: int = 128, distance: float = 2.5, fov_deg: float = 45.0,
              elevation_deg: float = 10.0) -> list[Camera]:
    """`n` cameras evenly spaced in azimuth around the y axis, starting at the front."""
    if n < 1:
        raise ValueError("orbit rig needs at least one view")
    cams = []
    e = math.radians(elevation_deg)
    for i in range(n):
        a = math.pi / 2 + 2 * math.pi * i / n
        cams.append(Camera(f"orbit{i:02d}", look_at(spherical_position(distance, a, e), (0, 0, 0)),
                           fov_deg, res, res, level="full"))
    return cams


# The LeGO pivots in normalised coordinates (reference implementation); a face model may supply
# its own (framework.face_model.FaceModel.pivots).
LEGO_PIVOTS = {"left_eye": (-0.25, 0.2, 0.0), "right_eye": (0.25, 0.2, 0.0),
               "nose": (0.0, 0.0, 0.0), "mouth": (0.0, -0.25, 0.0)}
PART_ORDER = ("left_eye", "right_eye", "nose", "mouth")


@dataclass
class HierarchicalRigConfig:
    """The LeGO hierarchical rig: 4 part views, 3 close-ups, 3 full views.

    Distances are in normalised units (mesh inside the unit sphere). Full and close-up views
    share the directions front / left / right and differ by fov only (close-ups are narrow-fov
    cameras, never film crops: crops break projective gradients). Part views look straight
    along -z at each pivot from `part_distance` in front of it.
    """

    res_part: int = 128
    res_closeup: int = 128
    res_full: int = 128
    distance: float = 2.0
    part_distance: float = 1.2
    fov_full_deg: float = 72.0
    fov_closeup_deg: float = 45.0
    fov_part_deg: float = 18.0
    # per-step jitter (radians), as the reference: azimuth U(-0.05, 0.05), elevation U(-0.5, 0.5)
    jitter_azimuth: float = 0.05
    jitter_elevation: float = 0.5


def hierarchical_rig(pivots: Optional[Mapping[str, Sequence[float]]] = None,
                     cfg: Optional[HierarchicalRigConfig] = None,
                     rng: Optional[np.random.Generator] = None) -> list[Camera]:
    """The 10 LeGO views: part (4), closeup (3), full (3), in that order.

    `pivots`: left_eye, right_eye, nose, mouth (3,) in normalised coordinates (default
    `LEGO_PIVOTS`). With `rng`, every camera is jittered in azimuth and elevation around its
    target (a fresh rig each training step, as in the reference).
    """
    cfg = cfg or HierarchicalRigConfig()
    pivots = dict(LEGO_PIVOTS if pivots is None else pivots)

    def jitter() -> tuple[float, float]:
        if rng is None:
            return 0.0, 0.0
        return (float(rng.uniform(-cfg.jitter_azimuth, cfg.jitter_azimuth)),
                float(rng.uniform(-cfg.jitter_elevation, cfg.jitter_elevation)))

    cams: list[Camera] = []
    for name in PART_ORDER:
        target = np.asarray(pivots[name], dtype=np.float64)
        da, de = jitter()
        pos = spherical_position(cfg.part_distance, math.pi / 2 + da, de, center=target)
        cams.append(Camera(f"part_{name}", look_at(pos, target), cfg.fov_part_deg,
                           cfg.res_part, cfg.res_part, level="part"))
    for level, fov, res in (("closeup", cfg.fov_closeup_deg, cfg.res_closeup),
                            ("full", cfg.fov_full_deg, cfg.res_full)):
        for side, az in (("front", math.pi / 2), ("left", 0.0), ("right", math.pi)):
            da, de = jitter()
            pos = spherical_position(cfg.distance, az + da, de)
            cams.append(Camera(f"{level}_{side}", look_at(pos, (0, 0, 0)), fov, res, res, level=level))
    return cams


def parse_rig(spec: str, res: int, pivots=None) -> list[Camera]:
    """CLI rig names: `front`, `orbit:N`, `hierarchical`. Raises ValueError on anything else."""
    if spec == "front":
        return front_rig(res)
    if spec.startswith("orbit:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"rig {spec!r}: expected orbit:N with an integer N") from None
        if not 1 <= n <= 360:
            raise ValueError(f"rig {spec!r}: N must be between 1 and 360")
        return orbit_rig(n, res)
    if spec == "hierarchical":
        return hierarchical_rig(pivots, HierarchicalRigConfig(res, res, res))
    raise ValueError(f"unknown rig {spec!r} (use front, orbit:N or hierarchical)")
