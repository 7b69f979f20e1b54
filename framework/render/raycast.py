"""One batched ray cast over every pixel sample of every view: coverage, normals and depth.

Instead of one Mitsuba `aov` render per view, the rays of all views go through ONE Dr.Jit kernel
without AD that finds the triangle each ray hits; a second, small and differentiable Dr.Jit kernel
re-intersects each ray with its triangle (Moller-Trumbore) and interpolates the vertex normals at
the hit. That gives exact interior derivatives of depth (ray fixed, triangle moving) and of the
shading normal (sliding barycentrics included), 3x cheaper forward+backward than differentiating
Mitsuba's surface interactions (measured under the same load).

Samples are laid out view-major, then pixel, then the `spp` samples of a pixel contiguously, so
a pixel's samples reduce with a block sum. Camera constants live in one Dr.Jit array (a table
row per view) and the seed is opaque, so moving cameras or new seeds reuse the compiled kernels.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.geometry.normals import vertex_normals
from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera
from drlab.framework.render.mitsuba_objects import mesh_object
from drlab.framework.render.torch_bridge import bridge


class BatchedRayCast:
    """Coverage, normals and depth of one triangle mesh through many perspective cameras.

    Args:
        faces: (F, 3) int triangle indices; n_vertices: N.
        cameras: the views (resolutions fixed; poses may change through `set_cameras`).
        spp: jittered samples per pixel.
        with_normals_depth: False when only the coverage is wanted (no differentiable kernel).
        ordered_backward: the differentiable kernel's backward on one Dr.Jit thread (the same
            gradient bits in every run; `RenderSettings.ordered_backward`).
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_vertices: int,
        cameras: Sequence[Camera],
        spp: int,
        with_normals_depth: bool = True,
        ordered_backward: bool = True,
    ):
        backend.init()
        import drjit as dr

        mi = backend.mitsuba()
        self._dr, self._mi = dr, mi
        if any(c.is_orthographic for c in cameras):
            raise ValueError("the batched ray cast supports perspective cameras only")
        self.faces = np.asarray(faces, dtype=np.int64)
        self.spp = int(spp)
        self.device = backend.torch_device()
        self.with_normals_depth = with_normals_depth
        self.ordered_backward = bool(ordered_backward)
        v0 = np.zeros((int(n_vertices), 3), np.float32)
        # hit search only (no AD): the differentiable part is a separate kernel. The mesh sits
        # in a shapegroup seen through one identity instance: Mitsuba builds a scene's own BVH at
        # Embree's HIGH quality (spatial splits), a shapegroup's at the default MEDIUM one, with
        # the same hit triangles (tests/test_bridge.py) and a moving mesh's rebuild in 3.3
        # instead of 8.5 ms (the built-in face's 8,112 triangles; a LeGO step rebuilds three).
        # The scene is built in the sibling variant (`backend.geometry_variant`), so that these
        # shapes stay out of the user's own Mitsuba renders' virtual calls; without one, the
        # mesh goes at the top level for the same reason.
        sibling = backend.geometry_variant()
        with mi.variant_context(sibling) if sibling else contextlib.nullcontext():
            mesh = mesh_object("mesh", v0, self.faces, None, {"type": "diffuse"}, None)
            scene = {"type": "scene", "mesh": mesh}
            if sibling:
                group = {"type": "shapegroup", "mesh": mesh}
                instance = {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}}
                scene = {"type": "scene", "group": group, "instance": instance}
            self._scene = mi.load_dict(scene)
            self._params = mi.traverse(self._scene)
        self._positions_key = "group.mesh.vertex_positions" if sibling else "mesh.vertex_positions"
        self._Ray3f = getattr(mi, sibling).Ray3f if sibling else mi.Ray3f  # the scene's own
        self._faces_t = torch.as_tensor(self.faces, device=self.device)
        self.cameras = list(cameras)
        self._build_layout()
        self.set_cameras(self.cameras)
        self._shade = self._make_shading_kernel() if with_normals_depth else None

    # ---------------------------------------------------------------- layout and cameras
    def _build_layout(self) -> None:
        spp = self.spp
        self.layout: list[tuple[int, int, int]] = []  # per view (first pixel, height, width)
        views, pix = [], []
        start = 0
        for i, c in enumerate(self.cameras):
            n = c.width * c.height
            self.layout.append((start, c.height, c.width))
            start += n
            views.append(torch.full((n * spp,), i, dtype=torch.long))
            pix.append(torch.arange(n).repeat_interleave(spp))
        self.n_pixels = start
        self._ray_view = self._mi.UInt32(torch.cat(views).numpy().astype(np.uint32))
        self._ray_pixel = self._mi.UInt32(torch.cat(pix).numpy().astype(np.uint32))
        # global pixel index of every sample (view-major), for per-pixel reductions in torch
        self._sample_pixel = torch.arange(start, device=self.device).repeat_interleave(spp)

    def set_cameras(self, cameras: Sequence[Camera]) -> None:
        """New poses for the views (same count and resolutions). The constants are one Dr.Jit
        array (origin, rotation, focal, size, clip per view), never kernel literals."""
        if len(cameras) != len(self.cameras):
            raise ValueError(f"expected {len(self.cameras)} cameras, got {len(cameras)}")
        rows = []
        for c in cameras:
            m = np.asarray(c.to_world, np.float64)
            fx, fy = c.focal_px()
            rows.append(
                np.concatenate(
                    [
                        m[:3, 3],
                        m[:3, :3].T.ravel(),
                        [fx, fy, c.width, c.height, c.near_clip, c.far_clip],
                    ]
                )
            )
        self.cameras = list(cameras)
        self._cam_table = self._mi.Float(np.asarray(rows, np.float32).ravel())
        self._cam_stride = len(rows[0])

    # ------------------------------------------------------------------------- passes
    def upload(self, verts: torch.Tensor) -> None:
        """Put `verts` (N, 3) into the hit-search scene (BVH rebuilt) unless they are there."""
        last = getattr(self, "_uploaded", None)
        if last is not None and last.shape == verts.shape and torch.equal(last, verts.detach()):
            return
        with torch.no_grad():
            self._params[self._positions_key] = self._mi.Float(
                verts.detach().to(self.device, torch.float32).reshape(-1).contiguous()
            )
            self._params.update()
            self._uploaded = verts.detach().clone()

    def _rays(self, view, px, py):
        """Rays (Dr.Jit) of views `view` (UInt32) through film points (`px`, `py`) in pixels,
        (0, 0) the top-left corner; returns (ray from the camera centre, its distance to the
        near clip plane): Mitsuba's perspective sensor clips at the planes z = near and z = far
        of the camera frame, so along a ray of camera-space direction d both are divided by
        d_z (ray.maxt = far / d_z), and every pass clips where the `shaded` pass does."""
        dr, mi = self._dr, self._mi
        g = lambda k: dr.gather(mi.Float, self._cam_table, view * self._cam_stride + k)  # noqa: E731
        r = [g(3 + k) for k in range(9)]  # R^T row-major = R column-major
        fx, fy, w, h, near, far = (g(12 + k) for k in range(6))
        xc, yc = -(px - 0.5 * w) / fx, -(py - 0.5 * h) / fy
        d = dr.normalize(
            mi.Vector3f(
                r[0] * xc + r[3] * yc + r[6],
                r[1] * xc + r[4] * yc + r[7],
                r[2] * xc + r[5] * yc + r[8],
            )
        )
        per_z = dr.sqrt(dr.fma(xc, xc, dr.fma(yc, yc, 1.0)))  # 1 / d_z, d_z in camera space
        ray = self._Ray3f(mi.Point3f(g(0), g(1), g(2)), d)
        ray.maxt = far * per_z
        return ray, near * per_z

    def _clipped(self, ray, near_t):
        """The part of `ray` beyond the distance `near_t` (Mitsuba 3's rays have no mint: the
        origin moves forward, as in its perspective sensor)."""
        out = self._Ray3f(ray.o + ray.d * near_t, ray.d)
        out.maxt = ray.maxt - near_t
        return out

    def _first_hit(self, ray, near_t, coherent: bool = True):
        """Index of the triangle each ray hits first between the near and far clip planes
        (Int32, -1 for none): what lies before the near plane is clipped away, not a hit that
        blanks the pixel. The rays are cast from the camera centre, and only those whose hit
        lies before the near plane again from it: a cast from the plane for every ray gave
        other hits in the last bits of Embree's arithmetic (a LeGO step's digest changed)."""
        mi, dr = self._mi, self._dr
        pi = self._scene.ray_intersect_preliminary(ray, coherent=coherent)
        too_near = pi.is_valid() & (pi.t <= near_t)
        beyond = self._scene.ray_intersect_preliminary(
            self._clipped(ray, near_t), coherent=coherent, active=too_near
        )
        hit = dr.select(too_near, beyond.is_valid(), pi.is_valid())
        prim = dr.select(too_near, mi.Int32(beyond.prim_index), mi.Int32(pi.prim_index))
        return dr.select(hit, prim, -1)

    def _sample_rays(self, seed: int):
        """Every view's jittered rays for `seed` (Dr.Jit, not evaluated): (ray, near clip)."""
        dr, mi = self._dr, self._mi
        v, p = self._ray_view, self._ray_pixel
        w = dr.gather(mi.Float, self._cam_table, v * self._cam_stride + 14)
        # an opaque seed: a literal would be baked into the kernel and recompile every step
        sampler = mi.PCG32(
            size=dr.width(p), initstate=dr.opaque(mi.UInt64, seed) * 0x9E3779B97F4A7C15 + 1
        )
        # the width at least 1: a packet's lanes past the last ray gather 0, and an integer
        # division by 0 there killed the process (SIGFPE) when W x H x spp was not a multiple
        # of the packet width (8)
        wi = mi.UInt32(dr.maximum(w, 1.0))
        px = mi.Float(p % wi) + sampler.next_float32()
        py = mi.Float(p // wi) + sampler.next_float32()
        return self._rays(v, px, py)

    def shares_rays(self, other: "BatchedRayCast") -> bool:
        """Whether `other` casts the same rays for a seed: the same camera objects (poses set
        by `set_cameras` from one list) and samples per pixel."""
        return (
            self.spp == other.spp
            and len(self.cameras) == len(other.cameras)
            and all(a is b for a, b in zip(self.cameras, other.cameras))
        )

    def hit_search(self, verts: torch.Tensor, seed: int):
        """Generate every view's jittered rays and find the first triangle each one hits.

        One Dr.Jit kernel, no AD. Returns torch tensors: origins (R, 3), unit directions (R, 3)
        and the hit triangle index (R,) (-1 for none), R = pixels x spp."""
        o, d, (prim,) = hit_search_many([self], [verts], seed)
        return o, d, prim

    def first_hit(self, view: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        """Triangle index (M,) long (-1: background) seen through film points `px`, `py` (M,)
        (pixels) of views `view` (M,) long, for the vertices last given to `upload`/`cast`."""
        mi = self._mi
        if view.numel() == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        with torch.no_grad():
            f = lambda t: t.detach().to(self.device, torch.float32).contiguous()  # noqa: E731
            ray, near = self._rays(
                mi.UInt32(mi.Int32(view.to(self.device, torch.int32).contiguous())),
                mi.Float(f(px)),
                mi.Float(f(py)),
            )
            prim = self._first_hit(ray, near)
            return prim.torch().to(self.device).long()

    def first_hits_jit(self, origin, direction, maxt, mint=None):
        """The triangle (Dr.Jit Int32, -1: none) each ray origin + t direction, mint < t < maxt
        (mint: 0 if None), hits first, for the vertices last given to `upload`/`cast`: Dr.Jit
        arrays in and out (Point3f, Vector3f, Float), not evaluated, so the cast becomes part
        of the caller's kernel (the edge-sampled boundary gradient's visibility rays)."""
        mi, dr = self._mi, self._dr
        ray = self._Ray3f(origin, direction)
        ray.maxt = maxt
        if mint is not None:
            return self._first_hit(ray, mint, coherent=False)
        pi = self._scene.ray_intersect_preliminary(ray, coherent=False)
        return dr.select(pi.is_valid(), mi.Int32(pi.prim_index), -1)

    def coverage(
        self, prim: torch.Tensor, face_channel: Optional[torch.Tensor] = None, channels: int = 1
    ) -> torch.Tensor:
        """Per-pixel coverage (P, channels) of the hit triangles `prim` (R,) of `hit_search`:
        the hit fraction of the pixel's samples, split by `face_channel` (F,) long (a channel
        per face, e.g. its label) when given."""
        hit = prim >= 0
        n = self.n_pixels
        if face_channel is None:
            cover = hit.to(torch.float32).reshape(n, self.spp)
            # one sample a pixel (LeGO's renders) is its own mean: a reduction over a dimension
            # of size 1 is still a full pass (0.4 ms for 163,840 pixels)
            return cover if self.spp == 1 else cover.mean(1, keepdim=True)
        ch = face_channel[prim.clamp_min(0)]
        idx = (self._sample_pixel * channels + ch)[hit]
        counts = torch.bincount(idx, minlength=n * channels).to(torch.float32)
        return counts.reshape(n, channels) / self.spp

    def cast(self, verts: torch.Tensor, seed: int, hits: Optional[tuple] = None):
        """(prim (R,), normals (P, 3) or None, depth (P,) or None) of every pixel of every
        view, view-major (P = total pixels, R = P x spp; split per view with `layout`).

        `prim` is each sample's hit triangle (-1: none; see `coverage`); normals and depth are
        differentiable in `verts` (N, 3). hits: this mesh's (origins, directions, prim) from
        `hit_search_many` when already found (else the hit search runs here)."""
        o, d, prim = self.hit_search(verts, seed) if hits is None else hits
        if self._shade is None:
            return prim, None, None
        vn = self._vertex_normals(verts)
        # each vertex's position and normal as one row of 8 floats (x, y, z, 0, nx, ny, nz, 0):
        # a triangle corner is one packet load, and its adjoint one packet scatter-add
        pad = verts.new_zeros(verts.shape[0], 1)
        rows = torch.cat([verts, pad, vn, pad], 1)
        # the rays as planes (x of every ray, then y, then z): `hit_search_many`'s (R, 3) views
        # are transposes of that memory, so this is no copy for them
        o, d = (t.T.contiguous().reshape(-1) for t in (o, d))
        out = self._shade(rows.reshape(-1), o, d, prim.to(torch.int32))
        n = self.n_pixels
        return prim, out[: 3 * n].reshape(n, 3), out[3 * n :]

    def _vertex_normals(self, verts: torch.Tensor) -> torch.Tensor:
        """(N, 3) unit vertex normals of `verts` (N, 3); for vertices without a gradient that
        have not moved since the last call (a fixed mesh seen through new cameras, as LeGO's
        M_T and M_I at every step), the normals of that call."""
        if verts.requires_grad and torch.is_grad_enabled():
            return vertex_normals(verts, self._faces_t)
        memo = getattr(self, "_normals_memo", None)
        if memo is not None and memo[0].shape == verts.shape and torch.equal(memo[0], verts):
            return memo[1]
        with torch.no_grad():
            vn = vertex_normals(verts, self._faces_t)
        self._normals_memo = (verts.detach().clone(), vn)
        return vn

    def split(self, flat: torch.Tensor, channels: int) -> list[torch.Tensor]:
        """Per-view (H, W, channels) images of a view-major (P, channels) or (P,) tensor.

        One `torch.split` (its backward is one concatenation) rather than a slice per view,
        whose backwards would each fill a zero buffer of the whole (P, channels) tensor."""
        parts = torch.split(flat, [h * w for _, h, w in self.layout])
        return [p.reshape(h, w, channels) for p, (_, h, w) in zip(parts, self.layout)]

    def _make_shading_kernel(self):
        dr, mi = self._dr, self._mi
        spp = self.spp
        faces = mi.UInt32(self.faces.astype(np.uint32).ravel())

        # a one-thread backward: its gathers' adjoint scatter-adds every sample's gradient into
        # the vertices (torch_bridge.py). Retraced at every backward, each graph traversed
        # once: Dr.Jit 1.5 crashed (a segmentation fault) in the 4th traversal of a retained
        # graph with these packet gathers, and at interpreter exit when one outlived it
        # (docs/speed.md, stop 39); the backward re-runs the forward kernel (~1 ms a LeGO mesh)
        @functools.partial(bridge, ordered=self.ordered_backward, retrace=True)
        def shade(rows, o, d, prim):
            hit = prim.array >= 0
            f = mi.UInt32(dr.select(hit, prim.array, 0))
            idx = [dr.gather(mi.UInt32, faces, 3 * f + k) for k in range(3)]
            # one packet of 8 floats per corner (`cast`'s rows: position, 0, normal, 0). Its
            # adjoint is one packet scatter-add per corner instead of six scalar ones, each a
            # loop that pre-reduces the lanes of a packet sharing an address: measured, the
            # one-thread backward of a LeGO mesh 12 -> 4 ms (163,840 samples)
            corner = [
                dr.gather(backend.array_xf(f), rows.array, i, shape=(8, dr.width(f))) for i in idx
            ]
            P = [mi.Point3f(c[0], c[1], c[2]) for c in corner]
            N = [mi.Vector3f(c[4], c[5], c[6]) for c in corner]
            # o, d: (3 R,) planes; sample i's components at i, R + i and 2 R + i
            n_rays = dr.width(f)
            i_ray = dr.arange(mi.UInt32, n_rays)
            ro, rd = (
                cls(*(dr.gather(mi.Float, t.array, k * n_rays + i_ray) for k in range(3)))
                for cls, t in ((mi.Point3f, o), (mi.Vector3f, d))
            )
            e1, e2 = P[1] - P[0], P[2] - P[0]
            pvec = dr.cross(rd, e2)
            det = dr.dot(e1, pvec)
            # no absolute epsilon: det scales with the triangle area (meshes at any scale);
            # the hit search found this triangle, so det is 0 only for a degenerate one
            inv = dr.rcp(dr.select(dr.abs(det) > 0, det, 1.0))
            tvec = ro - P[0]
            u = dr.dot(tvec, pvec) * inv
            qvec = dr.cross(tvec, e1)
            v = dr.dot(rd, qvec) * inv
            t = dr.dot(e2, qvec) * inv
            ni = (1 - u - v) * N[0] + u * N[1] + v * N[2]
            # where the corners' normals cancel (a two-sided sheet: a face and its reversed copy
            # over the same vertices) the interpolated normal is 0 and normalising it gave NaN
            # on every such pixel: the hit triangle's own normal, turned toward the camera,
            # stands in (a pixel's samples hit either copy; by winding they would cancel)
            ng = dr.cross(e1, e2)
            ng = dr.select(dr.dot(ng, rd) > 0, -ng, ng)
            nrm = dr.normalize(dr.select(dr.squared_norm(ni) > 1e-12, ni, ng))
            # a pixel's samples: the five per-sample values in one kernel. Each block sum reads
            # an evaluated input, so left to itself every one of them would evaluate its own
            # input, and each of those kernels repeat the gathers and the intersection above
            # (measured: four 655,360-sample kernels of 4-6 ms each at spp 4 against one)
            per_sample = [dr.select(hit, c, 0.0) for c in (nrm.x, nrm.y, nrm.z, t)]
            per_sample.append(dr.select(hit, mi.Float(1.0), mi.Float(0.0)))
            if spp > 1:
                dr.eval(*per_sample)
            nx, ny, nz, dsum, hsum = (dr.block_sum(x, spp) for x in per_sample)
            nn = dr.norm(mi.Vector3f(nx, ny, nz))
            sc = dr.select(nn > 0, dr.rcp(dr.maximum(nn, 1e-12)), 0.0)
            dep = dr.select(hsum > 0, dsum / dr.maximum(hsum, 1.0), 0.0)
            n3 = mi.Vector3f(nx * sc, ny * sc, nz * sc)
            # the normals and the depth in one kernel: the concatenation below would evaluate
            # the normals first and then the depth, repeating everything above for it
            dr.eval(n3, dep)
            return mi.TensorXf(dr.concat([dr.ravel(n3), dep]))

        return shade


def hit_search_many(casters: Sequence[BatchedRayCast], verts: Sequence[torch.Tensor], seed: int):
    """`BatchedRayCast.hit_search` of several meshes, each in its own caster, for one seed.

    The casters must share their rays (`shares_rays`: the same views and spp), so the rays
    are generated once and every mesh's first hits are found in one Dr.Jit kernel instead of
    one ray generation and kernel launch per mesh (a LeGO step casts 5 meshes through one
    rig). The results equal each caster's own `hit_search`, bit for bit
    (tests/test_bridge.py). verts: one (N_k, 3) tensor per caster. Returns (origins (R, 3),
    unit directions (R, 3), [hit triangle (R,) long, -1 for none, per mesh])."""
    first = casters[0]
    if not all(first.shares_rays(c) for c in casters[1:]):
        raise ValueError("hit_search_many: the casters do not share their cameras and spp")
    if len({id(c) for c in casters}) != len(casters):
        raise ValueError("hit_search_many: a caster given twice (it holds one mesh at a time)")
    dr = first._dr
    for c, v in zip(casters, verts):
        c.upload(v)
    with torch.no_grad():
        ray, near = first._sample_rays(seed)
        prims = [c._first_hit(ray, near) for c in casters]
        o, d = ray.o, ray.d
        dr.eval(*prims, o, d)
        to = lambda x: x.torch().to(first.device)  # noqa: E731
        # (R, 3) views of (3, R) planes: stacking the components side by side interleaves them
        # (measured: 2.8 against 0.6 ms for 655,360 rays), and the shading kernel reads planes
        return (
            torch.stack([to(o.x), to(o.y), to(o.z)]).T,
            torch.stack([to(d.x), to(d.y), to(d.z)]).T,
            [to(p).long() for p in prims],
        )
