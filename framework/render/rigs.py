"""Camera rigs: lists of `Camera`s placed in a mesh's normalised frame (centred, inside the unit
sphere; y up, the face looks toward +z). `parse_rig` reads the CLI's rig names."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from drlab.framework.render.cameras import Camera, look_at, spherical_position


def front_rig(res: int = 128, distance: float = 2.5, fov_deg: float = 45.0) -> list[Camera]:
    """One frontal camera on +z looking at the origin."""
    return [Camera("front", look_at((0, 0, distance), (0, 0, 0)), fov_deg, res, res, level="full")]


def orbit_rig(
    n: int,
    res: int = 128,
    distance: float = 2.5,
    fov_deg: float = 45.0,
    elevation_deg: float = 10.0,
) -> list[Camera]:
    """`n` cameras evenly spaced in azimuth around the y axis, starting at the front."""
    if n < 1:
        raise ValueError("orbit rig needs at least one view")
    cams = []
    e = math.radians(elevation_deg)
    for i in range(n):
        a = math.pi / 2 + 2 * math.pi * i / n
        cams.append(
            Camera(
                f"orbit{i:02d}",
                look_at(spherical_position(distance, a, e), (0, 0, 0)),
                fov_deg,
                res,
                res,
                level="full",
            )
        )
    return cams


# The LeGO pivots in normalised coordinates (reference implementation); a face model may supply
# its own (framework.face_model.FaceModel.pivots).
LEGO_PIVOTS = {
    "left_eye": (-0.25, 0.2, 0.0),
    "right_eye": (0.25, 0.2, 0.0),
    "nose": (0.0, 0.0, 0.0),
    "mouth": (0.0, -0.25, 0.0),
}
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


def hierarchical_rig(
    pivots: Optional[Mapping[str, Sequence[float]]] = None,
    cfg: Optional[HierarchicalRigConfig] = None,
    rng: Optional[np.random.Generator] = None,
) -> list[Camera]:
    """The 10 LeGO views: part (4), closeup (3), full (3), in that order.

    `pivots`: left_eye, right_eye, nose, mouth (3,) in normalised coordinates (default
    `LEGO_PIVOTS`). With `rng`, every camera is jittered in azimuth and elevation around its
    target (a fresh rig each training step, as in the reference).
    """
    cfg = cfg or HierarchicalRigConfig()
    pivots = dict(LEGO_PIVOTS if pivots is None else pivots)
    missing = [k for k in LEGO_PIVOTS if k not in pivots]
    if missing:
        raise ValueError(f"hierarchical_rig: pivots lack {missing} (it takes {list(LEGO_PIVOTS)})")

    def jitter() -> tuple[float, float]:
        if rng is None:
            return 0.0, 0.0
        return (
            float(rng.uniform(-cfg.jitter_azimuth, cfg.jitter_azimuth)),
            float(rng.uniform(-cfg.jitter_elevation, cfg.jitter_elevation)),
        )

    cams: list[Camera] = []
    for name in PART_ORDER:
        target = np.asarray(pivots[name], dtype=np.float64)
        da, de = jitter()
        pos = spherical_position(cfg.part_distance, math.pi / 2 + da, de, center=target)
        cams.append(
            Camera(
                f"part_{name}",
                look_at(pos, target),
                cfg.fov_part_deg,
                cfg.res_part,
                cfg.res_part,
                level="part",
            )
        )
    for level, fov, res in (
        ("closeup", cfg.fov_closeup_deg, cfg.res_closeup),
        ("full", cfg.fov_full_deg, cfg.res_full),
    ):
        for side, az in (("front", math.pi / 2), ("left", 0.0), ("right", math.pi)):
            da, de = jitter()
            pos = spherical_position(cfg.distance, az + da, de)
            cams.append(
                Camera(f"{level}_{side}", look_at(pos, (0, 0, 0)), fov, res, res, level=level)
            )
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
