"""`MeshRenderer`: one differentiable call from torch tensors (vertex positions (N, 3), bump /
albedo textures, light intensities) to torch images, per view and per pass.

Passes (each an (H, W, C) float32 image per view):
- `normals`  (C=3): world-space unit shading normals, averaged over the pixel's hits and
  renormalised; 0 on background. Interior gradients.
- `depth`    (C=1): ray distance from the camera centre to the first hit, in the mesh's units,
  averaged over the pixel's hits; 0 on background. Interior gradients.
- `mask`     (C=1): pixel coverage in [0, 1] (hit fraction of the batched ray cast). Its
  gradient is the silhouette boundary term (coverage has no interior derivative), estimated by
  edge sampling (`edge_gradient`, default) or Mitsuba's projective integrator
  (`RenderSettings.boundary`); no projective forward render is paid.
- `segments` (C=L): one coverage channel per label (a face's label is the majority of its
  vertices' labels), occlusion-correct (the hit fraction of the ray cast split by the label of
  the face each sample hits), with boundary gradients at silhouettes AND at label borders.
- `shaded`   (C=3): linear radiance under the scene's point lights (diffuse BSDF, optional
  albedo texture and bump map), path traced with `prb` (interior gradients), lit with the
  area-weighted vertex normals the `normals` pass interpolates.

`normals`, `depth`, `mask` and `segments` come from ONE batched ray cast over every view
(`raycast.BatchedRayCast`). `shaded` is a Mitsuba render per view through one `dr.wrap`ped
function. Scenes are loaded once and updated in place, and everything that changes per step
(vertices, camera poses, seeds) enters kernels as arrays or opaque values, so steps after the
first compile no kernels (moving cameras included) and do not grow memory.
"""

from __future__ import annotations

import functools
import math
from typing import Optional, Sequence

import numpy as np
import torch

from drlab.framework.geometry.labels import face_labels
from drlab.framework.geometry.normals import vertex_normals
from drlab.framework.geometry.topology import consistently_wound
from drlab.framework.render import backend
from drlab.framework.render.cameras import Camera, PinholeCamera, is_rigid
from drlab.framework.render.edge_gradient import EdgeBoundary
from drlab.framework.render.mask_gradient import (
    SEED_MOD,
    CoverageFunction,
    ProjectiveBoundary,
    set_sensor_poses,
    view_seed,
)
from drlab.framework.render.mitsuba_objects import (
    bitmap_dict,
    mesh_object,
    point_light_dict,
    rgb,
    sensors,
)
from drlab.framework.render.raycast import BatchedRayCast
from drlab.framework.render.settings import (
    BOUNDARIES,
    PASSES,
    PointLight,
    RenderSettings,
    turned_light_positions,
)
from drlab.framework.render.torch_bridge import bridge, scene_state


