"""Boundary gradients of coverage passes (`mask`, `segments`) whose primal is the hit fraction
of the batched ray cast, and the torch function that attaches them.

Two estimators of the same boundary term (`RenderSettings.boundary`):

- ``"edge"`` (`edge_gradient.EdgeBoundary`): silhouette and label-border edges sampled directly
  in proportion to their projected length (cost by silhouette length).
- ``"projective"`` (`ProjectiveBoundary`): Mitsuba's `prb_projective` `render_backward` per view
  on emissive copies of the mesh (one emitter for the mask; one sub-mesh per label, three labels
  an RGB render, for segments), no projective forward render paid.

The projective integrator bakes the sensor position into its silhouette kernels as a literal
(`mitsuba/python/ad/projective.py`: `viewpoint = mi.ScalarPoint3f(...)`), so a moved camera would
compile new kernels at every step. `ProjectiveBoundary` therefore keeps every sensor at the
identity pose and moves the MESH into each camera's frame instead (an opaque transform of the
vertices per view): the kernels see the same viewpoint (the origin) whatever the rig.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.geometry.labels import label_groups, split_by_label
from drlab.framework.geometry.normals import vertex_normals
from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera
from drlab.framework.render.edge_gradient import coincident_vertices
from drlab.framework.render.mitsuba_objects import (
    BLACK,
    area_emitter,
    mesh_object,
    sensor_dict,
    sensor_matrix,
)


def projective_integrator(sppp: int) -> dict:
    """`prb_projective` for coverage: one bounce, no continuous or indirect part (an emitter's
    coverage has no interior derivative), `sppp` primary-silhouette samples per pixel."""
    return {"type": "prb_projective", "max_depth": 1, "sppc": 0, "sppi": 0, "sppp": int(sppp)}


#: Mitsuba's seeds are 32-bit; seeds are taken modulo this, so that seed_grad = seed + 1 fits
SEED_MOD = 2**32 - 1


def view_seed(seed: int, view: int) -> int:
    """The sampling seed of view `view` at step seed `seed` (seed_grad is this + 1), for any
    integer seed (a long run's step count, a negative number): modulo `SEED_MOD`."""
    return (int(seed) * 7919 + int(view) * 2 + 1) % SEED_MOD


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


def _framed_sensors(cameras: Sequence[Camera], spp: int) -> dict:
    """Sensors ``cam{i}`` with camera i's film and fov at the identity pose (see module doc)."""
    return {f"cam{i}": sensor_dict(c.with_to_world(np.eye(4)), spp) for i, c in enumerate(cameras)}


def back_face_problem(faces: np.ndarray) -> str:
    """'' for a closed, consistently wound mesh (F, 3); else what lets a camera outside it see
    back faces: open (boundary) edges, or edges whose two faces run the same way."""
    from drlab.framework.render.edge_gradient import edge_topology

    f = np.asarray(faces, np.int64)
    _, edge_faces = edge_topology(f)
    n_open = int((edge_faces[:, 1] < 0).sum())
    he = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    _, counts = np.unique(he, axis=0, return_counts=True)  # a directed edge twice: flipped faces
    n_flipped = int((counts > 1).sum())
    parts = []
    if n_open:
        parts.append(f"{n_open} open (boundary) edges")
    if n_flipped:
        parts.append(f"{n_flipped} edges whose two faces are wound the same way")
    return " and ".join(parts)


def warn_if_back_faces_can_show(faces: np.ndarray) -> None:
    """Warn that boundary="projective" is wrong where back faces are seen: it differentiates an
    emissive copy of the mesh, and Mitsuba's area emitters emit from the front side only, while
    the coverage passes count both sides (an open sphere seen through its opening: AD/FD slopes
    0.44 and 1.36, rim derivatives of the wrong sign; tests/test_render_other_meshes.py)."""
    import warnings

    problem = back_face_problem(faces)
    if problem:
        warnings.warn(
            f'boundary="projective": the mesh has {problem}, so its back faces can be seen, '
            "and the projective path's emissive copy is dark from behind: its gradients are "
            'wrong where they show; boundary="edge" (the default) counts both sides',
            stacklevel=3,
        )


class ProjectiveBoundary:
    """Emissive copies of a mesh whose `backward` returns d(loss)/d(vertices) for a loss
    gradient on the coverage channels of each view, through `prb_projective`.

    Args:
        faces (F, 3), n_vertices N, cameras (perspective), spp, sppp: as `RenderSettings`.
        labels: (N,) vertex labels for `segments` (channels = n_labels), None for the mask.
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_vertices: int,
        cameras: Sequence[Camera],
        spp: int,
        sppp: int,
        labels: Optional[np.ndarray] = None,
        n_labels: int = 0,
    ):
        backend.init()
        import drjit as dr

        mi = backend.mitsuba()
        self._dr, self._mi = dr, mi
        self.faces = np.asarray(faces, np.int64)
        self.n_vertices = int(n_vertices)
        self.segments = labels is not None
        self.channels = int(n_labels) if self.segments else 1
        self._faces_t = torch.as_tensor(self.faces)
        warn_if_back_faces_can_show(self.faces)
        v0 = np.zeros((self.n_vertices, 3), np.float32)
        cams = _framed_sensors(cameras, spp)
        integ = projective_integrator(sppp)
        # (scene, params, [(key, vertex index | "all" | "occluder")], channel per RGB slot)
        self._scenes: list[tuple] = []
        if not self.segments:
            scene = mi.load_dict(
                {
                    "type": "scene",
                    "integrator": integ,
                    "mesh": mesh_object("mesh", v0, self.faces, None, BLACK, area_emitter(1.0)),
                    **cams,
                }
            )
            self._scenes.append((scene, mi.traverse(scene), [("mesh", "all")], [0]))
        else:
            subs = split_by_label(self.faces, labels, n_labels)
            for group in label_groups(self.faces, labels, n_labels):
                objs, keys = {}, []
                for ch, k in enumerate(group):
                    sub = subs[k]
                    objs[sub.name] = mesh_object(
                        sub.name,
                        v0[sub.vertex_index],
                        sub.faces,
                        None,
                        BLACK,
                        area_emitter(np.eye(3)[ch]),
                    )
                    keys.append((sub.name, torch.as_tensor(sub.vertex_index)))
                # The rest of the surface occludes as ONE seamless black mesh pushed inward by
                # a hair: the emitting sub-meshes' borders are then sampled exactly once (two
                # sub-meshes meeting at a seam would count it twice), while the occluder's real
                # silhouettes over a segment still give their gradient.
                objs["occluder"] = mesh_object("occluder", v0, self.faces, None, BLACK, None)
                keys.append(("occluder", "occluder"))
                scene = mi.load_dict({"type": "scene", "integrator": integ, **objs, **cams})
                self._scenes.append((scene, mi.traverse(scene), keys, list(group)))
        self._checked_welding = False
        self.set_cameras(cameras)

    def set_cameras(self, cameras: Sequence[Camera]) -> None:
        """World-to-camera matrices (float64) of the views (the mesh moves, not the sensors)."""
        self._w2c = [np.linalg.inv(sensor_matrix(c)) for c in cameras]

    def camera_state(self) -> list:
        """What `backward` reads of the cameras (as `EdgeBoundary.camera_state`)."""
        return self._w2c

    @contextmanager
    def cameras_of(self, state: list):
        """Within the block, `backward` uses the cameras of `camera_state()`'s `state`."""
        kept, self._w2c = self._w2c, state
        try:
            yield
        finally:
            self._w2c = kept

    def backward(
        self, verts: torch.Tensor, grad: torch.Tensor, seed: int, layout, skip: Sequence[bool]
    ) -> torch.Tensor:
        """Vertex gradient (N, 3) for the coverage gradient `grad` (P, C) (view-major pixels,
        `layout` = per view (first pixel, H, W)); views with `skip[i]` or no gradient are
        skipped.

        Per view the mesh is put into the camera's frame as fresh AD leaves (one per scene
        parameter), `render_backward` fills their gradients, and those are rotated back to
        world space here (an AD graph through the transform would be consumed by the first of
        several backward passes)."""
        dr, mi = self._dr, self._mi
        vt = verts.detach().to(torch.float64)
        if not self._checked_welding:
            self._checked_welding = True
            if coincident_vertices(verts.detach()) is not None:
                warnings.warn(
                    "boundary='projective' on a mesh with coincident vertices (unwelded, e.g. "
                    "a triangle soup from STL): Mitsuba's projective integrator takes each "
                    "copy's edges for open boundaries, and the silhouette gradient comes out up "
                    "to 2x too large; weld the mesh (trimesh's merge_vertices) or use "
                    "boundary='edge', which welds by position",
                    stacklevel=4,
                )
        occ = None
        if self.segments:
            with torch.no_grad():
                n = vertex_normals(vt, self._faces_t.to(vt.device))
                eps = 1e-3 * float((vt.max(0).values - vt.min(0).values).norm())
            occ = vt - eps * n
        grad = grad.reshape(-1, self.channels)
        out = torch.zeros(self.n_vertices, 3, dtype=torch.float64, device=vt.device)
        for i, (st, h, w) in enumerate(layout):
            g = grad[st : st + h * w]
            if skip[i] or not bool(g.abs().max() > 0):
                continue
            A = torch.as_tensor(self._w2c[i], dtype=torch.float64, device=vt.device)
            framed = lambda p: (p @ A[:3, :3].T + A[:3, 3]).to(torch.float32)  # noqa: E731
            vc = framed(vt)
            oc = None if occ is None else framed(occ)
            g_cam = torch.zeros_like(out)
            s = view_seed(seed, i)
            for scene, params, keys, chans in self._scenes:
                img = torch.zeros(h, w, 3, dtype=torch.float32, device=g.device)
                for slot, ch in enumerate(chans):
                    img[..., slot] = g[:, ch].reshape(h, w)
                if not bool(img.abs().max() > 0):
                    continue
                leaves = []
                for name, index in keys:
                    src = oc if index == "occluder" else vc
                    sel = src if isinstance(index, str) else src[index.to(src.device)]
                    leaf = mi.Float(sel.reshape(-1).contiguous())
                    dr.enable_grad(leaf)
                    params[f"{name}.vertex_positions"] = leaf
                    leaves.append((leaf, index))
                params.update()
                scene.integrator().render_backward(
                    scene, params, mi.TensorXf(img.contiguous()), sensor=i, seed=s
                )
                for leaf, index in leaves:
                    gl = dr.grad(leaf)
                    dr.disable_grad(leaf)
                    if dr.width(gl) == 0:
                        continue
                    gt = gl.torch().to(out.device, torch.float64).reshape(-1, 3)
                    if isinstance(index, str):
                        g_cam += gt
                    else:
                        g_cam.index_add_(0, index.to(out.device), gt)
            out += g_cam @ A[:3, :3]  # p_cam = A p + t  =>  dL/dp = A^T dL/dp_cam
        return out.to(verts.dtype)


class CoverageFunction(torch.autograd.Function):
    """Coverage (P, C) with the primal of the ray cast and a boundary gradient.

    apply(verts (N, 3), coverage (P, C), boundary (EdgeBoundary or ProjectiveBoundary),
    layout (per view (first pixel, H, W)), seed) -> coverage (P, C)."""

    @staticmethod
    def forward(ctx, verts, coverage, boundary, layout, seed):
        ctx.boundary, ctx.layout, ctx.seed = boundary, layout, seed
        # the cameras of THIS render: the renderer may render elsewhere before the backward
        ctx.cameras = boundary.camera_state()
        ctx.save_for_backward(verts)
        if isinstance(boundary, ProjectiveBoundary) and not boundary.segments:
            # no silhouette against the background: the mask's gradient is zero there
            ctx.skip = [bool((coverage[st : st + h * w] == 1).all()) for st, h, w in layout]
        else:
            ctx.skip = [False] * len(layout)
        return coverage.clone()

    @staticmethod
    def backward(ctx, grad):
        if torch.is_grad_enabled():  # create_graph=True: the boundary gradient has no graph
            raise RuntimeError(
                "drlab render passes have no second derivatives: the mask / segments boundary "
                "gradient is sampled without a torch graph; differentiate without create_graph"
            )
        (verts,) = ctx.saved_tensors
        b = ctx.boundary
        with backend.torch_single_thread(), b.cameras_of(ctx.cameras):
            if isinstance(b, ProjectiveBoundary):
                gv = b.backward(verts, grad, ctx.seed, ctx.layout, ctx.skip)
            else:
                gv = b.backward(verts, grad, ctx.seed)
        return gv, None, None, None, None
