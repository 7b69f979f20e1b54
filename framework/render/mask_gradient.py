"""The silhouette gradient of a coverage mask from Mitsuba's projective integrator.

The mask's primal is the hit fraction of the batched ray cast (`raycast.BatchedRayCast`); its
derivative is the boundary term only (the coverage of an emissive mesh has no interior
derivative), computed by `prb_projective`'s `render_backward` per view on an emissive copy of
the mesh. No projective forward render is paid. Views whose samples all hit the mesh see no
silhouette against the background and are skipped (their gradient is zero).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera
from drlab.framework.render.mitsuba_objects import (
    BLACK,
    area_emitter,
    mesh_object,
    sensor_matrix,
    sensors,
)


def projective_integrator(sppp: int) -> dict:
    """`prb_projective` for coverage: one bounce, no continuous or indirect part (an emitter's
    coverage has no interior derivative), `sppp` primary-silhouette samples per pixel."""
    return {"type": "prb_projective", "max_depth": 1, "sppc": 0, "sppi": 0, "sppp": int(sppp)}


class ProjectiveMaskGradient:
    """Emissive copy of a mesh seen by `cameras`, whose `backward` returns d(loss)/d(vertices)
    for a loss gradient on the coverage of each view."""

    def __init__(
        self, faces: np.ndarray, n_vertices: int, cameras: Sequence[Camera], spp: int, sppp: int
    ):
        backend.init()
        import drjit as dr

        mi = backend.mitsuba()
        self._dr, self._mi = dr, mi
        v0 = np.zeros((int(n_vertices), 3), np.float32)
        self.scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": projective_integrator(sppp),
                "mesh": mesh_object("mesh", v0, faces, None, BLACK, area_emitter(1.0)),
                **sensors(cameras, spp),
            }
        )
        self.params = mi.traverse(self.scene)

    def backward(
        self, verts: torch.Tensor, grads: Sequence[torch.Tensor], seed: int, skip: Sequence[bool]
    ) -> torch.Tensor:
        """Vertex gradient (N, 3) for per-view coverage gradients `grads` ((H, W) each); views
        with `skip[i]` (no silhouette against the background) or a zero gradient are skipped."""
        dr, mi = self._dr, self._mi
        v = mi.Float(verts.detach().to(torch.float32).reshape(-1).contiguous())
        dr.enable_grad(v)
        self.params["mesh.vertex_positions"] = v
        self.params.update()
        integ = self.scene.integrator()
        for i, g in enumerate(grads):
            if skip[i] or not bool(g.abs().max() > 0):
                continue
            h, w = g.shape
            img = torch.zeros(h, w, 3, dtype=torch.float32, device=g.device)
            img[..., 0] = g  # the mask is the R channel of the emitter render
            s = view_seed(seed, i)
            integ.render_backward(
                self.scene, self.params, mi.TensorXf(img.contiguous()), sensor=i, seed=s
            )
        gv = dr.grad(v)
        out = (
            gv.torch().to(verts.device, verts.dtype).reshape(verts.shape)
            if dr.width(gv)
            else torch.zeros_like(verts)
        )
        dr.disable_grad(v)
        return out

    def set_cameras(self, cameras: Sequence[Camera]) -> None:
        set_sensor_poses(self.params, cameras)


def view_seed(seed: int, view: int) -> int:
    """The sampling seed of view `view` at step seed `seed` (seed_grad is this + 1)."""
    return int(seed) * 7919 + int(view) * 2 + 1


def set_sensor_poses(params, cameras: Sequence[Camera]) -> None:
    """Move sensors ``cam{i}`` of a traversed scene to the cameras' poses, in place. The
    transforms are opaque: literal transforms would be baked into kernels and recompile."""
    import drjit as dr

    mi = backend.mitsuba()
    for i, c in enumerate(cameras):
        t = mi.Transform4f(sensor_matrix(c).tolist())
        dr.make_opaque(t)
        params[f"cam{i}.to_world"] = t
    params.update()


class CoverageFunction(torch.autograd.Function):
    """Coverage (P,) with the primal of the ray cast and the projective boundary gradient.

    apply(verts (N, 3), coverage (P,), gradient (ProjectiveMaskGradient), layout (per view
    (first pixel, H, W)), seed) -> coverage (P,)."""

    @staticmethod
    def forward(ctx, verts, coverage, gradient, layout, seed):
        ctx.gradient, ctx.layout, ctx.seed = gradient, layout, seed
        ctx.save_for_backward(verts)
        ctx.full = [bool((coverage[st : st + h * w] == 1).all()) for st, h, w in layout]
        return coverage.clone()

    @staticmethod
    def backward(ctx, grad):
        (verts,) = ctx.saved_tensors
        grads = [grad[st : st + h * w].reshape(h, w) for st, h, w in ctx.layout]
        return ctx.gradient.backward(verts, grads, ctx.seed, ctx.full), None, None, None, None