def _triangle_indices(faces) -> np.ndarray:
    """(F, 3) int64 triangle indices of `faces` (array-like of integers); a ValueError for
    polygons other than triangles or indices that are not whole numbers."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3) triangles, got shape {tuple(f.shape)}")
    if f.shape[0] == 0:  # Dr.Jit's kernels then failed with "incompatible sizes (0, 1, 1)"
        raise ValueError("faces must hold at least one triangle, got none")
    if f.dtype.kind == "f":
        if not (np.isfinite(f).all() and np.array_equal(f, np.round(f))):
            raise ValueError("faces must be whole-number vertex indices")
    elif f.dtype.kind not in "iu":
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    return f.astype(np.int64)


def _check_texture(name: str, value, shape: tuple, channels: tuple) -> None:
    """ValueError unless `value` is a tensor of shape (*shape, *channels) (a bump map may also
    carry a trailing channel of 1): a reshape took a (3, H, W) or transposed texture and
    rendered it scrambled."""
    ok = (tuple(shape) + tuple(channels),)
    if not channels:
        ok += (tuple(shape) + (1,),)
    got = tuple(value.shape) if isinstance(value, torch.Tensor) else None
    if got not in ok:
        what = f"shape {got}" if got is not None else type(value).__name__
        raise ValueError(f"{name} must be a tensor of shape {ok[0]}, got {what}")
    # (a NaN texel rendered NaN pixels and NaN gradients, with no word of where they came from)
    bad = ~torch.isfinite(value.detach())
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite entries (the first at index {first})"
        )


def outside_clip_planes(vertices: torch.Tensor, cameras: Sequence[Camera]) -> str:
    """A warning (str) when every vertex (N, 3) lies beyond the far clip plane, or in front of
    the near one, of every camera (perspective: camera-space z; a mesh in millimetres seen
    from 12 m rendered empty masks, far_clip being 1e4 world units), else ''."""
    v = vertices.detach().double().cpu().numpy()
    spans = []
    for c in cameras:
        near, far = getattr(c, "near_clip", None), getattr(c, "far_clip", None)
        if getattr(c, "projection", "perspective") != "perspective" or near is None or far is None:
            return ""
        m = np.asarray(c.to_world, np.float64)
        z = (v - m[:3, 3]) @ m[:3, 2]
        if z.min() <= far and z.max() >= near:
            return ""
        spans.append((float(z.min()), float(z.max()), near, far))
    if not spans:
        return ""
    lo, hi, near, far = spans[0]
    where = "beyond the far clip plane" if lo > far else "in front of the near clip plane"
    return (
        f"every vertex lies {where} of every camera (depth {lo:.4g} to {hi:.4g} in view 0, clip "
        f"planes {near:g} and {far:g} world units): every pass renders empty; set the cameras' "
        "near_clip / far_clip for the mesh's units"
    )


def inside_out(vertices: torch.Tensor, faces: np.ndarray) -> str:
    """A warning (str) when the mesh (N, 3) + (F, 3) is closed (every edge in two faces) and
    wound inside out (negative signed volume): the `shaded` pass's diffuse surface is one-sided
    and rendered such a mesh black with zero gradients, exit 0; else ''."""
    f = np.asarray(faces, np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if len(f) == 0 or not (counts == 2).all():
        return ""
    v = vertices.detach().double().cpu().numpy()
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
    if volume >= 0:
        return ""
    return (
        f"the mesh is closed and wound inside out (signed volume {volume:.4g} < 0): the shaded "
        "pass lights only the outward side of each face (counter-clockwise seen from outside) "
        "and renders it black; reverse its faces (faces[:, ::-1])"
    )


class MeshRenderer:
    """Differentiable multi-view, multi-pass renderer of one triangle mesh (fixed topology).

    Build once per (topology, camera count, passes), call `render` every step. Cameras may be
    moved between calls (`render(..., cameras=new_cams)` with the same resolutions and fovs):
    the poses are updated in place.

    Args:
        faces: (F, 3) int triangle indices.
        n_vertices: N.
        cameras: perspective views; resolution may differ per view.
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
        lights_follow_cameras: the lights turn with each camera about `light_pivot` (3,)
            (`settings.turned_light_positions`: their positions are given for a camera on +z),
            so every view of an orbit is lit alike; each view is then its own Mitsuba render
            call, whose backward re-renders under that view's lights. False: the lights stay
            where they are for every view.
    """

    def __init__(
        self,
        faces,
        n_vertices: int,
        cameras: Sequence[Camera],
        passes: Sequence[str],
        labels=None,
        label_names: Sequence[str] = (),
        uvs=None,
        lights: Sequence[PointLight] = (PointLight(),),
        albedo=(0.5, 0.5, 0.5),
        bump_shape: Optional[tuple[int, int]] = None,
        bump_scale: float = 1.0,
        albedo_shape: Optional[tuple[int, int]] = None,
        settings: Optional[RenderSettings] = None,
        lights_follow_cameras: bool = False,
        light_pivot: Sequence[float] = (0.0, 0.0, 0.0),
    ):
        unknown = [p for p in passes if p not in PASSES]
        if unknown:
            raise ValueError(f"unknown pass(es) {unknown}; available: {', '.join(PASSES)}")
        if not passes:
            raise ValueError("no pass requested")
        if not cameras:
            raise ValueError("no camera given")
        for c in cameras:
            if not isinstance(c, Camera):
                raise ValueError(
                    f"cameras must be drlab Camera objects, got {type(c).__name__}"
                    + (
                        " (an OpenCV calibration: its principal point and fx != fy are not "
                        "Mitsuba's pinhole; render it through DiffScene or resample)"
                        if isinstance(c, PinholeCamera)
                        else ""
                    )
                )
            if not is_rigid(c.to_world, 1e-3):  # Mitsuba's sensors refuse a scaled frame
                raise ValueError(
                    f"camera {c.name}: to_world must be a rotation and a translation "
                    "(orthonormal, determinant +1, last row 0 0 0 1)"
                )
        backend.init()
        import drjit as dr

        mi = backend.mitsuba()
        self._dr, self._mi = dr, mi
        self.faces = _triangle_indices(faces)
        self.n_vertices = int(n_vertices)
        if self.faces.min() < 0 or self.faces.max() >= self.n_vertices:
            raise ValueError("face index out of range")
        self.cameras = list(cameras)
        self.passes = tuple(dict.fromkeys(passes))
        self.settings = settings or RenderSettings()
        self.label_names = tuple(label_names)
        self.lights = list(lights)
        self.lights_follow_cameras = bool(lights_follow_cameras) and bool(self.lights)
        self.light_pivot = tuple(float(x) for x in np.asarray(light_pivot).reshape(3))
        self.device = backend.torch_device()
        if "segments" in self.passes:
            if labels is None or not self.label_names:
                raise ValueError("the segments pass needs per-vertex labels and label names")
            raw = np.asarray(labels)
            if raw.dtype.kind == "f" and not np.array_equal(raw, np.round(raw)):
                raise ValueError("labels must be whole numbers (one label index per vertex)")
            self.labels = raw.astype(np.int64)
            if self.labels.shape != (self.n_vertices,):
                raise ValueError(
                    f"labels must have shape ({self.n_vertices},), got {self.labels.shape}"
                )
            if self.labels.size and (
                self.labels.min() < 0 or self.labels.max() >= len(self.label_names)
            ):
                raise ValueError(f"labels must lie in [0, {len(self.label_names)})")
        self.uvs = None if uvs is None else np.asarray(uvs, dtype=np.float32)
        if self.uvs is not None and self.uvs.shape != (self.n_vertices, 2):
            # Mitsuba drops texture coordinates of another length without a word: the
            # textures were then rendered as constants
            raise ValueError(f"uvs must have shape ({self.n_vertices}, 2), got {self.uvs.shape}")
        self.bump_shape = tuple(bump_shape) if bump_shape else None
        self.albedo_shape = tuple(albedo_shape) if albedo_shape else None
        if (self.bump_shape or self.albedo_shape) and self.uvs is None:
            raise ValueError("textures need per-vertex uvs")
        # the triangles as rendered: one consistent winding (each piece keeps its majority's),
        # since the silhouette test, the vertex normals and Mitsuba's shading read the
        # winding: with 30 % of an icosphere's faces turned over the mask gradient's scale was
        # 0.62 of the true one (projective: 2.41) and the normals cancelled. `faces` stays the
        # caller's; the images are the same (the hit search is two-sided)
        self._faces_wound = consistently_wound(self.faces)
        self._faces_t = torch.as_tensor(self._faces_wound, device=self.device)

        if self.settings.boundary not in BOUNDARIES:
            raise ValueError(
                f"unknown boundary {self.settings.boundary!r}; use one of {', '.join(BOUNDARIES)}"
            )
        want_nd = any(p in self.passes for p in ("normals", "depth"))
        want_cover = any(p in self.passes for p in ("mask", "segments"))
        self._caster = (
            BatchedRayCast(
                self._faces_wound,
                self.n_vertices,
                self.cameras,
                self.settings.spp,
                with_normals_depth=want_nd,
                ordered_backward=self.settings.ordered_backward,
            )
            if want_nd or want_cover
            else None
        )
        # coverage channels: one per label for segments (the mask is their sum), else one
        self._face_channel = None
        self._channels = 1
        self._boundary = None
        if "segments" in self.passes:
            fl = face_labels(self.labels, self.faces)
            self._face_channel = torch.as_tensor(fl, device=self.device)
            self._channels = len(self.label_names)
        if want_cover:
            if self.settings.boundary == "edge":
                self._boundary = EdgeBoundary(
                    self._caster,
                    self._faces_wound,
                    self.n_vertices,
                    None if self._face_channel is None else fl,
                    self._channels,
                    self.settings.edge_density,
                    self.settings.edge_side_px,
                )
            else:
                self._boundary = ProjectiveBoundary(
                    self._faces_wound,
                    self.n_vertices,
                    self.cameras,
                    self.settings.spp,
                    self.settings.sppp,
                    labels=self.labels if "segments" in self.passes else None,
                    n_labels=self._channels if "segments" in self.passes else 0,
                )

        # the shaded pass: a Mitsuba scene rendered through the wrapped function
        self._scenes: dict[str, object] = {}
        self._texture_keys: dict[str, str] = {}
        if "shaded" in self.passes:
            self._build_shaded_scene(albedo, bump_scale)
        self._params = {name: mi.traverse(s) for name, s in self._scenes.items()}
        self._fn = self._make_wrapped() if self._scenes else None

    # ------------------------------------------------------------------ scene building
    def _build_shaded_scene(self, albedo, bump_scale: float) -> None:
        mi = self._mi
        v0 = np.zeros((self.n_vertices, 3), np.float32)
        a = np.asarray(albedo, np.float64).ravel()
        if a.size not in (1, 3) or not np.isfinite(a).all() or (a < 0).any():
            # (a NaN albedo rendered NaN pixels; two values gave numpy's broadcast message)
            raise ValueError(f"albedo must be 1 or 3 finite numbers >= 0, got {albedo!r}")
        if not math.isfinite(float(bump_scale)):
            raise ValueError(f"bump_scale must be finite, got {bump_scale!r}")
        refl = rgb(albedo)
        if self.albedo_shape:
            refl = bitmap_dict(np.full((*self.albedo_shape, 3), 0.5, np.float32))
        bsdf = {"type": "diffuse", "reflectance": refl}
        if self.bump_shape:
            bsdf = {
                "type": "bumpmap",
                "scale": float(bump_scale),
                "bsdf": bsdf,
                "texture": bitmap_dict(np.zeros((*self.bump_shape, 1), np.float32)),
            }
        lights = {
            f"light{i}": point_light_dict(l.position, l.intensity)
            for i, l in enumerate(self.lights)
        }
        self._scenes["shaded"] = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "prb", "max_depth": int(self.settings.shading_max_depth)},
                "mesh": mesh_object("mesh", v0, self._faces_wound, self.uvs, bsdf, None),
                **lights,
                **sensors(self.cameras, self.settings.spp),
            }
        )
        keys = mi.traverse(self._scenes["shaded"]).keys()
        if self.bump_shape:
            self._texture_keys["bump"] = "mesh.bsdf.nested_texture.data"
        if self.albedo_shape:
            self._texture_keys["albedo_texture"] = next(
                k for k in keys if k.startswith("mesh.bsdf") and k.endswith("reflectance.data")
            )
        for i in range(len(self.lights)):
            self._texture_keys[f"light{i}"] = f"light{i}.intensity.value"

    # ------------------------------------------------------------------ wrapped render
    def _make_wrapped(self):
        dr, mi = self._dr, self._mi
        tex_names = list(self._texture_keys)

        # dr.wrap, differentiable more than once (torch_bridge.py)
        ordered = self.settings.ordered_backward  # a film's scatter-adds: forward too

        # what the shaded scene's renders read that changes between renders: restored for
        # each render's backward (torch_bridge.scene_state)
        touched = ["mesh.vertex_positions", "mesh.vertex_normals", *self._texture_keys.values()]
        touched += [f"cam{i}.to_world" for i in range(len(self.cameras))]
        assigned: dict = {}  # what the latest call assigned (torch_bridge.scene_state's given)
        if self.lights_follow_cameras:
            touched += [f"light{k}.position" for k in range(len(self.lights))]

        @functools.partial(
            bridge,
            ordered=ordered,
            ordered_forward=ordered,
            state=lambda: scene_state(self._params["shaded"], touched, given=assigned),
        )
        def fn(vertices, normals, *textures, seed=0, view=None):
            """Every view's shaded image, flat; `view`: that view alone, under the lights
            turned with its camera (`lights_follow_cameras`). normals: the vertex normals
            the surface is shaded with (given with the positions, Mitsuba keeps them instead
            of deriving its own)."""
            params = self._params["shaded"]
            assigned.clear()  # this call's own variables, restored as themselves
            params["mesh.vertex_positions"] = assigned["mesh.vertex_positions"] = vertices.array
            params["mesh.vertex_normals"] = assigned["mesh.vertex_normals"] = normals.array
            for tname, t in zip(tex_names, textures):
                key = self._texture_keys[tname]
                value = dr.unravel(mi.Color3f, t.array) if tname.startswith("light") else t
                params[key] = assigned[key] = value
            if view is not None:
                pos = turned_light_positions(self.lights, [self.cameras[view]], self.light_pivot)
                for k, p in enumerate(pos[0]):
                    q = mi.Point3f(*(float(x) for x in p))
                    dr.make_opaque(q)  # a literal would compile a kernel per view
                    params[f"light{k}.position"] = q
            params.update()
            outs = []
            spp_grad = self.settings.spp_grad or self.settings.spp
            for i in range(len(self.cameras)) if view is None else (view,):
                s = view_seed(seed, i)
                img = mi.render(
                    self._scenes["shaded"],
                    params,
                    sensor=i,
                    seed=s,
                    seed_grad=s + 1,
                    spp_grad=spp_grad,
                )
                outs.append(img.array)
            return mi.TensorXf(dr.concat(outs) if len(outs) > 1 else outs[0])

        return fn

    # ------------------------------------------------------------------------ cameras
    def _update_cameras(self, cameras: Sequence[Camera]) -> None:
        if len(cameras) != len(self.cameras):
            raise ValueError(f"expected {len(self.cameras)} cameras, got {len(cameras)}")
        for i, (old, new) in enumerate(zip(self.cameras, cameras)):
            if (old.width, old.height) != (new.width, new.height):
                raise ValueError(f"camera {i}: resolution cannot change after construction")
            if new.fov_deg != old.fov_deg or new.fov_axis != old.fov_axis:
                raise ValueError(f"camera {i}: fov cannot change after construction")
            clips = (old.near_clip, old.far_clip) != (new.near_clip, new.far_clip)
            projective = self.settings.boundary == "projective"
            if clips and (self._params or projective):  # Mitsuba's sensors keep theirs
                raise ValueError(
                    f"camera {i}: near_clip / far_clip cannot change after construction for "
                    f"the {'shaded pass' if 'shaded' in self.passes else 'projective boundary'}"
                    " (its Mitsuba sensors keep the first ones): make a new MeshRenderer"
                )
        self.cameras = list(cameras)
        for params in self._params.values():
            set_sensor_poses(params, self.cameras)
        if self._caster is not None:
            self._caster.set_cameras(self.cameras)
        if self._boundary is not None:
            self._boundary.set_cameras(self.cameras)

    # ------------------------------------------------------------------------- render
    def _texture_inputs(self, bump, albedo_texture, light_intensity) -> list[torch.Tensor]:
        tex = []
        n_lights = len(self.lights)
        if light_intensity is not None and len(light_intensity) != n_lights:
            raise ValueError(
                f"light_intensity has {len(light_intensity)} entries for {n_lights} lights "
                "(one RGB (3,) or scalar per light, None to keep a light's own)"
            )
        for name in self._texture_keys:
            if name == "bump":
                if bump is None:
                    bump = torch.zeros(self.bump_shape)
                _check_texture("bump", bump, self.bump_shape, ())
                tex.append(
                    bump.to(self.device, torch.float32).reshape(*self.bump_shape, 1).contiguous()
                )
            elif name == "albedo_texture":
                if albedo_texture is None:
                    albedo_texture = torch.full((*self.albedo_shape, 3), 0.5)
                _check_texture("albedo_texture", albedo_texture, self.albedo_shape, (3,))
                tex.append(
                    albedo_texture.to(self.device, torch.float32)
                    .reshape(*self.albedo_shape, 3)
                    .contiguous()
                )
            else:
                i = int(name[5:])
                val = None if light_intensity is None else light_intensity[i]
                if val is None:
                    val = torch.tensor(
                        np.broadcast_to(self.lights[i].intensity, 3).astype(np.float32)
                    )
                val = torch.as_tensor(val, dtype=torch.float32, device=self.device)
                if val.numel() not in (1, 3):
                    raise ValueError(
                        f"light_intensity[{i}] has {val.numel()} values; it takes an RGB (3,) "
                        "or one value"
                    )
                v = val.detach()
                if not bool(torch.isfinite(v).all()) or bool((v < 0).any()):
                    # (as `PointLight`'s own intensity: a negative one rendered a negative image)
                    raise ValueError(
                        f"light_intensity[{i}] must be finite and >= 0 (W/sr), got "
                        f"{v.cpu().reshape(-1).tolist()}"
                    )
                tex.append(
                    val.reshape(-1).expand(3).contiguous()
                    if val.numel() == 1
                    else val.reshape(3).contiguous()
                )
        return tex

    def render(
        self,
        vertices: torch.Tensor,
        *,
        seed: int = 0,
        cameras: Optional[Sequence[Camera]] = None,
        bump: Optional[torch.Tensor] = None,
        albedo_texture: Optional[torch.Tensor] = None,
        light_intensity: Optional[Sequence[torch.Tensor]] = None,
    ) -> list[dict[str, torch.Tensor]]:
        """Render every view and pass.

        Args:
            vertices: (N, 3) float tensor (any float dtype; rendered in float32).
            seed: sampling seed; use a different one each optimisation step.
            cameras: optional new poses for the views (same count, resolutions and fovs).
            bump: (H, W) height map for the bump-mapped `shaded` pass (needs bump_shape).
            albedo_texture: (H, W, 3) linear albedo (needs albedo_shape).
            light_intensity: per light an RGB (3,) tensor (or scalar) overriding its intensity.
        Returns:
            One dict per view: pass name -> (H, W, C) float32 tensor on the renderer's device;
            `segments` has one channel per label (in `label_names` order).
        """
        self._check_vertices(vertices)
        if not getattr(self, "_clip_checked", False):  # once a renderer: the first render says
            self._clip_checked = True
            notes = [outside_clip_planes(vertices, list(cameras) if cameras else self.cameras)]
            if "shaded" in self.passes:
                notes.append(inside_out(vertices, self._faces_wound))
            for note in filter(None, notes):
                import warnings

                warnings.warn(note, stacklevel=2)
        with backend.torch_single_thread():
            return self._render(vertices, seed, cameras, bump, albedo_texture, light_intensity)

    def _check_vertices(self, vertices: torch.Tensor) -> None:
        """(N, 3) real, finite torch tensor. A NaN vertex is refused here: its triangles are
        seldom hit, so it need not reach any pixel or loss (where a NaN guard would see it)."""
        if not isinstance(vertices, torch.Tensor):
            raise ValueError(
                f"vertices must be a torch tensor (N, 3), got {type(vertices).__name__} "
                "(torch.as_tensor(array) first)"
            )
        if vertices.is_complex() or vertices.dtype == torch.bool:
            raise ValueError(f"vertices must be real numbers, got dtype {vertices.dtype}")
        if vertices.ndim != 2 or vertices.shape != (self.n_vertices, 3):
            raise ValueError(
                f"vertices must have shape ({self.n_vertices}, 3), got {tuple(vertices.shape)}"
            )
        finite = torch.isfinite(vertices.detach()).all(dim=1)
        if not bool(finite.all()):
            row = int((~finite).nonzero()[0, 0])
            raise ValueError(f"vertices contain NaN or inf (first at row {row})")
        if vertices.dtype == torch.float64:  # rendered in float32: 1e39 became inf there
            big = (vertices.detach().abs() > torch.finfo(torch.float32).max).any(dim=1)
            if bool(big.any()):
                row = int(big.nonzero()[0, 0])
                raise ValueError(
                    f"vertices exceed float32's range (first at row {row}); the renderer "
                    "works in float32: scale the mesh down"
                )

    def _render(self, vertices, seed, cameras, bump, albedo_texture, light_intensity, hits=None):
        if cameras is not None:
            self._update_cameras(cameras)
        verts = vertices.to(device=self.device, dtype=torch.float32).contiguous()
        seed = int(seed) % SEED_MOD  # any integer (the ray cast's seed is opaque UInt64)
        out: list[dict[str, torch.Tensor]] = [dict() for _ in self.cameras]
        if self._caster is not None:
            prim, normals, depth = self._caster.cast(verts, seed, hits)
            per_view = {}
            if "normals" in self.passes:
                per_view["normals"] = self._caster.split(normals, 3)
            if "depth" in self.passes:
                per_view["depth"] = self._caster.split(depth, 1)
            if self._boundary is not None:
                cover = self._caster.coverage(prim, self._face_channel, self._channels)
                cover = CoverageFunction.apply(
                    verts, cover, self._boundary, self._caster.layout, seed
                )
                if "segments" in self.passes:
                    per_view["segments"] = self._caster.split(cover, self._channels)
                if "mask" in self.passes:
                    mask = cover.sum(1, keepdim=True) if self._channels > 1 else cover
                    per_view["mask"] = self._caster.split(mask, 1)
            for pname, imgs in per_view.items():
                for i, img in enumerate(imgs):
                    out[i][pname] = img
        if self._fn is not None:
            # the normals pass's own area-weighted normals (Mitsuba would derive angle-weighted
            # ones from the positions: up to 39 % of the shading apart at a box's corners,
            # tests/test_passes_reference.py); their gradient reaches the vertices through torch
            args = (verts, self._shading_normals(verts))
            args += tuple(self._texture_inputs(bump, albedo_texture, light_intensity))
            if self.lights_follow_cameras:  # one call per view: its backward sees its lights
                flat = torch.cat(
                    [self._fn(*args, seed=seed, view=i) for i in range(len(self.cameras))]
                )
            else:
                flat = self._fn(*args, seed=seed)
            self._split(flat, out)
        return out

    def _shading_normals(self, verts: torch.Tensor) -> torch.Tensor:
        """(N, 3) unit area-weighted vertex normals of `verts` (N, 3) over the consistently
        wound faces, the normals the `normals` pass interpolates (differentiable)."""
        return vertex_normals(verts, self._faces_t)

    def _split(self, flat: torch.Tensor, out: list[dict[str, torch.Tensor]]) -> None:
        """Cut the wrapped render's flat output into per-view `shaded` images."""
        o = 0
        for i, c in enumerate(self.cameras):
            hw3 = c.height * c.width * 3
            out[i]["shaded"] = flat[o : o + hw3].reshape(c.height, c.width, 3)
            o += hw3
        assert o == flat.numel(), (o, flat.numel())


