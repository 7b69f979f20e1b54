"""Capture rig for light calibration (seed section A): two mirror spheres beside the skin
patch, two witness cameras, and a small spherical area emitter standing in for the point light.

A point light has no visible reflection in a perfect mirror, so the light is rendered as a
sphere emitter of small radius; its centre is the "point light position" to estimate.
Coordinates: the patch lies in the z = 0 plane centred at the origin, +z towards the light.

    rig = LightRig()                       # defaults below
    imgs = rig.render(light_pos=[0.3, 0.4, 2.0])   # list of (H, W, 3) float32 linear images
    rig.cameras, rig.spheres               # Cameras and sphere dicts (runs.wrinkles.lightcal)
    rig.rig_dict()                         # the RIG.json of `drlab wrinkles lights`
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from drlab.framework.lab.registry import register_scene
from drlab.framework.render.backend import init
from drlab.framework.render.cameras import Camera, look_at
from drlab.framework.render.mitsuba_objects import BLACK, area_emitter, rgb, sensors


@register_scene("light_rig")
@dataclass
class LightRig:
    spheres: list = field(
        default_factory=lambda: [
            {"center": [-0.6, 0.0, 0.2], "radius": 0.2},
            {"center": [0.6, 0.0, 0.2], "radius": 0.2},
        ]
    )
    camera_origins: list = field(default_factory=lambda: [[-0.7, -2.6, 2.0], [0.7, -2.6, 2.0]])
    camera_target: Sequence[float] = (0.0, 0.0, 0.2)
    fov_deg: float = 30.0
    width: int = 800
    height: int = 480
    emitter_radius: float = 0.08
    emitter_radiance: float = 50.0
    patch_size: float = 0.6
    with_patch: bool = True
    spp: int = 8

    def __post_init__(self):
        init()
        import mitsuba as mi

        self._mi = mi
        # z is up in the patch frame
        self.cameras = [
            Camera(
                f"witness{k}",
                look_at(o, self.camera_target, up=(0, 0, 1)),
                float(self.fov_deg),
                int(self.width),
                int(self.height),
            )
            for k, o in enumerate(self.camera_origins)
        ]
        self._scene = None

    def rig_dict(self) -> dict:
        """The rig as `drlab wrinkles lights --rig` reads it: {"cameras", "spheres"}."""
        return {
            "cameras": [c.as_dict() for c in self.cameras],
            "spheres": [
                {"center": [float(v) for v in s["center"]], "radius": float(s["radius"])}
                for s in self.spheres
            ],
        }

    def scene_dict(self, light_pos) -> dict:
        mi = self._mi
        d = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 2},
            **sensors(self.cameras, self.spp),
        }
        for k, s in enumerate(self.spheres):
            d[f"mirror{k}"] = {
                "type": "sphere",
                "center": list(map(float, s["center"])),
                "radius": float(s["radius"]),
                "bsdf": {"type": "conductor", "material": "none"},
            }
        d["light"] = {
            "type": "sphere",
            "center": [0.0, 0.0, 0.0],
            "radius": 1.0,
            "to_world": self._light_transform(light_pos),
            "emitter": area_emitter(self.emitter_radiance),
            "bsdf": BLACK,
        }
        if self.with_patch:
            d["patch"] = {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().scale(
                    [self.patch_size / 2, self.patch_size / 2, 1.0]
                ),
                "bsdf": {"type": "diffuse", "reflectance": rgb([0.45, 0.3, 0.25])},
            }
        return d

    def _light_transform(self, p):
        mi = self._mi
        p = [float(v) for v in np.asarray(p, dtype=np.float64).reshape(3)]
        return mi.ScalarTransform4f().translate(p) @ mi.ScalarTransform4f().scale(
            self.emitter_radius
        )

    def render(self, light_pos, spp: Optional[int] = None, seed: int = 0) -> list:
        """Linear RGB images (one per witness camera) with the emitter centred at `light_pos`.
        The scene is loaded once; later calls only move the emitter."""
        mi = self._mi
        if self._scene is None:
            self._scene = mi.load_dict(self.scene_dict(light_pos))
            self._params = mi.traverse(self._scene)
        else:
            self._params["light.to_world"] = mi.Transform4f(self._light_transform(light_pos).matrix)
            self._params.update()
        spp = spp or self.spp
        return [
            np.array(
                mi.render(self._scene, sensor=k, spp=spp, seed=seed + 7919 * k), dtype=np.float32
            )
            for k in range(len(self.cameras))
        ]
