"""The LeGO hierarchical face scene: 10 views (4 part, 3 close-up, 3 full) of a face mesh given
as torch vertices, rendering normals + differentiable masks (+ depth optionally) in one call.

    scene = HierarchicalFaceScene(fm.faces, fm.n_vertices, fm.pivots,
                                  HierarchicalFaceConfig(res_part=64, res_closeup=64, res_full=64))
    cams = scene.jittered(step)          # per-step jitter, like the reference (azimuth/elevation)
    renders = scene.render(V, seed=step, cameras=cams)   # list of 10 {pass: (H, W, C)}

The rig comes from `framework.cameras.hierarchical_rig`; a scene keeps one `MeshRenderer` per
slot (scenes load once, cameras are re-posed in place), so several meshes (M_T, M_I, D_T(z),
...) can be rendered through the same jittered rig in one step by calling `render` repeatedly,
each in a slot of its own (`render(..., slot=name)`) so that a mesh that does not change keeps
its BVH; `render_many` draws several such meshes through one rig with their rays cast once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np
import torch

from drlab.framework.lab.registry import register_scene
from drlab.framework.render.cameras import Camera
from drlab.framework.render.mesh_renderer import MeshRenderer, render_many
from drlab.framework.render.rigs import HierarchicalRigConfig, hierarchical_rig
from drlab.framework.render.settings import RenderSettings


@dataclass
class HierarchicalFaceConfig:
    res_part: int = 64
    res_closeup: int = 64
    res_full: int = 64
    depth: bool = False
    spp: int = 1
    sppp: int = 1
    jitter: bool = True
    seed: int = 0


@register_scene("hierarchical_face")
class HierarchicalFaceScene:
    def __init__(
        self,
        faces,
        n_vertices: int,
        pivots: Optional[Mapping] = None,
        cfg: Optional[HierarchicalFaceConfig] = None,
    ):
        self.cfg = cfg = cfg or HierarchicalFaceConfig()
        self.pivots = (
            None
            if pivots is None
            else {
                k: np.asarray(torch.as_tensor(v).detach().cpu(), np.float64)
                for k, v in pivots.items()
            }
        )
        self.rig_cfg = HierarchicalRigConfig(cfg.res_part, cfg.res_closeup, cfg.res_full)
        self.cameras = hierarchical_rig(self.pivots, self.rig_cfg)
        self._passes = ["normals", "mask"] + (["depth"] if cfg.depth else [])
        self._faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
        self._n_vertices = int(n_vertices)
        self._renderers: dict = {}
        self.renderer = self._renderer(0)
        self._rng = np.random.default_rng(cfg.seed)

    def _renderer(self, slot) -> MeshRenderer:
        """The renderer of `slot` (built on first use; slot 0 is `self.renderer`)."""
        if slot not in self._renderers:
            self._renderers[slot] = MeshRenderer(
                self._faces,
                self._n_vertices,
                self.cameras,
                passes=self._passes,
                settings=RenderSettings(spp=self.cfg.spp, sppp=self.cfg.sppp),
            )
        return self._renderers[slot]

    @property
    def n_views(self) -> int:
        return len(self.cameras)

    def jittered(self, step: Optional[int] = None) -> list[Camera]:
        """A freshly jittered rig (deterministic per `step` when given)."""
        if not self.cfg.jitter:
            return self.cameras
        rng = np.random.default_rng((self.cfg.seed, int(step))) if step is not None else self._rng
        return hierarchical_rig(self.pivots, self.rig_cfg, rng=rng)

    def render(
        self,
        vertices: torch.Tensor,
        seed: int = 0,
        cameras: Optional[Sequence[Camera]] = None,
        slot=0,
    ) -> list[dict]:
        """10 views of {normals (H,W,3), mask (H,W,1)[, depth (H,W,1)]}; differentiable.

        slot: which of the scene's renderers draws the mesh (any hashable; each holds its own
        copy of the mesh and its BVH, rebuilt only when the vertices it holds change). Meshes
        that alternate through one renderer rebuild its BVH at every call, and again in the
        backward of the boundary gradient; a mesh that stays the same between steps (M_T, M_I
        of a LeGO run) given a slot of its own is built once. The images do not depend on the
        slot."""
        return self._renderer(slot).render(
            vertices, seed=int(seed), cameras=cameras if cameras is not None else self.cameras
        )

    def render_many(
        self,
        meshes: Sequence[tuple],
        seed: int = 0,
        cameras: Optional[Sequence[Camera]] = None,
    ) -> list[list[dict]]:
        """`render` of several meshes through the same rig and seed, one list of 10 view dicts
        per (vertices, slot) pair of `meshes`, with the rays generated once and every mesh's
        hit search in one kernel (`mesh_renderer.render_many`; the images and gradients are
        those of separate `render` calls). Each mesh is differentiable where its vertices
        require grad; slots as in `render` (one per mesh, or meshes evict each other's BVH)."""
        slots = [slot for _, slot in meshes]
        if len(set(slots)) != len(slots):
            raise ValueError(f"render_many: each mesh needs a slot of its own, got {slots}")
        return render_many(
            [self._renderer(slot) for slot in slots],
            [v for v, _ in meshes],
            seed=int(seed),
            cameras=cameras if cameras is not None else self.cameras,
        )