def render_many(
    renderers: Sequence[MeshRenderer],
    vertices: Sequence[torch.Tensor],
    *,
    seed: int = 0,
    cameras: Optional[Sequence[Camera]] = None,
) -> list[list[dict[str, torch.Tensor]]]:
    """Several meshes through the same views, each in its own renderer:
    `[r.render(v, seed=seed, cameras=cameras) for r, v in zip(renderers, vertices)]`, with the
    rays generated once and every mesh's hit search in one Dr.Jit kernel
    (`raycast.hit_search_many`): the meshes see the same rays (same cameras, spp and seed), so
    the images and gradients are those of the separate calls, bit for bit. Each mesh keeps its
    own gradient (a tensor that does not require grad renders forward only).

    Renderers with a `shaded` pass, or that do not share their rays (other cameras or spp),
    and a renderer given more than once, are rendered one by one. vertices: one (N_k, 3)
    tensor per renderer."""
    if len(renderers) != len(vertices):
        raise ValueError(f"{len(renderers)} renderers for {len(vertices)} vertex tensors")
    for r, v in zip(renderers, vertices):
        r._check_vertices(v)
    if cameras is not None:
        for r in renderers:
            r._update_cameras(cameras)
    casters = [r._caster for r in renderers]
    batched = (
        len(renderers) > 1
        # a renderer holds one mesh's upload: given twice (a prediction and its target through
        # one renderer), the batched search would find both meshes' hits in the last upload
        and len({id(r) for r in renderers}) == len(renderers)
        and all(r._fn is None and c is not None for r, c in zip(renderers, casters))
        and all(casters[0].shares_rays(c) for c in casters[1:])
    )
    if not batched:
        return [r.render(v, seed=seed) for r, v in zip(renderers, vertices)]
    from drlab.framework.render.raycast import hit_search_many

    with backend.torch_single_thread():
        verts = [
            v.to(device=r.device, dtype=torch.float32).contiguous()
            for r, v in zip(renderers, vertices)
        ]
        seed = int(seed) % SEED_MOD
        o, d, prims = hit_search_many(casters, verts, seed)
        return [
            r._render(v, seed, None, None, None, None, hits=(o, d, p))
            for r, v, p in zip(renderers, verts, prims)
        ]
