"""Silhouette gradients by edge sampling (Li et al. 2018, "Differentiable Monte Carlo ray tracing
through edge sampling"), for coverage-like passes (`mask`, `segments`) whose primal is the
hit fraction of the batched ray cast (`raycast.BatchedRayCast`).

A pixel value is the box-filtered integral of a piecewise-constant function f over the pixel
(coverage: 1 on the mesh, 0 off it; segments: the one-hot label of the visible face). Inside a
face f is constant, so the derivative of sum_p g_p I_p (g = dL/dI, constant over each pixel) is
the line integral along the image-space discontinuities of f:

    dL/dtheta = integral over edges of  g(x) (f(x - eps n) - f(x + eps n)) (dx/dtheta . n) dl

with n the edge's image-space unit normal (either orientation: the sign is in the jump) and
pixel areas of 1 (film coordinates in pixels). The discontinuities are the projections of

- silhouette edges: interior edges whose two faces face opposite ways w.r.t. the camera,
- mesh boundary edges (one face),
- for `segments`, label borders: edges between faces of different labels (with a face turned
  to the camera, or any on an open mesh),

each visible or not. The jump f(x - eps n) - f(x + eps n) comes from the sampled edge's own
faces (`EdgeBoundary.jumps`): a visibility ray to the edge point (a hidden edge gives 0), the
front face on its own side, and for silhouettes whatever a ray just beyond the edge point meets
on the other side (an occluding contour inside the surface, nose over cheek, gives no mask jump
but a label jump where the labels differ). Reading the jump from two offset rays instead was
60 % off where thin, nearly edge-on faces stack several edges within the offset.

The camera's near and far clip planes bound every pass: an edge through a plane counts with its
part between the planes (`depth_range`), one beyond them not at all, and where a plane cuts
the mesh inside the image the coverage has an outline that is no mesh edge: each face through
the plane contributes its segment in the plane (`cuts`), sampled like an edge, its jump read by
the render's own rays just either side, its motion that of the points where the face's edges
pierce the plane (`cut_backward`).

Per view, the candidate edges are clipped to the image rectangle and sampled by stratified
samples along their total projected length (`density` samples per pixel of length), so the
cost grows with the silhouette length, not with the pixel count. A sample on the projected edge
between vertices a and b at image parameter t moves (to first order) by
(1 - t) da' + t db' with a' = P(a) the perspective projection, which carries the sample's weight
back to the two vertices. Everything per step (vertices, camera poses) enters the Dr.Jit ray
cast as arrays, never as kernel literals (no recompilation when cameras move).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.geometry.indexing import take_rows as take
from drlab.framework.render.cameras import Camera

#: offset (pixels) of the ray that reads what a clip-plane cut shows on its clipped side: small,
#: since a cut near the mesh's contour runs within a fraction of a pixel of the silhouette, and
#: a ray beyond that counted the silhouette's jump again (a sphere cut near its contour depth:
#: AD/FD 1.17-1.43 with both sides read at 1e-2 px)
CUT_SIDE_PX = 1e-4

#: default offset (pixels) of the beyond-the-silhouette ray from a sampled edge point
#: (`RenderSettings.edge_side_px` says what it trades)
SIDE_EPS_PX = 1e-2


def edge_topology(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) and their faces (E, 2) of a triangle mesh (F, 3).

    The second face is -1 for a boundary edge; an edge with more than two faces (non-manifold)
    keeps its first two."""
    f = np.asarray(faces, dtype=np.int64)
    n_f = len(f)
    he = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    he = np.sort(he, axis=1)
    face_of = np.repeat(np.arange(n_f), 3)
    edges, inv = np.unique(he, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    first = np.full(len(edges), -1, np.int64)
    second = np.full(len(edges), -1, np.int64)
    sorted_e = inv[order]
    start = np.searchsorted(sorted_e, np.arange(len(edges)))
    first[:] = face_of[order[start]]
    count = np.bincount(inv, minlength=len(edges))
    has2 = count >= 2
    second[has2] = face_of[order[start[has2] + 1]]
    return edges, np.stack([first, second], 1)


def coincident_vertices(verts: torch.Tensor) -> Optional[torch.Tensor]:
    """(N,) long: each vertex's representative, the lowest index at exactly its position, for
    vertices (N, 3); None when no two vertices coincide (a welded mesh). An unwelded mesh (a
    triangle soup as STL stores it, or vertices split at a UV seam) has two copies of every
    vertex on a seam: by index its edges there have one face each and would all count as
    open boundaries."""
    v = verts.detach()
    _, group = torch.unique(v, dim=0, return_inverse=True)
    n_groups = int(group.max()) + 1 if len(v) else 0
    if n_groups == len(v):
        return None
    index = torch.arange(len(v), device=v.device)
    first = torch.full((n_groups,), len(v), dtype=torch.long, device=v.device)
    return first.scatter_reduce(0, group, index, reduce="amin").index_select(0, group)


class CameraStack:
    """Per-view camera constants as torch tensors on `device`: rotation R (V, 3, 3) (camera to
    world), origin (V, 3), focal fx, fy, width, height, near and far clip (V,) each.

    All of them are views of one (V, 18) float32 `table`, so `at` gathers every constant of
    many samples' views with one `index_select` instead of eight gathers."""

    def __init__(self, cameras: Sequence[Camera], device):
        m = np.stack([np.asarray(c.to_world, np.float64) for c in cameras])
        f = np.array([c.focal_px() for c in cameras], np.float64)
        sizes = np.array([[c.width, c.height, c.near_clip, c.far_clip] for c in cameras])
        table = np.concatenate([m[:, :3, :3].reshape(-1, 9), m[:, :3, 3], f[:, :2], sizes], 1)
        self._set(torch.as_tensor(table, dtype=torch.float32, device=device), rows=False)

    def _set(self, table: torch.Tensor, rows: bool) -> None:
        self.table, self.rows = table, rows  # rows: one row per sample (`at`), not per view
        n = table.shape[0]
        self.R = table[:, :9].reshape(n, 3, 3).contiguous()
        self.o = table[:, 9:12].contiguous()
        self.fx, self.fy, self.w, self.h, self.near, self.far = table[:, 12:18].unbind(1)

    def at(self, view: torch.Tensor) -> "CameraStack":
        """The constants of the views `view` (M,) long, one row per sample (a CameraStack of
        M rows: `project` takes it with view=None)."""
        out = CameraStack.__new__(CameraStack)
        out._set(self.table.index_select(0, view), rows=True)
        return out


def project(points: torch.Tensor, cams: CameraStack, view=None):
    """Camera-space points and film positions (pixels) of world points.

    points (V, N, 3) with the views' stack and view=None (one row of points per view); or
    (M, 3) with `view` (M,) the view of each point, or with the samples' stack `cams.at(view)`
    and view=None. Returns (camera-space points (..., 3), film xy (..., 2))."""
    if view is not None:
        cams = cams.at(view)
    if cams.rows:
        R, o, fx, fy, w, h = cams.R, cams.o, cams.fx, cams.fy, cams.w, cams.h
    else:
        R, o = cams.R[:, None], cams.o[:, None]
        fx, fy, w, h = (a[:, None] for a in (cams.fx, cams.fy, cams.w, cams.h))
    pc = ((points - o)[..., None, :] @ R)[..., 0, :]  # R^T (p - o)
    z = pc[..., 2]
    xy = torch.stack([0.5 * w - fx * pc[..., 0] / z, 0.5 * h - fy * pc[..., 1] / z], -1)
    return pc, xy


def winding_numbers(tri: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Generalised winding numbers (P,) of points (P, 3) w.r.t. the triangles tri (F, 3, 3):
    +-1 inside a closed mesh, 0 outside (the solid angles of Van Oosterom and Strackee, / 4 pi).
    Why: a camera inside a closed head sees its back faces, so "a label border is seen where one
    of its faces faces the camera" dropped every border (segments gradient 0 against FD 532)."""
    a, b, c = (tri[None, :, k].double() - points[:, None].double() for k in range(3))
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    num = (a * torch.cross(b, c, dim=-1)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return (2 * torch.atan2(num, den)).sum(-1) / (4 * np.pi)


def depth_range(za: torch.Tensor, zb: torch.Tensor, near: torch.Tensor, far: torch.Tensor):
    """Parameter range [lo, hi] (K,) of the segments from depth za to zb (K,) (camera-space z
    of a + s (b - a), linear in s) that lies within [near, far]; hi <= lo where none does.
    An end inside the planes keeps exactly 0 (lo) or 1 (hi)."""
    dz = zb - za
    flat = dz == 0
    safe = torch.where(flat, torch.ones_like(dz), dz)
    s_near, s_far = (near - za) / safe, (far - za) / safe
    rising = dz > 0
    lo = torch.where(rising, s_near, s_far).clamp_min(0)
    hi = torch.where(rising, s_far, s_near).clamp_max(1)
    inside_a = (za >= near) & (za <= far)
    inside_b = (zb >= near) & (zb <= far)
    lo = torch.where(inside_a, torch.zeros_like(lo), lo)  # exact ends where nothing is cut
    hi = torch.where(inside_b, torch.ones_like(hi), hi)
    lo = torch.where(flat, torch.where(inside_a, 0.0, 1.0).to(lo), lo)
    hi = torch.where(flat, torch.where(inside_a, 1.0, 0.0).to(hi), hi)
    return lo, hi


def film_directions(cams: CameraStack, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """World directions (M, 3) of the rays through film points (px, py) (M,) in pixels, with
    `cams` a row per point; unnormalised: their camera-space z is 1 (`project`'s inverse)."""
    qx, qy = -(px - 0.5 * cams.w) / cams.fx, -(py - 0.5 * cams.h) / cams.fy
    return (cams.R @ torch.stack([qx, qy, torch.ones_like(qx)], -1)[..., None])[..., 0]


def clip_to_image(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor, h: torch.Tensor):
    """Parameter range [t0, t1] of the segments a + t (b - a) (..., 2) inside [0, w] x [0, h]
    (Liang-Barsky); t1 <= t0 where a segment misses the image."""
    d = b - a
    t0 = torch.zeros_like(a[..., 0])
    t1 = torch.ones_like(a[..., 0])
    for k, size in ((0, w), (1, h)):
        dk = d[..., k]
        safe = torch.where(dk.abs() > 1e-20, dk, torch.full_like(dk, 1e-20))
        lo = (0 - a[..., k]) / safe
        hi = (size - a[..., k]) / safe
        tmin, tmax = torch.minimum(lo, hi), torch.maximum(lo, hi)
        inside = (a[..., k] >= 0) & (a[..., k] <= size)
        flat = dk.abs() <= 1e-20  # parallel to this boundary: all in or all out
        tmin = torch.where(flat, torch.where(inside, 0.0, 2.0), tmin)
        tmax = torch.where(flat, torch.where(inside, 1.0, -1.0), tmax)
        t0, t1 = torch.maximum(t0, tmin), torch.minimum(t1, tmax)
    return t0, t1


class EdgeBoundary:
    """Edge-sampled boundary gradient of coverage channels seen by a `BatchedRayCast`.

    Args:
        caster: the ray caster whose hit fraction is the primal (its scene holds the mesh).
        faces: (F, 3) triangles; n_vertices: N.
        face_channel: (F,) long channel of each face (segments: its label) or None (mask: one
            channel, coverage).
        channels: number of channels C.
        density: edge samples per pixel of projected silhouette length (stratified).
        side_px: offset (pixels) beside a silhouette point of the ray that finds what lies
            beyond it (`RenderSettings.edge_side_px`).
    """

    def __init__(
        self,
        caster,
        faces: np.ndarray,
        n_vertices: int,
        face_channel: Optional[np.ndarray],
        channels: int,
        density: float,
        side_px: float = SIDE_EPS_PX,
    ):
        self.caster = caster
        self.side_px = float(side_px)
        self.device = caster.device
        self.n_vertices = int(n_vertices)
        self.channels = int(channels)
        self.density = float(density)
        self.face_channel = (
            None
            if face_channel is None
            else torch.as_tensor(face_channel, device=self.device).long()
        )
        self._mesh_faces = np.asarray(faces, np.int64)
        self._set_topology(self._mesh_faces)
        # coincident vertices: checked at the first backward; a mesh that has them (`_soup`)
        # is welded by position at every backward (`_weld`), `_rep` the current welding
        self._soup: Optional[bool] = None
        self._rep: Optional[torch.Tensor] = None
        self.set_cameras(caster.cameras)
        self.last_samples = 0  # edge samples drawn by the last backward (diagnostics)

    def _set_topology(self, faces: np.ndarray) -> None:
        """Edges, their faces, boundary and label-border flags of the triangles `faces` (F, 3)
        (the mesh's own, or welded by position: the same faces in the same order)."""
        edges, ef = edge_topology(faces)
        dev = self.device
        self.faces = torch.as_tensor(faces, device=dev)
        self.edges = torch.as_tensor(edges, device=dev)
        self.edge_faces = torch.as_tensor(ef, device=dev)
        self.boundary = self.edge_faces[:, 1] < 0
        self.open_mesh = bool(self.boundary.any())
        if self.face_channel is not None:
            fc = self.face_channel
            f2 = self.edge_faces[:, 1].clamp_min(0)
            self.label_border = (~self.boundary) & (fc[self.edge_faces[:, 0]] != fc[f2])
        else:
            self.label_border = None
        # faces, edges, their faces, face channels, views' first pixels as Dr.Jit arrays
        self._topology_jit = None

    def _weld(self, verts: torch.Tensor) -> Optional[torch.Tensor]:
        """The welding of `verts` (N, 3) for this backward (`coincident_vertices`; None for a
        welded mesh), with the topology set to match. A mesh without coincident vertices at
        its first backward is not checked again (the cost of a sort per step)."""
        if self._soup is False:
            return None
        rep = coincident_vertices(verts)
        self._soup = self._soup or rep is not None
        same = (rep is None) == (self._rep is None) and (rep is None or torch.equal(rep, self._rep))
        if not same:
            welded = self._mesh_faces if rep is None else rep.cpu().numpy()[self._mesh_faces]
            self._set_topology(welded)
            self._rep = rep
        return rep

    def set_cameras(self, cameras: Sequence[Camera]) -> None:
        self.cams = CameraStack(cameras, self.device)

    def camera_state(self) -> "CameraStack":
        """What `backward` reads of the cameras, for `CoverageFunction` to keep with a render:
        its backward must see the cameras of its own forward, not those of a later render
        through the same renderer (a second rig, a target render)."""
        return self.cams

    @contextmanager
    def cameras_of(self, state: "CameraStack"):
        """Within the block, `backward` uses the cameras of `camera_state()`'s `state`."""
        kept, self.cams = self.cams, state
        try:
            yield
        finally:
            self.cams = kept

    # ------------------------------------------------------------------ sampling
    def candidates(self, verts: torch.Tensor):
        """The candidate (view, edge) pairs, sorted by view: view (K,), edge (K,), the range
        lo, hi (K,) of the edge a + s (b - a) that lies between the view's near and far clip
        planes (an edge wholly outside them is no candidate), the projected endpoints a', b'
        (K, 2) in pixels of that part, the clip range t0, t1 (K,) of its part inside the
        image, and that part's length (K,) in pixels."""
        # (every gather is an index_select: framework/geometry/indexing.py says why)
        cams = self.cams
        tri = take(verts, self.faces)  # (F, 3, 3)
        n = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
        # face f faces camera k when n_f . (o_k - p_f) > 0
        front = (cams.o @ n.T) > (n * tri[:, 0]).sum(-1)[None]  # (V, F)
        f1, f2 = self.edge_faces[:, 0], self.edge_faces[:, 1].clamp_min(0)
        fr1, fr2 = front.index_select(1, f1), front.index_select(1, f2)
        cand = self.boundary[None] | (fr1 != fr2)
        if self.label_border is not None:
            if self.open_mesh:
                seen = torch.ones_like(fr1)
            else:  # from inside a closed mesh its faces turn away from the eye and are seen
                inside = winding_numbers(tri, cams.o).abs() > 0.5  # (V,)
                seen = fr1 | fr2 | inside[:, None]
            cand = cand | (self.label_border[None] & seen)
        cv, ce = cand.nonzero(as_tuple=True)
        n_verts = verts.shape[0]
        pc, xy = project(verts[None].expand(len(cams.fx), -1, -1), cams)
        self._depths = pc[..., 2]  # (V, N): `cuts` reads them in the same backward
        e = take(self.edges, ce)
        ia, ib = cv * n_verts + e[:, 0], cv * n_verts + e[:, 1]  # into the (V * N) points
        z = pc[..., 2].reshape(-1)
        lo, hi = depth_range(take(z, ia), take(z, ib), take(cams.near, cv), take(cams.far, cv))
        keep = (hi > lo).nonzero()[:, 0]
        cv, ce, ia, ib, lo, hi = (take(q, keep) for q in (cv, ce, ia, ib, lo, hi))
        xy = xy.reshape(-1, 2)
        a, b = take(xy, ia), take(xy, ib)
        cut = ((lo > 0) | (hi < 1)).nonzero()[:, 0]
        if len(cut):  # edges through a clip plane: the projections of their parts between
            # the planes (a vertex behind the camera has no meaningful projection)
            e = take(self.edges, take(ce, cut))
            va, vb = take(verts, e[:, 0]), take(verts, e[:, 1])
            vc = take(cv, cut)
            _, a_c = project(va + take(lo, cut)[:, None] * (vb - va), cams, view=vc)
            _, b_c = project(va + take(hi, cut)[:, None] * (vb - va), cams, view=vc)
            a, b = a.index_copy(0, cut, a_c), b.index_copy(0, cut, b_c)
        t0, t1 = clip_to_image(a, b, take(cams.w, cv), take(cams.h, cv))
        length = (b - a).norm(dim=-1) * (t1 - t0).clamp_min(0)
        return cv, ce, lo, hi, a, b, t0, t1, length

    def sample(self, verts: torch.Tensor, seed: int):
        """Stratified samples along every view's candidate edges, in proportion to projected
        length. Returns (view (M,), edge (M,), t (M,) image parameter on the edge, weight (M,)
        = the view's total length / its sample count, film xy (M, 2), unit normal (M, 2), the
        edge's part between the clip planes lo, hi (M,), as `candidates`)."""
        cv, ce, lo_e, hi_e, a, b, t0, t1, length = self.candidates(verts)
        k, view, t, weight, x, nrm = self._stratified(cv, a, b, t0, t1, length, seed)
        if k is None:
            z = torch.zeros(0, device=self.device)
            return z.long(), z.long(), z, z, z.reshape(0, 2), z.reshape(0, 2), z, z
        return view, take(ce, k), t, weight, x, nrm, take(lo_e, k), take(hi_e, k)

    def _stratified(self, cv, a, b, t0, t1, length, seed: int):
        """Stratified samples along segments a' b' (K, 2) of views cv (K,) sorted by view, each
        clipped to [t0, t1] (K,) with that part's pixel `length` (K,), `density` per pixel of a
        view's total length. Returns (segment index k (M,), view (M,), t (M,) on a' b', weight
        (M,), film xy (M, 2), unit normal (M, 2)); k is None when there is no sample."""
        n_views = len(self.cams.fx)
        dev = self.device
        length = length.double()
        lam = torch.zeros(n_views, dtype=torch.float64, device=dev).index_add(0, cv, length)
        counts = torch.ceil(lam * self.density).long()
        total = int(counts.sum())
        if total == 0:
            return None, None, None, None, None, None
        ends = torch.cumsum(counts, 0)
        view = torch.searchsorted(ends, torch.arange(total, device=dev), right=True)
        first = ends - counts
        j = torch.arange(total, device=dev) - take(first, view)
        g = torch.Generator(device=dev).manual_seed(int(seed) * 2654435761 % (2**61) + 17)
        xi = torch.rand(total, generator=g, device=dev, dtype=torch.float64)
        offs = torch.cumsum(lam, 0) - lam
        counts_v, lam_v = take(counts, view).double(), take(lam, view)
        u = take(offs, view) + (j.double() + xi) / counts_v * lam_v
        cum = torch.cumsum(length, 0)  # the pairs are sorted by view
        k = torch.searchsorted(cum, u, right=True)
        # keep each sample inside its own view's pairs (round-off at the view boundaries)
        per_view = torch.bincount(cv, minlength=n_views)
        lo = torch.cumsum(per_view, 0) - per_view
        lo_v = take(lo, view)
        k = torch.minimum(torch.maximum(k, lo_v), lo_v + take(per_view, view) - 1)
        le = take(length, k)
        s = ((u - (take(cum, k) - le)) / le.clamp_min(1e-30)).clamp(0, 1)
        t0k, t1k = take(t0, k), take(t1, k)
        t = (t0k.double() + s * (t1k - t0k).double()).float()
        pa, pb = take(a, k), take(b, k)
        x = pa + t[:, None] * (pb - pa)
        d = pb - pa
        nrm = torch.stack([-d[:, 1], d[:, 0]], -1)
        nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-20)
        weight = (lam_v / counts_v).float()
        return k, view, t, weight, x, nrm

    # ------------------------------------------------------------------ clip-plane cuts
    def cuts(self, verts: torch.Tensor, z: Optional[torch.Tensor] = None):
        """Where a view's near or far clip plane cuts the mesh: per (view, face) whose corners lie
        on both sides of a plane, the segment of the face in that plane, an outline of the
        coverage that is no mesh edge. z (V, N): the vertices' camera depths per view, if known
        (`candidates` keeps them). Returns None when no plane cuts the mesh, else (view (K,),
        face (K,), lone corner i0 and the other two i1, i2 (K,) vertex indices (the cut runs
        from edge i0-i1 to edge i0-i2), a corner on the kept side (between the planes) (K,),
        the plane's depth (K,), the cut's projection a', b' (K, 2) in pixels, its clip range
        t0, t1 (K,) in the image and that part's length)."""
        cams = self.cams
        if z is None:
            z = project(verts[None].expand(len(cams.fx), -1, -1), cams)[0][..., 2]  # (V, N)
        rows = []
        for plane, keep_beyond in ((cams.near, True), (cams.far, False)):
            beyond = z > plane[:, None]
            if bool(beyond.all()) or not bool(beyond.any()):
                continue
            corner = beyond[:, self.faces]  # (V, F, 3)
            n_beyond = corner.sum(-1)
            cv, cf = ((n_beyond == 1) | (n_beyond == 2)).nonzero(as_tuple=True)
            if not len(cv):
                continue
            cs = corner[cv, cf]  # (K, 3)
            lone_beyond = n_beyond[cv, cf] == 1  # else the lone corner is the one before it
            lone = (cs == lone_beyond[:, None]).to(torch.int8).argmax(-1)
            tri = take(self.faces, cf)
            pick = lambda d: tri.gather(1, ((lone + d) % 3)[:, None])[:, 0]  # noqa: E731
            i0, i1, i2 = pick(0), pick(1), pick(2)
            # the lone corner is kept where it lies on the planes' side: beyond the near plane,
            # before the far one
            kept = torch.where(lone_beyond == keep_beyond, i0, i1)
            rows.append((cv, cf, i0, i1, i2, kept, take(plane, cv)))
        if not rows:
            return None
        cv, cf, i0, i1, i2, ik, c = (torch.cat(q) for q in zip(*rows))
        order = torch.argsort(cv, stable=True)  # sorted by view, as `_stratified` needs
        cv, cf, i0, i1, i2, ik, c = (take(q, order) for q in (cv, cf, i0, i1, i2, ik, c))
        cams_k = cams.at(cv)
        e1, e2 = self._cut_ends(verts, i0, i1, i2, c, cams_k)
        a, b = project(e1, cams_k)[1], project(e2, cams_k)[1]
        t0, t1 = clip_to_image(a, b, take(cams.w, cv), take(cams.h, cv))
        length = (b - a).norm(dim=-1) * (t1 - t0).clamp_min(0)
        return cv, cf, i0, i1, i2, ik, c, a, b, t0, t1, length

    @staticmethod
    def _cut_ends(verts, i0, i1, i2, c, cams):
        """World positions (K, 3) of the cut's two ends: the points of edges i0-i1 and i0-i2 at
        camera depth c (K,), as functions of verts (N, 3) (differentiable: they slide along
        the edges as the vertices move); cams: the views' stack, a row per cut."""
        p0, p1, p2 = (take(verts, i) for i in (i0, i1, i2))
        z0, z1, z2 = (project(p, cams)[0][:, 2] for p in (p0, p1, p2))
        e1 = p0 + ((c - z0) / (z1 - z0))[:, None] * (p1 - p0)
        e2 = p0 + ((c - z0) / (z2 - z0))[:, None] * (p2 - p0)
        return e1, e2

    def _film_hits(self, cams, px, py, upto: Optional[torch.Tensor] = None):
        """The triangle (M,) long (-1: none) the render sees through film points (px, py) (M,)
        of `cams` (a row per point: the cameras of the render being differentiated, not the
        caster's latest), between the near and far planes; with `upto` (M, 3) world points,
        the first hit on the way from the eye to each, short of it (a visibility ray)."""
        c = self.caster
        mi = c._mi
        d = film_directions(cams, px, py)
        per_z = d.norm(dim=-1)  # |d| with d's camera-space z 1: distance per unit of depth
        u = d / per_z[:, None]
        maxt = cams.far * per_z
        if upto is not None:
            maxt = torch.minimum(maxt, (upto - cams.o).norm(dim=-1) * (1 - 1e-5))

        def arr(t, kind):
            t = t.detach().to(self.device, torch.float32)
            return kind(*(mi.Float(t[:, k].contiguous()) for k in range(3)))

        prim = c.first_hits_jit(
            arr(cams.o, mi.Point3f),
            arr(u, mi.Vector3f),
            mi.Float(maxt.float().contiguous()),
            mi.Float((cams.near * per_z).float().contiguous()),
        )
        return prim.torch().to(self.device).long()

    def cut_backward(self, verts_d, grad: torch.Tensor, seed: int, z=None):
        """The clip-plane cuts' share of d(loss)/d(vertices) (N, 3), None when no plane cuts the
        mesh: samples along the cuts as along edges. A sample's jump comes from its own face
        on the kept side (when nothing hides the cut point; else the occluder) against what the
        render's ray sees just beside it on the clipped side (`CUT_SIDE_PX`); its motion is the
        cut's as the vertices move (its ends slide along the face's edges, in the plane).
        z: `cuts`'s."""
        found = self.cuts(verts_d, z)
        if found is None:
            return None
        cv, cf, i0, i1, i2, ik, c, a, b, t0, t1, length = found
        seed_c = int(seed) * 7 + 3  # samples of their own: the edges' stay as they were
        k, view, t, weight, x, nrm = self._stratified(cv, a, b, t0, t1, length, seed_c)
        if k is None:
            return None
        cams = self.cams.at(view)
        face, kept = take(cf, k), take(ik, k)
        e1, e2 = self._cut_ends(verts_d, take(i0, k), take(i1, k), take(i2, k), take(c, k), cams)
        point = e1 + t[:, None] * (e2 - e1)  # both ends at one depth: image t is 3D t
        # the kept side, by the plane through the eye and the cut (as `jumps` tells sides)
        m = torch.cross(e1 - cams.o, e2 - cams.o, dim=-1)
        d_plus = film_directions(cams, x[:, 0] + nrm[:, 0], x[:, 1] + nrm[:, 1])
        s_keep = torch.sign((m * (take(verts_d, kept) - cams.o)).sum(-1)) * torch.sign(
            (m * d_plus).sum(-1)
        )
        eps = CUT_SIDE_PX
        clipped = self._film_hits(
            cams, x[:, 0] - s_keep * eps * nrm[:, 0], x[:, 1] - s_keep * eps * nrm[:, 1]
        )
        hidden = self._film_hits(cams, x[:, 0], x[:, 1], upto=point)
        visible = (hidden < 0) | (hidden == face)

        g = grad.detach().to(self.device, torch.float32).reshape(-1, self.channels)
        starts = torch.as_tensor([st for st, _, _ in self.caster.layout], device=self.device)
        w, h = cams.w.long(), cams.h.long()
        ix = torch.minimum(torch.floor(x[:, 0]).long().clamp_min(0), w - 1)
        iy = torch.minimum(torch.floor(x[:, 1]).long().clamp_min(0), h - 1)
        pix = take(starts, view) + iy * w + ix

        def value(prim):  # g of the channel of triangle prim at the sample's pixel (0: none)
            ch = (
                torch.zeros_like(prim)
                if self.face_channel is None
                else take(self.face_channel, prim.clamp_min(0))
            )
            val = g[pix, ch]
            return torch.where(prim >= 0, val, torch.zeros_like(val))

        # a hidden cut shows its occluder on both sides (no jump), not nothing on the kept one
        v_kept = torch.where(visible, value(face), value(hidden))
        v_clip = value(clipped)
        # (g f)(x - eps n) - (g f)(x + eps n): the kept side is +n where s_keep > 0
        jump = torch.where(s_keep > 0, v_clip - v_kept, v_kept - v_clip)
        coef = torch.where(s_keep != 0, weight * jump, torch.zeros_like(weight))
        keep = (coef != 0).nonzero()[:, 0]
        if not len(keep):
            return torch.zeros_like(verts_d)
        k, view, t, coef, nrm = (take(q, keep) for q in (k, view, t, coef, nrm))
        with torch.enable_grad():
            v = verts_d.clone().requires_grad_(True)
            cams_k = self.cams.at(view)
            e1, e2 = self._cut_ends(v, take(i0, k), take(i1, k), take(i2, k), take(c, k), cams_k)
            pa, pb = project(e1, cams_k)[1], project(e2, cams_k)[1]
            xs = (1 - t)[:, None] * pa + t[:, None] * pb
            (gv,) = torch.autograd.grad((coef[:, None] * nrm * xs).sum(), v)
        return gv

    def jumps(self, verts, view, edge, t, x, nrm, grad: torch.Tensor, lo=None, hi=None):
        """(g f)(x - eps n) - (g f)(x + eps n) (M,) at the samples, g the pixel gradient (P, C)
        at the sample's pixel, from the faces of the sampled edge (exact for sub-pixel slivers,
        where offset side rays would straddle several edges):

        - the edge point must be visible: a ray from the camera to it hits nothing but the
          edge's own two faces on the way;
        - a silhouette or boundary edge shows its front face (a boundary edge: its face) on the
          side where that face's third vertex projects, and on the other side whatever a ray
          just beside the edge meets beyond the edge point;
        - a label border between two faces that both face the same way shows each face's
          channel on its own side.

        verts (N, 3), view / edge (M,) long, t (M,), x and nrm (M, 2), lo / hi (M,) the part
        of the edge between the clip planes (None: all of it), as `sample` returns them.
        One Dr.Jit kernel, its two ray casts included: per sample it is a few hundred flops
        and gathers, which as torch operations were ~300 launches over the M samples (7 of a
        mesh's 16 ms of boundary backward at a LeGO step, measured). No scatter, so its result
        does not depend on the thread count."""
        c = self.caster
        mi, dr = c._mi, c._dr
        Float, UInt, Int = mi.Float, mi.UInt32, mi.Int32

        def f32(a):
            return Float(a.detach().to(self.device, torch.float32).reshape(-1).contiguous())

        def i32(a):
            return Int(a.detach().to(self.device, torch.int32).reshape(-1).contiguous())

        if self._topology_jit is None:  # fixed: converted once
            fc = None if self.face_channel is None else i32(self.face_channel)
            starts = i32(torch.as_tensor([st for st, _, _ in c.layout], device=self.device))
            self._topology_jit = (
                i32(self.faces),
                i32(self.edges),
                i32(self.edge_faces),
                fc,
                starts,
            )
        faces_b, edges_b, ef_b, fc_b, starts = self._topology_jit
        verts_b, table, grad_b = f32(verts), f32(self.cams.table), f32(grad)
        v, e = UInt(i32(view)), UInt(i32(edge))
        tt, xx, xy, nx, ny = f32(t), f32(x[:, 0]), f32(x[:, 1]), f32(nrm[:, 0]), f32(nrm[:, 1])
        lo_b = f32(torch.zeros_like(t) if lo is None else lo)
        hi_b = f32(torch.ones_like(t) if hi is None else hi)

        n = self.cams.table.shape[1]  # a `CameraStack` row per view
        cam = [dr.gather(Float, table, v * n + k) for k in range(n)]
        R, o = cam[:9], mi.Point3f(cam[9], cam[10], cam[11])
        fx, fy, w, h, near, far = cam[12], cam[13], cam[14], cam[15], cam[16], cam[17]

        def point(i):
            i = UInt(i)
            return mi.Point3f(*(dr.gather(Float, verts_b, 3 * i + k) for k in range(3)))

        def project_jit(p):  # camera space R^T (p - o) and film xy (pixels), as `project`
            q = p - o
            pc = [q.x * R[j] + q.y * R[3 + j] + q.z * R[6 + j] for j in range(3)]
            return pc, (0.5 * w - fx * pc[0] / pc[2], 0.5 * h - fy * pc[1] / pc[2])

        def corner(f, k):
            return dr.gather(Int, faces_b, 3 * UInt(f) + k)

        ea, eb = dr.gather(Int, edges_b, 2 * e), dr.gather(Int, edges_b, 2 * e + 1)
        va, vb = point(ea), point(eb)
        # the edge's part between the clip planes (the whole edge keeps its own bits)
        va, vb = (
            dr.select(lo_b == 0, va, va + lo_b * (vb - va)),
            dr.select(hi_b == 1, vb, va + hi_b * (vb - va)),
        )
        pca, _ = project_jit(va)
        pcb, _ = project_jit(vb)
        za, zb = pca[2], pcb[2]
        s3 = tt * za / ((1 - tt) * zb + tt * za)  # perspective-correct parameter in 3D
        p3 = va + s3 * (vb - va)
        dvec = p3 - o
        dist = dr.norm(dvec)
        f1, f2 = dr.gather(Int, ef_b, 2 * e), dr.gather(Int, ef_b, 2 * e + 1)
        bnd = f2 < 0
        f2c = dr.maximum(f2, 0)

        def facing(f):
            a, b, cc = (point(corner(f, k)) for k in range(3))
            return dr.dot(dr.cross(b - a, cc - a), o - a) > 0

        def sign(u):
            return dr.select(u > 0, Float(1.0), dr.select(u < 0, Float(-1.0), Float(0.0)))

        def film_ray(px, py):  # world direction (unnormalised) of the ray through film (px, py)
            qx, qy = -(px - 0.5 * w) / fx, -(py - 0.5 * h) / fy
            rows = (R[3 * i] * qx + R[3 * i + 1] * qy + R[3 * i + 2] for i in range(3))
            return mi.Vector3f(*rows)

        # the plane through the eye and the edge: a face lies on the image's +n side of the
        # projected edge when its third vertex and the ray through x + n are on one side of it.
        # Tested in 3D, not by projecting that vertex: one behind the camera projects mirrored
        # (a floor running under the camera got a wrong-signed silhouette gradient)
        m_edge = dr.cross(va - o, vb - o)
        s_plus = sign(dr.dot(m_edge, film_ray(xx + nx, xy + ny)))

        def side(f):  # +1 where face f lies on the +n side of the projected edge
            opp = corner(f, 0) + corner(f, 1) + corner(f, 2) - ea - eb
            return sign(dr.dot(m_edge, point(opp) - o)) * s_plus

        fr1, fr2 = facing(f1), facing(f2c)
        sil = bnd | (fr1 != fr2)
        ff = dr.select(bnd | fr1, f1, f2c)  # the face seen at a silhouette
        s_ff, s_1 = side(ff), side(f1)

        # the visibility of the edge point (the edge's own faces do not occlude it), and what
        # lies beyond it just off the edge on the side away from its face
        ox, oy = xx - s_ff * self.side_px * nx, xy - s_ff * self.side_px * ny
        d_out = dr.normalize(film_ray(ox, oy))
        start = dist * (1 + 1e-4)

        def per_z(u):  # 1 / (u's camera-space z): the clip planes' distances along u
            return dr.rcp(u.x * R[2] + u.y * R[5] + u.z * R[8])

        # as the render's rays: nothing before the near plane occludes, nothing past the far
        u = dvec / dist
        prim = c.first_hits_jit(o, u, dist * (1 - 1e-5), mint=near * per_z(u))
        prim_b = c.first_hits_jit(o + d_out * start, d_out, far * per_z(d_out) - start)
        visible = (prim < 0) | (prim == f1) | (prim == f2)

        wi, hi = Int(w), Int(h)
        ix = dr.minimum(dr.maximum(Int(dr.floor(xx)), 0), wi - 1)
        iy = dr.minimum(dr.maximum(Int(dr.floor(xy)), 0), hi - 1)
        pix = UInt(dr.gather(Int, starts, v) + iy * wi + ix)
        C = self.channels

        def gval(face, hit=None):
            if fc_b is None:
                g = dr.gather(Float, grad_b, pix * C)
            else:
                ch = dr.gather(Int, fc_b, UInt(dr.maximum(face, 0)))
                g = dr.gather(Float, grad_b, pix * C + UInt(ch))
            return g if hit is None else dr.select(hit, g, 0.0)

        g_face, g_behind = gval(ff), gval(prim_b, prim_b >= 0)
        g_1, g_2 = gval(f1), gval(f2c)
        plus = dr.select(sil, dr.select(s_ff > 0, g_face, g_behind), dr.select(s_1 > 0, g_1, g_2))
        minus = dr.select(sil, dr.select(s_ff > 0, g_behind, g_face), dr.select(s_1 > 0, g_2, g_1))
        ok = visible & dr.select(sil, s_ff != 0, s_1 != 0)
        out = dr.select(ok, minus - plus, 0.0)
        dr.eval(out)
        return out.torch().to(self.device)

    # ------------------------------------------------------------------ backward
    def backward(self, verts: torch.Tensor, grad: torch.Tensor, seed: int) -> torch.Tensor:
        """d(loss)/d(vertices) (N, 3) for the loss gradient `grad` (P, C) on the coverage
        channels of every pixel (view-major, the caster's layout)."""
        verts_d = verts.detach().to(self.device, torch.float32)
        self.caster.upload(verts_d)
        rep = self._weld(verts_d)
        grad = grad.detach().to(self.device, torch.float32).reshape(-1, self.channels)
        with torch.no_grad():
            view, edge, t, weight, x, nrm, lo, hi = self.sample(verts_d, seed)
            self.last_samples = int(view.numel())
            g_cut = self.cut_backward(verts_d, grad, seed, z=self._depths)
            if view.numel() == 0:
                g = torch.zeros_like(verts_d) if g_cut is None else g_cut
                return self._unweld(g, rep).to(verts.dtype)
            jump = self.jumps(verts_d, view, edge, t, x, nrm, grad, lo, hi)
            coef = weight * jump
            keep = (coef != 0).nonzero()[:, 0]
            view, edge, t, coef, nrm, lo, hi = (
                take(q, keep) for q in (view, edge, t, coef, nrm, lo, hi)
            )
            cams = self.cams.at(view)
            e = take(self.edges, edge)
        # first-order motion of the sampled points: (1 - t) P(a) + t P(b), along n, with a and b
        # the ends of the edge's part between the clip planes: points of the edge's line at
        # fixed parameters lo, hi (their sliding along it moves no sample across the line)
        with torch.enable_grad():
            v = verts_d.clone().requires_grad_(True)
            va, vb = take(v, e[:, 0]), take(v, e[:, 1])
            a3 = torch.where((lo == 0)[:, None], va, va + lo[:, None] * (vb - va))
            b3 = torch.where((hi == 1)[:, None], vb, va + hi[:, None] * (vb - va))
            _, pa = project(a3, cams)
            _, pb = project(b3, cams)
            xs = (1 - t)[:, None] * pa + t[:, None] * pb
            (g,) = torch.autograd.grad((coef[:, None] * nrm * xs).sum(), v)
        if g_cut is not None:  # where a clip plane cuts the mesh
            g = g + g_cut
        return self._unweld(g, rep).to(verts.dtype)

    @staticmethod
    def _unweld(g: torch.Tensor, rep: Optional[torch.Tensor]) -> torch.Tensor:
        """A welded point's gradient (N, 3), shared equally by its copies (`_weld`)."""
        if rep is None:
            return g
        share = torch.bincount(rep, minlength=len(rep)).index_select(0, rep)
        return g.index_select(0, rep) / share[:, None].to(g.dtype)
