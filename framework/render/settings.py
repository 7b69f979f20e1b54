"""What a render is asked for: the pass names, sampling settings and point lights."""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: every pass `MeshRenderer` can produce, each an (H, W, C) float32 image per view
PASSES = ("normals", "depth", "mask", "segments", "shaded")
#: channel count per pass (`segments` has one channel per label)
PASS_CHANNELS = {"normals": 3, "depth": 1, "mask": 1, "shaded": 3}
#: estimators of the silhouette (boundary) gradient of `mask` and `segments`
BOUNDARIES = ("edge", "projective")


@dataclass
class PointLight:
    """Isotropic point light: `position` (3,) world units, `intensity` (3,) W/sr (linear RGB)."""

    position: Sequence[float] = (0.0, 2.0, 3.0)
    intensity: Sequence[float] = (10.0, 10.0, 10.0)

    def __post_init__(self):
        # (a negative intensity rendered a negative image, a NaN one NaN pixels, no word)
        p = np.asarray(self.position, np.float64).ravel()
        if p.size != 3 or not np.isfinite(p).all():
            raise ValueError(
                f"PointLight: position must be 3 finite numbers, got {self.position!r}"
            )
        e = np.asarray(self.intensity, np.float64).ravel()
        if e.size not in (1, 3) or not np.isfinite(e).all() or (e < 0).any():
            raise ValueError(
                f"PointLight: intensity must be 1 or 3 finite numbers >= 0 (W/sr), got "
                f"{self.intensity!r}"
            )


def turned_light_positions(lights: Sequence[PointLight], cameras, pivot=(0.0, 0.0, 0.0)):
    """Each light's position (V, L, 3) float64 for each of the V `cameras`, turned with the
    camera about `pivot` (3,): the positions are those the lights have for a camera on +z
    looking at the pivot with +y up (`look_at` convention), and camera i sees them where that
    camera would, rotated by R_i R_ref^T about the pivot. So every view of an orbit is lit
    from the same side relative to itself (a fixed front light leaves the back views dark),
    and a camera on +z (the front rig) sees the lights where they are given."""
    from drlab.framework.render.cameras import look_at

    c = np.asarray(pivot, np.float64).reshape(3)
    ref = look_at(c + np.array([0.0, 0.0, 1.0]), c)[:3, :3]
    p = np.asarray([np.asarray(l.position, np.float64).reshape(3) for l in lights]) - c
    out = []
    for cam in cameras:
        turn = np.asarray(cam.to_world, np.float64)[:3, :3] @ ref.T
        out.append(c + p @ turn.T)
    return np.asarray(out).reshape(len(cameras), len(lights), 3)


@dataclass
class RenderSettings:
    """Sampling settings.

    spp: samples per pixel of every primal pass (box filter).
    boundary: estimator of the silhouette gradient of mask/segments: "edge" (silhouette and
        label-border edges sampled directly, cost by silhouette length) or "projective"
        (Mitsuba's `prb_projective` per view, cost by pixels).
    edge_density: boundary="edge": stratified samples per pixel of projected edge length.
    edge_side_px: boundary="edge": how far (pixels) beside a sampled silhouette point the ray
        that finds what lies beyond the silhouette is cast; geometry closer to the silhouette
        than this is stepped over. Which value matches finite differences depends on the mesh
        and the resolution, so check at yours: on the built-in face (17 % of its silhouette
        samples have geometry beyond them) 1e-4 had moved its boundary gradient by 25 % of its
        norm away from FD at pixel-scale steps (the measurement that chose the default 1e-2),
        while on the README's gradient check (`front_rig(32)`, edge_density 64; probe 57,
        stop 46) 1e-2 sits 3.7 % above FD on growing the face (393.7 against 379.6, 1e-4:
        380.3) and 2-3x off on in-plane shifts, both within 1 % at 128 px. 1e-4 gives the exact
        derivative where the silhouette edges of a surface with sub-pixel creases stack closer
        than 1e-2 px (AD/FD 1.14 -> 1.00, `tests/test_render_other_meshes.py`). Below ~1e-4
        float32 rounding decides the side.
    sppp: boundary="projective": primary-silhouette samples per pixel (1 is the speed/noise
        sweet spot for optimisation; tests that compare with finite differences use more).
    shading_max_depth: path depth of the `shaded` pass (2 = direct light only; 1 would be the
        emitters alone, black: refused).
    spp_grad: samples per pixel of the backward pass of `shaded` (0: same as spp).
    ordered_backward: run the Dr.Jit backward kernels (normals / depth, `shaded`) on one
        thread, so a gradient has the same bits in every run: with several threads, the
        contributions of the samples that meet at one vertex (or texel) are scatter-added in
        the order the threads finish (measured: the built-in face's normals gradient differed
        in the last bits in every run); and the forward of the passes Mitsuba renders into a
        film (`shaded`, `DiffScene`), whose pixels sum their samples by scatter-add (measured:
        1 run in 5 had other last bits in ~1 % of the shaded pixels). False: every thread
        (faster on a many-core machine; no effect on the GPU variant, whose atomics are
        unordered either way, nor on `boundary="projective"`, whose backward is Mitsuba's).
    """

    spp: int = 4
    boundary: str = "edge"
    edge_density: float = 2.0
    edge_side_px: float = 1e-2
    sppp: int = 1
    shading_max_depth: int = 2
    spp_grad: int = 0
    ordered_backward: bool = True

    def __post_init__(self):
        """A ValueError naming the setting out of range (before any scene is built)."""
        # shading_max_depth 1 is emitters only in Mitsuba: an all-black shaded pass
        for key, low in (("spp", 1), ("sppp", 1), ("shading_max_depth", 2), ("spp_grad", 0)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
                raise ValueError(f"RenderSettings.{key}={v!r}: must be an integer >= {low}")
        d = self.edge_density
        if isinstance(d, bool) or not isinstance(d, numbers.Real) or not 0 < d < float("inf"):
            raise ValueError(f"RenderSettings.edge_density={d!r}: must be a number > 0")
        e = self.edge_side_px
        if isinstance(e, bool) or not isinstance(e, numbers.Real) or not 1e-6 <= e <= 0.5:
            raise ValueError(f"RenderSettings.edge_side_px={e!r}: must be a number in [1e-6, 0.5]")
