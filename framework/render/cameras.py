"""Cameras: the one camera type of drlab, in Mitsuba's convention.

A `Camera` is a pinhole perspective camera (or an orthographic one) whose `to_world` is the 4x4
camera-to-world matrix (rigid, no scale): the camera looks along its local +z, x points left in
the image, exactly as `mi.ScalarTransform4f().look_at(origin, target, up)` builds it; `fov_deg`
is measured along `fov_axis` ("x" by default, as in Mitsuba). An orthographic camera
(`projection="orthographic"`) sees the rectangle of half extents `ortho_half` (world units)
around its axis instead of a field of view. `framework.render.mitsuba_objects.sensor_dict` is
the one place a Camera becomes a Mitsuba sensor.

`PinholeCamera` is a calibrated measurement camera in OpenCV's convention (intrinsics `K`,
world-to-camera `R`, `t`; principal point anywhere, fx != fy): it casts rays and projects points
(light calibration from mirror-sphere photos), it does not render. `camera_from_dict` reads
either kind from JSON.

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
        # (a zero width was a Dr.Jit size error, a negative one a torch one, fov 0 a division
        # by zero, fov NaN an all-zero render with no word)
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"camera {self.name}: {k} must be a whole number >= 1, got {v!r}")
        if self.projection == "perspective" and not (
            math.isfinite(float(self.fov_deg)) and 0 < float(self.fov_deg) < 180
        ):
            raise ValueError(
                f"camera {self.name}: fov_deg must be in (0, 180) degrees, got {self.fov_deg!r}"
            )
        near, far = float(self.near_clip), float(self.far_clip)
        if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
            raise ValueError(
                f"camera {self.name}: clip planes must satisfy 0 < near_clip < far_clip, got "
                f"{self.near_clip!r} and {self.far_clip!r}"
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

    @property
    def axis(self) -> np.ndarray:
        """Unit viewing direction (3,) in world space (the camera's local +z)."""
        return np.asarray(self.to_world, np.float64)[:3, 2].copy()

    def pixel_solid_angle(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Solid angle (sr) of the pixel centred at film position (px, py) (K,): cos^3 of the
        ray's angle to the axis over fx * fy (a pinhole's pixel of 1 x 1 px)."""
        fx, fy = self.focal_px()
        c = self.ray_directions(px, py) @ self.axis
        return c**3 / (fx * fy)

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
        """Inverse of `as_dict` (also reads `drlab render` manifest views). Raises ValueError
        naming the field: `to_world` 4x4 numbers (whether it is rigid is the reader's check:
        `is_rigid`), `fov_deg` a number in (0, 180), `fov_axis` x or y, `width` / `height`
        positive integers, `projection` perspective or orthographic (`ortho_half` two numbers
        > 0)."""
        try:
            m = _numbers(d["to_world"], (4, 4), "to_world")
            w, h = _pixels(d["width"], "width"), _pixels(d["height"], "height")
            name = str(d.get("name", "camera"))
            projection = d.get("projection", "perspective")
            if projection not in ("perspective", "orthographic"):
                raise ValueError(
                    f"projection must be perspective or orthographic, got {projection!r}"
                )
            if projection == "orthographic":
                hx, hy = _numbers(d["ortho_half"], (2,), "ortho_half")
                if not (hx > 0 and hy > 0):
                    raise ValueError("ortho_half must be two numbers > 0")
                return Camera.orthographic(name, m, hx, hy, w, h)
            fov = _numbers(d["fov_deg"], (), "fov_deg")
            if not 0 < fov < 180:
                raise ValueError(f"fov_deg must be in (0, 180) degrees, got {fov:g}")
            axis = d.get("fov_axis", "x")
            if axis not in ("x", "y"):
                raise ValueError(f"fov_axis must be 'x' or 'y', got {axis!r}")
            return Camera(
                name=name, to_world=m, fov_deg=float(fov), width=w, height=h, fov_axis=axis
            )
        except KeyError as exc:
            raise ValueError(f"camera is missing key {exc.args[0]!r}") from None


#: the largest image side a camera file may give (pixels)
MAX_SIDE = 100_000


def _numbers(x, shape: tuple, what: str):
    """JSON numbers (no strings, booleans or nulls) of `shape` as float64, finite; a float for
    shape ()."""

    def ok(v):
        if isinstance(v, (list, tuple)):
            return all(ok(e) for e in v)
        return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)

    if not ok(x):
        raise ValueError(f"{what} must hold numbers only")
    try:
        a = np.asarray(x, np.float64)
    except (ValueError, OverflowError):
        raise ValueError(
            f"{what} must be a {'x'.join(map(str, shape)) or 'single'} array"
        ) from None
    if a.shape != shape:
        size = "x".join(map(str, shape)) or "one"
        raise ValueError(f"{what} must be {size} numbers, got an array of shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite")
    return float(a) if shape == () else a


def _pixels(v, what: str) -> int:
    """A positive integer image side (an integral JSON number, not a boolean) <= `MAX_SIDE`."""
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float))
        or not math.isfinite(v)
        or int(v) != v
    ):
        raise ValueError(f"{what} must be a positive integer, got {v!r}")
    if not 1 <= v <= MAX_SIDE:
        raise ValueError(f"{what} must be between 1 and {MAX_SIDE} pixels, got {v!r}")
    return int(v)


def _is_rotation(R: np.ndarray, tol: float) -> bool:
    return bool(np.abs(R @ R.T - np.eye(3)).max() <= tol and np.linalg.det(R) > 0)


def is_rigid(to_world: np.ndarray, tol: float = 1e-4) -> bool:
    """Whether a 4x4 matrix is a rotation (orthonormal to `tol`, determinant +1) and a
    translation, last row (0, 0, 0, 1)."""
    m = np.asarray(to_world, np.float64)
    return bool(np.array_equal(m[3], [0, 0, 0, 1]) and _is_rotation(m[:3, :3], tol))


@dataclass(frozen=True)
class PinholeCamera:
    """A calibrated pinhole camera in OpenCV's convention, for measurements (rays, projection).

    `K` (3, 3) intrinsics (fx, fy, skew, principal point cx, cy in pixels), `R` (3, 3) and `t`
    (3,) world-to-camera (x_cam = R x_world + t; camera x right, y down, z forward), `width` x
    `height` pixels. Film coordinates are drlab's: (0, 0) the top-left corner of the image,
    pixel (col, row) centred at (col + 0.5, row + 0.5); OpenCV's pixel coordinates put pixel
    centres at integers, so u = px - 0.5. Lens distortion is not modelled: undistort images
    first (`cv2.undistort`)."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    @property
    def origin(self) -> np.ndarray:
        return -np.asarray(self.R).T @ np.asarray(self.t)

    @property
    def axis(self) -> np.ndarray:
        return np.asarray(self.R)[2].copy()

    def ray_directions(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """World-space unit ray directions (K, 3) through film positions in pixels."""
        uv1 = np.stack(
            [np.asarray(px, np.float64) - 0.5, np.asarray(py, np.float64) - 0.5], -1
        ).reshape(-1, 2)
        uv1 = np.concatenate([uv1, np.ones((len(uv1), 1))], 1)
        d = np.linalg.solve(np.asarray(self.K), uv1.T).T @ np.asarray(self.R)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Film coordinates (K, 2) in pixels of world points (K, 3) (in front of the camera)."""
        p = np.asarray(points, np.float64).reshape(-1, 3) @ np.asarray(self.R).T + self.t
        uv = p @ np.asarray(self.K).T
        return uv[:, :2] / uv[:, 2:] + 0.5

    def pixel_solid_angle(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Solid angle (sr) of the pixel centred at (px, py) (K,): cos^3 of the ray's angle to
        the axis over fx * fy."""
        K = np.asarray(self.K)
        c = self.ray_directions(px, py) @ self.axis
        return c**3 / (K[0, 0] * K[1, 1])

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "K": np.asarray(self.K).tolist(),
            "R": np.asarray(self.R).tolist(),
            "t": np.asarray(self.t).tolist(),
            "width": int(self.width),
            "height": int(self.height),
        }

    @staticmethod
    def from_dict(d: Mapping) -> "PinholeCamera":
        """Read {"K", "R", "t", "width", "height"[, "name"]}. Raises ValueError: K must be upper
        triangular with fx, fy > 0 and last row (0, 0, 1); R a rotation (orthonormal, det +1,
        to 1e-6); everything finite."""
        try:
            K = _numbers(d["K"], (3, 3), "K")
            R = _numbers(d["R"], (3, 3), "R")
            t = _numbers(d["t"], (3,), "t")
            w, h = _pixels(d["width"], "width"), _pixels(d["height"], "height")
        except KeyError as exc:
            raise ValueError(f"camera is missing key {exc.args[0]!r}") from None
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] or K[2, 0] or K[2, 1] or K[2, 2] != 1:
            raise ValueError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if not _is_rotation(R, 1e-6):
            raise ValueError("R must be a rotation (orthonormal, determinant +1)")
        return PinholeCamera(str(d.get("name", "camera")), K, R, t, int(w), int(h))


def camera_from_dict(d: Mapping):
    """A `PinholeCamera` where `d` has "K" (OpenCV intrinsics), else a `Camera`
    (`Camera.from_dict`: to_world, fov_deg...). Raises ValueError."""
    if not isinstance(d, Mapping):
        raise ValueError("a camera must be a JSON object")
    return PinholeCamera.from_dict(d) if "K" in d else Camera.from_dict(d)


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
