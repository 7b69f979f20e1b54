"""The torch <-> Mitsuba render bridge.

One differentiable call from torch tensors (vertex positions (N, 3), bump / albedo textures,
light and material scalars) to torch images, per view and per pass. Gradients flow back to torch
through `dr.wrap`. Scenes are loaded once and updated in place, so steps after the first compile
no kernels and do not grow memory.

Passes (each an (H, W, C) float32 image per view):
- `normals`  (C=3): world-space unit shading normals, averaged over the pixel's hits and
  renormalised; 0 on background. Interior gradients.
- `depth`    (C=1): ray distance from the camera centre to the first hit, in the mesh's units,
  averaged over the pixel's hits; 0 on background. Interior gradients.
- `mask`     (C=1): pixel coverage in [0, 1] (hit fraction of the batched ray cast). Its
  gradient is the silhouette boundary term, computed by Mitsuba's projective integrator
  (`prb_projective` `render_backward`) on an emissive copy of the mesh; no projective forward
  render is paid.
- `segments` (C=L): one coverage channel per vertex label, occlusion-correct (all segments
  occlude each other), with boundary gradients at silhouettes AND at segment borders (each label
  is its own sub-mesh, so borders are mesh boundaries the projective integrator samples).
- `shaded`   (C=3): linear radiance under the scene's point lights (diffuse BSDF, optional
  albedo texture and bump map), path traced with `prb` (interior gradients).

`normals` and `depth` for all views come from ONE batched ray cast over every view's rays
instead of one `aov` render per view: a Dr.Jit kernel without AD finds the triangle each ray
hits, and a small differentiable Dr.Jit kernel re-intersects the ray with that triangle and
interpolates vertex normals (3x faster forward+backward than differentiating Mitsuba's surface
interactions, measured under the same load).
`mask` and `segments` loop over views (the projective integrator cannot batch sensors: the batch
sensor and film crops give zero silhouette gradients).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

import numpy as np
import torch

from . import backend
from .cameras import Camera

PASSES = ("normals", "depth", "mask", "segments", "shaded")
PASS_CHANNELS = {"normals": 3, "depth": 1, "mask": 1, "shaded": 3}


@dataclass
class PointLight:
    """Isotropic point light: `position` (3,) world units, `intensity` (3,) W/sr (linear RGB)."""

    position: Sequence[float] = (0.0, 2.0, 3.0)
    intensity: Sequence[float] = (10.0, 10.0, 10.0)


@dataclass
class RenderSettings:
    """Sampling settings.

    spp: samples per pixel of every primal pass (box filter).
    sppp: projective-integrator samples per pixel for the silhouette gradient of mask/segments
        (1 is the speed/noise sweet spot for optimisation; tests that compare with finite
        differences use more).
    shading_max_depth: path depth of the `shaded` pass (2 = direct light only).
    spp_grad: samples per pixel of the backward pass of `shaded` (0: same as spp).
    """

    spp: int = 4
    sppp: int = 1
    shading_max_depth: int = 2
    spp_grad: int = 0


def _mi():
    return backend.mitsuba()


def _mesh_object(name: str, vertices: np.ndarray, faces: np.ndarray, uvs: Optional[np.ndarray],
                 bsdf: Optional[dict], emitter: Optional[dict]):
    """A Mitsuba mesh built from arrays (vertex normals on: they are recomputed, differentiably,
    whenever positions change)."""
    import drjit as dr
    mi = _mi()
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(name, int(len(vertices)), int(len(faces)), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=uvs is not None)
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(mi.Point3f(np.ascontiguousarray(np.asarray(vertices, np.float32).T)))
    p["faces"] = dr.ravel(mi.Vector3u(np.ascontiguousarray(np.asarray(faces, np.uint32).T)))
    if uvs is not None:
        p["vertex_texcoords"] = dr.ravel(mi.Point2f(np.ascontiguousarray(np.asarray(uvs, np.float32).T)))
    p.update()
    return mesh


def _sensor_dict(cam: Camera, spp: int) -> dict:
    mi = _mi()
    return {"type": "perspective", "fov": float(cam.fov_deg), "fov_axis": cam.fov_axis,
            "near_clip": float(cam.near_clip), "far_clip": float(cam.far_clip),
            "to_world": mi.ScalarTransform4f(np.asarray(cam.to_world, dtype=np.float64).tolist()),
            "film": {"type": "hdrfilm", "width": int(cam.width), "height": int(cam.height),
                     "rfilter": {"type": "box"}, "sample_border": True, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": int(spp)}}


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (N, 3) of a triangle mesh; differentiable."""
    tri = verts[faces]
    fn = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1)
    n = torch.zeros_like(verts).index_add(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


def face_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Label of each face (F,): the majority label of its three vertices (the first vertex's on a
    three-way tie), so every face belongs to exactly one segment."""
    lab = np.asarray(vertex_labels)[np.asarray(faces)]
    a, b, c = lab[:, 0], lab[:, 1], lab[:, 2]
    return np.where((b == c) & (a != b), b, a)


def label_groups(faces: np.ndarray, vertex_labels: np.ndarray, n_labels: int, size: int = 3) -> list[list[int]]:
    """Greedy grouping of the labels that own faces into sets of <= `size` pairwise NON-adjacent
    labels (no shared vertex), so each set renders in one pass (one RGB channel per label)
    without seams between two emitting sub-meshes."""
    faces = np.asarray(faces)
    fl = face_labels(vertex_labels, faces)
    present = [k for k in range(n_labels) if (fl == k).any()]
    touch = np.zeros((n_labels, int(faces.max()) + 1), bool)
    for k in present:
        touch[k, np.unique(faces[fl == k])] = True
    adjacent = (touch.astype(np.int32) @ touch.T.astype(np.int32)) > 0
    groups: list[list[int]] = []
    for k in sorted(present, key=lambda k: -adjacent[k].sum()):
        for g in groups:
            if len(g) < size and not any(adjacent[k, j] for j in g):
                g.append(k)
                break
        else:
            groups.append([k])
    return groups


@dataclass
class _SubMesh:
    name: str
    vertex_index: np.ndarray   # (n,) indices into the full vertex array
    faces: np.ndarray          # (f, 3) re-indexed


def split_by_label(faces: np.ndarray, vertex_labels: np.ndarray, n_labels: int) -> list[Optional[_SubMesh]]:
    """One sub-mesh per label (None for labels without faces). Vertices on borders are duplicated."""
    fl = face_labels(vertex_labels, faces)
    out: list[Optional[_SubMesh]] = []
    for k in range(n_labels):
        fk = np.asarray(faces)[fl == k]
        if len(fk) == 0:
            out.append(None)
            continue
        used, inv = np.unique(fk.ravel(), return_inverse=True)
        out.append(_SubMesh(f"seg{k}", used.astype(np.int64), inv.reshape(-1, 3).astype(np.int64)))
    return out


class MeshRenderer:
    """Differentiable multi-view, multi-pass renderer of one triangle mesh (fixed topology).

    Build once per (topology, camera count, passes), call `render` every step. Cameras may be
    moved between calls (`render(..., cameras=new_cams)` with the same resolutions): the sensor
    transforms are updated in place.

    Args:
        faces: (F, 3) int triangle indices.
        n_vertices: N.
        cameras: views; resolution may differ per view.
        passes: subset of `PASSES`.
        labels: (N,) int vertex labels in [0, L), required for `segments`.
        label_names: L names (channel names of `segments`).
        uvs: (N, 2) texture coordinates, required for textures (`bump`, `albedo_texture`).
        lights: point lights of the `shaded` pass.
        albedo: constant diffuse albedo (linear RGB) when no albedo texture is given.
        bump_shape: (H, W) of the bump map (enables bump mapping in `shaded`); bump_scale its
            strength (Mitsuba `bumpmap` scale).
        albedo_shape: (H, W) of an RGB albedo texture (enables it).
        settings: `RenderSettings`.
    """

    def __init__(self, faces, n_vertices: int, cameras: Sequence[Camera], passes: Sequence[str],
                 labels=None, label_names: Sequence[str] = (), uvs=None,
                 lights: Sequence[PointLight] = (PointLight(),), albedo=(0.5, 0.5, 0.5),
                 bump_shape: Optional[tuple[int, int]] = None, bump_scale: float = 1.0,
                 albedo_shape: Optional[tuple[int, int]] = None,
                 settings: Optional[RenderSettings] = None):
        unknown = [p for p in passes if p not in PASSES]
        if unknown:
            raise ValueError(f"unknown pass(es) {unknown}; available: {', '.join(PASSES)}")
        if not passes:
            raise ValueError("no pass requested")
        if not cameras:
            raise ValueError("no camera given")
        backend.init()
        import drjit as dr
        mi = _mi()
        self._dr, self._mi = dr, mi
        self.faces = np.asarray(faces, dtype=np.int64)
        self.n_vertices = int(n_vertices)
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= self.n_vertices):
            raise ValueError("face index out of range")
        self.cameras = list(cameras)
        self.passes = tuple(dict.fromkeys(passes))
        self.settings = settings or RenderSettings()
        self.label_names = tuple(label_names)
        self.lights = list(lights)
        self.device = backend.torch_device()
        if "segments" in self.passes:
            if labels is None or not self.label_names:
                raise ValueError("the segments pass needs per-vertex labels and label names")
            self.labels = np.asarray(labels, dtype=np.int64)
            if self.labels.shape != (self.n_vertices,):
                raise ValueError(f"labels must have shape ({self.n_vertices},), got {self.labels.shape}")
        self.uvs = None if uvs is None else np.asarray(uvs, dtype=np.float32)
        self.bump_shape = tuple(bump_shape) if bump_shape else None
        self.albedo_shape = tuple(albedo_shape) if albedo_shape else None
        if (self.bump_shape or self.albedo_shape) and self.uvs is None:
            raise ValueError("textures need per-vertex uvs")
        v0 = np.zeros((self.n_vertices, 3), np.float32)
        spp = self.settings.spp
        sensors = {f"cam{i}": _sensor_dict(c, spp) for i, c in enumerate(self.cameras)}
        self._scenes: dict[str, object] = {}
        self._vertex_keys: dict[str, list[tuple[str, Optional[np.ndarray]]]] = {}

        # the mask alone is a geometry-pass product (hit fraction) with a projective backward
        self._mask_alone = "mask" in self.passes and "segments" not in self.passes
        need_geo = any(p in self.passes for p in ("normals", "depth")) or self._mask_alone
        if need_geo:
            # hit search only (no AD): the differentiable part is evaluated in torch
            self._geo_scene = mi.load_dict({"type": "scene", "mesh": _mesh_object(
                "mesh", v0, self.faces, None, {"type": "diffuse"}, None)})
            self._geo_params = mi.traverse(self._geo_scene)
            self._faces_t = torch.as_tensor(self.faces, device=self.device)
            self._build_ray_batch()
            self._geo_fn = self._make_geo_fn()

        proj = {"type": "prb_projective", "max_depth": 1, "sppc": 0, "sppi": 0,
                "sppp": int(self.settings.sppp)}
        black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
        if "segments" in self.passes:
            subs = split_by_label(self.faces, self.labels, len(self.label_names))
            self._segment_groups = []  # (scene name, [label indices], one RGB channel each)
            for gi, group in enumerate(label_groups(self.faces, self.labels, len(self.label_names))):
                objs, keys = {}, []
                for ch, k in enumerate(group):
                    rgb = [0.0, 0.0, 0.0]
                    rgb[ch] = 1.0
                    sub = subs[k]
                    objs[sub.name] = _mesh_object(sub.name, v0[sub.vertex_index], sub.faces, None, black,
                                                  {"type": "area", "radiance": {"type": "rgb", "value": rgb}})
                    keys.append((f"{sub.name}.vertex_positions", sub.vertex_index))
                # The rest of the surface occludes as ONE seamless black mesh pushed inward by a
                # hair: the emitting sub-meshes' borders are then sampled exactly once (two
                # sub-meshes meeting at a seam would count it twice), while the occluder's real
                # silhouettes over a segment still give their gradient.
                objs["occluder"] = _mesh_object("occluder", v0, self.faces, None, black, None)
                keys.append(("occluder.vertex_positions", "occluder"))
                name = f"seg{gi}"
                self._scenes[name] = mi.load_dict({"type": "scene", "integrator": proj, **objs, **sensors})
                self._vertex_keys[name] = keys
                self._segment_groups.append((name, list(group)))
        elif "mask" in self.passes:
            # used for the BACKWARD only (see _MaskFunction): the coverage itself comes from the
            # batched ray cast, so no projective forward render is paid
            self._mask_scene = mi.load_dict({"type": "scene", "integrator": proj, "mesh": _mesh_object(
                "mesh", v0, self.faces, None, black, {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}),
                **sensors})
            self._mask_params = mi.traverse(self._mask_scene)

        self._texture_keys: dict[str, str] = {}
        if "shaded" in self.passes:
            refl = {"type": "rgb", "value": [float(a) for a in np.broadcast_to(albedo, 3)]}
            if self.albedo_shape:
                refl = {"type": "bitmap", "data": mi.TensorXf(np.full((*self.albedo_shape, 3), 0.5, np.float32)),
                        "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"}
            bsdf = {"type": "diffuse", "reflectance": refl}
            if self.bump_shape:
                bsdf = {"type": "bumpmap", "scale": float(bump_scale), "bsdf": bsdf,
                        "texture": {"type": "bitmap", "data": mi.TensorXf(np.zeros((*self.bump_shape, 1), np.float32)),
                                    "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"}}
            lights = {f"light{i}": {"type": "point", "position": [float(x) for x in l.position],
                                    "intensity": {"type": "rgb", "value": [float(x) for x in np.broadcast_to(l.intensity, 3)]}}
                      for i, l in enumerate(self.lights)}
            self._scenes["shaded"] = mi.load_dict({
                "type": "scene", "integrator": {"type": "prb", "max_depth": int(self.settings.shading_max_depth)},
                "mesh": _mesh_object("mesh", v0, self.faces, self.uvs, bsdf, None), **lights, **sensors})
            self._vertex_keys["shaded"] = [("mesh.vertex_positions", None)]
            keys = mi.traverse(self._scenes["shaded"]).keys()
            if self.bump_shape:
                self._texture_keys["bump"] = "mesh.bsdf.nested_texture.data"
            if self.albedo_shape:
                self._texture_keys["albedo_texture"] = next(
                    k for k in keys if k.startswith("mesh.bsdf") and k.endswith("reflectance.data"))
            for i in range(len(self.lights)):
                self._texture_keys[f"light{i}"] = f"light{i}.intensity.value"
        self._params = {name: mi.traverse(s) for name, s in self._scenes.items()}
        self._fn = self._make_wrapped() if self._scenes else None

    # ------------------------------------------------------------------ batched ray cast
    def _build_ray_batch(self) -> None:
        """Static per-sample (view, pixel) indices of the batched normals/depth ray cast.

        Samples are laid out view-major, then pixel, then the `spp` samples of a pixel
        contiguously, so a pixel's samples reduce with a reshape."""
        spp = self.settings.spp
        self._geo_layout = []
        views, pix = [], []
        start = 0
        for i, c in enumerate(self.cameras):
            n = c.width * c.height
            self._geo_layout.append((start, c.height, c.width))
            start += n
            views.append(torch.full((n * spp,), i, dtype=torch.long))
            pix.append(torch.arange(n).repeat_interleave(spp))
        self._n_geo_pixels = start
        self._ray_view_dr = self._mi.UInt32(torch.cat(views).numpy().astype(np.uint32))
        self._ray_pixel_dr = self._mi.UInt32(torch.cat(pix).numpy().astype(np.uint32))
        self._set_camera_table()

    def _set_camera_table(self) -> None:
        """Per-view camera constants (origin, rotation, focal, size, clip) as one Dr.Jit array."""
        mi = self._mi
        rows = []
        for c in self.cameras:
            m = np.asarray(c.to_world, np.float64)
            fx, fy = c.focal_px()
            rows.append(np.concatenate([m[:3, 3], m[:3, :3].T.ravel(),
                                        [fx, fy, c.width, c.height, c.near_clip, c.far_clip]]))
        self._cam_table = mi.Float(np.asarray(rows, np.float32).ravel())
        self._cam_stride = len(rows[0])

    def _hit_search(self, verts: torch.Tensor, seed: int):
        """Generate every view's jittered rays and find the first triangle each one hits.

        One Dr.Jit kernel, no AD. Returns torch tensors: origins (R, 3), unit directions
        (R, 3) and the hit triangle index (R,) (-1 for none)."""
        dr, mi = self._dr, self._mi
        with torch.no_grad():
            self._geo_params["mesh.vertex_positions"] = mi.Float(verts.detach().reshape(-1).contiguous())
            self._geo_params.update()
            v, p = self._ray_view_dr, self._ray_pixel_dr
            g = lambda k: dr.gather(mi.Float, self._cam_table, v * self._cam_stride + k)
            r = [g(3 + k) for k in range(9)]  # R^T row-major = R column-major
            fx, fy, w, h, near, far = (g(12 + k) for k in range(6))
            # an opaque seed: a literal would be baked into the kernel and recompile every step
            sampler = mi.PCG32(size=dr.width(p), initstate=dr.opaque(mi.UInt64, seed) * 0x9E3779B97F4A7C15 + 1)
            px = mi.Float(p % mi.UInt32(w)) + sampler.next_float32()
            py = mi.Float(p // mi.UInt32(w)) + sampler.next_float32()
            xc, yc = -(px - 0.5 * w) / fx, -(py - 0.5 * h) / fy
            d = dr.normalize(mi.Vector3f(r[0] * xc + r[3] * yc + r[6], r[1] * xc + r[4] * yc + r[7],
                                         r[2] * xc + r[5] * yc + r[8]))
            o = mi.Point3f(g(0), g(1), g(2))
            ray = mi.Ray3f(o, d)
            ray.maxt = far
            pi = self._geo_scene.ray_intersect_preliminary(ray, coherent=True)
            prim = dr.select(pi.is_valid() & (pi.t > near), mi.Int32(pi.prim_index), -1)
            dr.eval(prim, d)
            to = lambda x: x.torch().to(self.device)
            return (torch.stack([to(o.x), to(o.y), to(o.z)], 1), torch.stack([to(d.x), to(d.y), to(d.z)], 1),
                    to(prim).long())

    def _geo_pass(self, verts: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Normals (P, 3) and depth (P,) of every pixel of every view, view-major.

        A first Dr.Jit kernel (no AD) generates the rays and finds the triangle each one hits;
        a second, differentiable one intersects each ray with its triangle again
        (Moller-Trumbore) and interpolates the vertex normals at the hit: exact interior
        derivatives of depth (ray fixed, triangle moving) and of the shading normal (including
        the sliding barycentrics). Vertex normals come from torch (`vertex_normals`)."""
        o, d, prim = self._hit_search(verts, seed)
        self._last_coverage = (prim >= 0).to(verts.dtype).reshape(-1, self.settings.spp).mean(1)
        if not any(p in self.passes for p in ("normals", "depth")):
            return None, None
        vn = vertex_normals(verts, self._faces_t)
        out = self._geo_fn(verts.reshape(-1), vn.reshape(-1), o, d, prim.to(torch.int32))
        n = self._n_geo_pixels
        return out[:3 * n].reshape(n, 3), out[3 * n:]

    def _make_geo_fn(self):
        dr, mi = self._dr, self._mi
        spp = self.settings.spp
        faces = mi.UInt32(self.faces.astype(np.uint32).ravel())

        @dr.wrap(source="torch", target="drjit")
        def geo(vflat, nflat, o, d, prim):
            hit = prim.array >= 0
            f = mi.UInt32(dr.select(hit, prim.array, 0))
            idx = [dr.gather(mi.UInt32, faces, 3 * f + k) for k in range(3)]
            P = [mi.Point3f(*(dr.gather(mi.Float, vflat.array, 3 * i + k) for k in range(3))) for i in idx]
            N = [mi.Vector3f(*(dr.gather(mi.Float, nflat.array, 3 * i + k) for k in range(3))) for i in idx]
            oa, da = o.array, d.array
            ro = mi.Point3f(*(dr.gather(mi.Float, oa, 3 * dr.arange(mi.UInt32, dr.width(f)) + k) for k in range(3)))
            rd = mi.Vector3f(*(dr.gather(mi.Float, da, 3 * dr.arange(mi.UInt32, dr.width(f)) + k) for k in range(3)))
            e1, e2 = P[1] - P[0], P[2] - P[0]
            pvec = dr.cross(rd, e2)
            det = dr.dot(e1, pvec)
            inv = dr.rcp(dr.select(dr.abs(det) > 1e-12, det, 1e-12))
            tvec = ro - P[0]
            u = dr.dot(tvec, pvec) * inv
            qvec = dr.cross(tvec, e1)
            v = dr.dot(rd, qvec) * inv
            t = dr.dot(e2, qvec) * inv
            nrm = dr.normalize((1 - u - v) * N[0] + u * N[1] + v * N[2])
            hf = dr.select(hit, mi.Float(1.0), mi.Float(0.0))
            nsum = [dr.block_sum(dr.select(hit, c, 0.0), spp) for c in (nrm.x, nrm.y, nrm.z)]
            hsum = dr.block_sum(hf, spp)
            dsum = dr.block_sum(dr.select(hit, t, 0.0), spp)
            nn = dr.norm(mi.Vector3f(*nsum))
            sc = dr.select(nn > 0, dr.rcp(dr.maximum(nn, 1e-12)), 0.0)
            dep = dr.select(hsum > 0, dsum / dr.maximum(hsum, 1.0), 0.0)
            npx = dr.ravel(mi.Vector3f(nsum[0] * sc, nsum[1] * sc, nsum[2] * sc))
            return mi.TensorXf(dr.concat([npx, dep]))

        return geo

    # ------------------------------------------------------------------ wrapped render
    def _make_wrapped(self):
        dr, mi = self._dr, self._mi
        tex_names = list(self._texture_keys)

        @dr.wrap(source="torch", target="drjit")
        def fn(vertices, occluder, *textures, seed=0):
            flat = vertices.array
            for name, keys in self._vertex_keys.items():
                params = self._params[name]
                for key, index in keys:
                    if index is None:
                        params[key] = flat
                    elif isinstance(index, str):
                        params[key] = occluder.array
                    else:
                        # flat gather (x, y, z interleaved) with a direct scatter-add adjoint:
                        # Expand-mode reductions may not mix with the other adjoints of `flat`
                        params[key] = dr.gather(mi.Float, flat, self._flat_index(index),
                                                mode=dr.ReduceMode.Direct)
            if "shaded" in self._params:
                for tname, t in zip(tex_names, textures):
                    key = self._texture_keys[tname]
                    if tname.startswith("light"):
                        self._params["shaded"][key] = dr.unravel(mi.Color3f, t.array)
                    else:
                        self._params["shaded"][key] = t
            for params in self._params.values():
                params.update()
            outs = []
            for i in range(len(self.cameras)):
                s = seed * 7919 + i * 2 + 1
                if "segments" in self.passes:
                    for name, _ in self._segment_groups:
                        img = mi.render(self._scenes[name], self._params[name], sensor=i, seed=s, seed_grad=s + 1)
                        outs.append(img.array)
                if "shaded" in self.passes:
                    spp_grad = self.settings.spp_grad or self.settings.spp
                    img = mi.render(self._scenes["shaded"], self._params["shaded"], sensor=i, seed=s,
                                    seed_grad=s + 1, spp_grad=spp_grad)
                    outs.append(img.array)
            return mi.TensorXf(dr.concat(outs) if len(outs) > 1 else outs[0])

        return fn

    def _flat_index(self, index: np.ndarray):
        """UInt32 indices into a flat (x0, y0, z0, x1, ...) array for the vertices `index`."""
        key = id(index)
        cache = self.__dict__.setdefault("_flat_cache", {})
        if key not in cache:
            cache[key] = self._mi.UInt32((3 * np.asarray(index)[:, None] + np.arange(3)).ravel().astype(np.uint32))
        return cache[key]

    def _update_cameras(self, cameras: Sequence[Camera]) -> None:
        if len(cameras) != len(self.cameras):
            raise ValueError(f"expected {len(self.cameras)} cameras, got {len(cameras)}")
        mi = self._mi
        for i, (old, new) in enumerate(zip(self.cameras, cameras)):
            if (old.width, old.height) != (new.width, new.height):
                raise ValueError(f"camera {i}: resolution cannot change after construction")
        dr = self._dr
        old_cams, self.cameras = self.cameras, list(cameras)
        all_params = list(self._params.values()) + ([self._mask_params] if hasattr(self, "_mask_params") else [])
        for params in all_params:
            for i, (old, c) in enumerate(zip(old_cams, self.cameras)):  # noqa: B007
                # opaque: literal transforms would be baked into kernels and recompile each step
                t = mi.Transform4f(np.asarray(c.to_world, np.float64).tolist())
                dr.make_opaque(t)
                params[f"cam{i}.to_world"] = t
                if c.fov_deg != old.fov_deg or c.fov_axis != old.fov_axis:
                    raise ValueError(f"camera {i}: fov cannot change after construction")
        if hasattr(self, "_geo_scene"):
            self._set_camera_table()

    def render(self, vertices: torch.Tensor, *, seed: int = 0, cameras: Optional[Sequence[Camera]] = None,
               bump: Optional[torch.Tensor] = None, albedo_texture: Optional[torch.Tensor] = None,
               light_intensity: Optional[Sequence[torch.Tensor]] = None) -> list[dict[str, torch.Tensor]]:
        """Render every view and pass.

        Args:
            vertices: (N, 3) float tensor (any float dtype; rendered in float32).
            seed: sampling seed; use a different one each optimisation step.
            cameras: optional new poses for the views (same count and resolutions).
            bump: (H, W) height map for the bump-mapped `shaded` pass (needs bump_shape).
            albedo_texture: (H, W, 3) linear albedo (needs albedo_shape).
            light_intensity: per light an RGB (3,) tensor (or scalar) overriding its intensity.
        Returns:
            One dict per view: pass name -> (H, W, C) float32 tensor on the renderer's device;
            `segments` has one channel per label (in `label_names` order).
        """
        if vertices.ndim != 2 or vertices.shape != (self.n_vertices, 3):
            raise ValueError(f"vertices must have shape ({self.n_vertices}, 3), got {tuple(vertices.shape)}")
        if cameras is not None:
            self._update_cameras(cameras)
        verts = vertices.to(device=self.device, dtype=torch.float32).contiguous()
        tex = []
        for name in self._texture_keys:
            if name == "bump":
                if bump is None:
                    bump = torch.zeros(self.bump_shape)
                tex.append(bump.to(self.device, torch.float32).reshape(*self.bump_shape, 1).contiguous())
            elif name == "albedo_texture":
                if albedo_texture is None:
                    albedo_texture = torch.full((*self.albedo_shape, 3), 0.5)
                tex.append(albedo_texture.to(self.device, torch.float32).reshape(*self.albedo_shape, 3).contiguous())
            else:
                i = int(name[5:])
                val = None if light_intensity is None else light_intensity[i]
                if val is None:
                    val = torch.tensor(np.broadcast_to(self.lights[i].intensity, 3).astype(np.float32))
                val = torch.as_tensor(val, dtype=torch.float32, device=self.device)
                tex.append(val.reshape(-1).expand(3).contiguous() if val.numel() == 1 else val.reshape(3).contiguous())
        occ = self._occluder_vertices(verts) if "segments" in self.passes else verts[:1]
        out: list[dict[str, torch.Tensor]] = [dict() for _ in self.cameras]
        if hasattr(self, "_geo_scene"):
            normals, depth = self._geo_pass(verts, int(seed))
            if self._mask_alone:
                cover = _MaskFunction.apply(verts, self._last_coverage, self, int(seed))
            for i, (start, h, w) in enumerate(self._geo_layout):
                sl = slice(start, start + h * w)
                if "normals" in self.passes:
                    out[i]["normals"] = normals[sl].reshape(h, w, 3)
                if "depth" in self.passes:
                    out[i]["depth"] = depth[sl].reshape(h, w, 1)
                if self._mask_alone:
                    out[i]["mask"] = cover[sl].reshape(h, w, 1)
        if self._scenes:
            self._split(self._fn(verts, occ, *tex, seed=int(seed)), out)
        return out

    def _occluder_vertices(self, verts: torch.Tensor) -> torch.Tensor:
        """Vertices moved inward along their (detached) normals by 1e-3 of the bbox diagonal."""
        with torch.no_grad():
            n = vertex_normals(verts, torch.as_tensor(self.faces, device=verts.device))
            eps = 1e-3 * float((verts.max(0).values - verts.min(0).values).norm())
        return (verts - eps * n).contiguous()

    def _split(self, flat: torch.Tensor, out: list[dict[str, torch.Tensor]]) -> None:
        """Cut the wrapped render's flat output into per-view mask/segments/shaded images."""
        o = 0
        for i, c in enumerate(self.cameras):
            hw3 = c.height * c.width * 3
            if "segments" in self.passes:
                chans: list = [None] * len(self.label_names)
                for name, group in self._segment_groups:
                    img = flat[o:o + hw3].reshape(c.height, c.width, 3)
                    o += hw3
                    for ch, k in enumerate(group):
                        chans[k] = img[..., ch]
                zero = flat.new_zeros(c.height, c.width)
                seg = torch.stack([zero if x is None else x for x in chans], -1)
                out[i]["segments"] = seg
                if "mask" in self.passes:
                    out[i]["mask"] = seg.sum(-1, keepdim=True)
            if "shaded" in self.passes:
                out[i]["shaded"] = flat[o:o + hw3].reshape(c.height, c.width, 3)
                o += hw3
        assert o == flat.numel(), (o, flat.numel())


class _MaskFunction(torch.autograd.Function):
    """Coverage mask: primal = hit fraction of the batched ray cast; backward = the silhouette
    boundary term from Mitsuba's projective integrator (`render_backward` per view).

    The coverage of an emissive mesh has no interior derivative, so its whole gradient is the
    projective boundary term; views whose samples all hit the mesh see no silhouette against
    the background and are skipped (their gradient is zero)."""

    @staticmethod
    def forward(ctx, verts, coverage, renderer, seed):
        ctx.renderer, ctx.seed = renderer, seed
        ctx.save_for_backward(verts)
        ctx.full = [bool((coverage[st:st + h * w] == 1).all()) for st, h, w in renderer._geo_layout]
        return coverage.clone()

    @staticmethod
    def backward(ctx, grad):
        r = ctx.renderer
        dr, mi = r._dr, r._mi
        (verts,) = ctx.saved_tensors
        v = mi.Float(verts.detach().to(torch.float32).reshape(-1).contiguous())
        dr.enable_grad(v)
        r._mask_params["mesh.vertex_positions"] = v
        r._mask_params.update()
        integ = r._mask_scene.integrator()
        for i, (st, h, w) in enumerate(r._geo_layout):
            g = grad[st:st + h * w]
            if ctx.full[i] or not bool(g.abs().max() > 0):
                continue
            img = torch.zeros(h, w, 3, dtype=torch.float32, device=grad.device)
            img[..., 0] = g.reshape(h, w)  # the mask is the R channel of the emitter render
            s = ctx.seed * 7919 + i * 2 + 1
            integ.render_backward(r._mask_scene, r._mask_params, mi.TensorXf(img.contiguous()), sensor=i, seed=s)
        gv = dr.grad(v)
        out = gv.torch().to(verts.device, verts.dtype).reshape(verts.shape) if dr.width(gv) else torch.zeros_like(verts)
        dr.disable_grad(v)
        return out, None, None, None


class DiffScene:
    """Generic differentiable wrapper around a Mitsuba scene dict (skin patches, light rigs...).

    `params` maps input names to Mitsuba parameter keys; `render(inputs)` sets them from torch
    tensors (vertex-position keys take (N, 3), textures (H, W, C), colours (3,) or scalars)
    and renders one sensor differentiably. The scene is loaded once.
    """

    def __init__(self, scene_dict: dict, params: Mapping[str, str], integrator: Optional[dict] = None):
        backend.init()
        import drjit as dr
        mi = _mi()
        self._dr, self._mi = dr, mi
        sd = dict(scene_dict)
        if integrator is not None:
            sd["integrator"] = integrator
        self.scene = mi.load_dict(sd)
        self.params = mi.traverse(self.scene)
        self.keys = dict(params)
        for name, key in self.keys.items():
            if key not in self.params:
                raise KeyError(f"DiffScene: input {name!r}: no scene parameter {key!r}")
        self.device = backend.torch_device()
        self._names = list(self.keys)
        self._fn = self._make_wrapped()

    def _assign(self, tensors) -> None:
        """Write Dr.Jit tensors into the scene parameters, keeping their AD links (flat storage
        for vertex positions; colours unravelled or broadcast, never indexed to Python)."""
        dr, mi = self._dr, self._mi
        for name, t in zip(self._names, tensors):
            key = self.keys[name]
            cur = self.params[key]
            a = t.array
            if key.endswith("vertex_positions"):
                self.params[key] = a                       # (N, 3) row-major = x0, y0, z0, x1...
            elif not isinstance(cur, (mi.TensorXf, mi.Color3f)):
                self.params[key] = type(cur)(a) if dr.width(a) == 1 else a
            elif isinstance(cur, mi.TensorXf):
                self.params[key] = t
            else:
                self.params[key] = dr.unravel(mi.Color3f, a) if dr.width(a) == 3 else mi.Color3f(a)
        self.params.update()

    def _make_wrapped(self):
        dr, mi = self._dr, self._mi

        @dr.wrap(source="torch", target="drjit")
        def fn(*tensors, sensor=0, spp=16, seed=0):
            self._assign(tensors)
            return mi.render(self.scene, self.params, sensor=sensor, spp=spp, seed=seed, seed_grad=seed + 1)

        return fn

    def set(self, key: str, value) -> None:
        """Non-differentiable in-place update of any scene parameter (e.g. a light position)."""
        self.params[key] = value
        self.params.update()

    def render(self, inputs: Mapping[str, torch.Tensor], sensor: int = 0, spp: int = 16, seed: int = 0) -> torch.Tensor:
        """(H, W, C) float32 image, differentiable w.r.t. every tensor in `inputs`."""
        missing = [n for n in self._names if n not in inputs]
        if missing:
            raise KeyError(f"DiffScene.render: missing inputs {missing}")
        ts = [torch.as_tensor(inputs[n], dtype=torch.float32, device=self.device).contiguous() for n in self._names]
        if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
            return self._fn(*ts, sensor=int(sensor), spp=int(spp), seed=int(seed))
        # forward only: no AD graph and no dr.wrap round trip (several times faster for the
        # many evaluations of a derivative-free fit)
        mi = self._mi
        self._assign([mi.TensorXf(t.detach()) for t in ts])
        img = mi.render(self.scene, sensor=int(sensor), spp=int(spp), seed=int(seed))
        return img.torch().to(self.device)
