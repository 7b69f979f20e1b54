"""`DiffScene`: any Mitsuba scene dict rendered differentiably from torch tensors (skin patches,
light rigs, anything `MeshRenderer` does not cover)."""

from __future__ import annotations

import functools
from typing import Mapping, Optional

import numpy as np
import torch

from drlab.framework.render import backend
from drlab.framework.render.mask_gradient import SEED_MOD
from drlab.framework.render.torch_bridge import bridge, handle_copy, scene_state


class DiffScene:
    """Generic differentiable wrapper around a Mitsuba scene dict (skin patches, light rigs...).

    `params` maps input names to Mitsuba parameter keys; `render(inputs)` sets them from torch
    tensors and renders one sensor differentiably. What each kind of parameter takes: a
    texture its own (H, W, C); a mesh's per-vertex array (N, C) or flat (N * C,), N its vertex
    count (positions and normals C = 3, `vertex_texcoords` 2, a `vertex_*` attribute its own
    C, e.g. a `mesh_attribute` albedo `vertex_color`), a `face_*` attribute (F, C); a colour
    (3,) or one value; a scalar one value. The scene is loaded once. `ordered_backward`: the
    backward on one Dr.Jit thread, so gradients have the same bits in every run
    (`RenderSettings.ordered_backward`); False uses every thread.
    """

    def __init__(
        self,
        scene_dict: dict,
        params: Mapping[str, str],
        integrator: Optional[dict] = None,
        ordered_backward: bool = True,
    ):
        backend.init()
        import drjit as dr

        mi = backend.mitsuba()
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
        self.ordered_backward = bool(ordered_backward)
        self._names = list(self.keys)
        self._layouts = {k: self._mesh_array_layout(k) for k in self.keys.values()}
        self._sizes = {n: self._allowed_sizes(self.keys[n]) for n in self._names}
        # the parameters a render depends on that change between renders: the inputs', those
        # `set` moves, and a differentiated mesh's normals, which Mitsuba derives from its
        # positions (restored as the very variables the render saw: recomputed, they would be
        # new AD nodes that the render's backward does not lead back through), for each
        # render's backward (torch_bridge.scene_state)
        self._touched = dict.fromkeys(self.keys.values())
        for key in self.keys.values():  # a mesh's normals: derived from its positions (below)
            normals = key[: -len("vertex_positions")] + "vertex_normals"
            if key.endswith("vertex_positions") and normals in self.params:
                self._touched[normals] = None
        # keys `set` moved for the first time -> the value they had until then (the renders
        # before it saw that value: torch_bridge.scene_state's `before`)
        self._first_values: dict = {}
        self._assigned: dict = {}  # key -> the variable the last render assigned to it
        self._fn = self._make_wrapped()

    def _mesh_array_layout(self, key: str) -> Optional[tuple]:
        """(rows, channels) of a mesh's array parameter `key` (`<mesh>.vertex_*`: rows = the
        mesh's vertex count; `<mesh>.face_*`: its face count), None for any other parameter.
        A ValueError for an array the mesh does not have (no values) or whose length is not a
        whole number of channels per row."""
        prefix, _, leaf = key.rpartition(".")
        if not leaf.startswith(("vertex_", "face_")) or isinstance(
            self.params[key], (self._mi.TensorXf, self._mi.Color3f)
        ):
            return None
        own = f"{prefix}." if prefix else ""
        count_key = own + ("vertex_positions" if leaf.startswith("vertex_") else "faces")
        if count_key not in self.params:
            return None
        rows = int(self._dr.width(self.params[count_key])) // 3
        width = int(self._dr.width(self.params[key]))
        if width == 0 or rows == 0 or width % rows:
            what = "no values (the mesh has no such array)" if width == 0 else f"{width} values"
            raise ValueError(f"DiffScene: parameter {key!r} has {what}; it cannot be an input")
        return rows, width // rows

    def _allowed_sizes(self, key: str) -> tuple:
        """The element counts an input for scene parameter `key` may have: a mesh array's or a
        texture's own size, 3 or 1 for a colour (1 is broadcast), 1 for a scalar."""
        dr, mi = self._dr, self._mi
        cur = self.params[key]
        if isinstance(cur, mi.TensorXf):
            return (int(dr.prod(cur.shape)) if cur.shape else 1,)
        if isinstance(cur, mi.Color3f):
            return (3, 1)
        if self._is_vec3(cur):  # a point or vector (a light's position): its 3 coordinates
            return (3,)
        layout = self._layouts.get(key)
        return (layout[0] * layout[1],) if layout else (1,)

    def _non_differentiable(self, key: str) -> bool:
        """Whether Mitsuba flags scene parameter `key` non-differentiable (its render's
        backward then fails deep in the integrator, "not attached to the AD graph")."""
        flag = int(self._mi.ParamFlags.NonDifferentiable)
        try:
            return bool(int(self.params.flags(key)) & flag)
        except (AttributeError, KeyError, TypeError):
            return False

    def _is_vec3(self, cur) -> bool:
        """Whether scene parameter value `cur` is one 3-vector other than a colour (a Point3f
        such as a point light's position, a Vector3f): it took a 1-value input, broadcast to
        (v, v, v), and refused its 3 coordinates."""
        dr, mi = self._dr, self._mi
        if isinstance(cur, (mi.TensorXf, mi.Color3f)) or not dr.is_array_v(cur):
            return False
        return dr.size_v(cur) == 3 and dr.width(cur) == 1

    def _shape_problem(self, key: str, shape: tuple) -> str:
        """'' when an input of `shape` fits scene parameter `key` as it is laid out (a texture
        as its own (H, W, C); a mesh array as (rows, C) or flat); else what it takes. The value
        count alone let a (3, H, W) texture abort the process and a (W, H, 3) one or (3, N)
        vertices render another scene."""
        cur = self.params[key]
        if isinstance(cur, self._mi.TensorXf):
            want = tuple(int(d) for d in cur.shape)
            return "" if shape == want else f"takes shape {want}"
        layout = self._layouts.get(key)
        if layout:
            n, c = layout
            ok = ((n, c), (n * c,)) + (((n,),) if c == 1 else ())
            return "" if shape in ok else f"takes shape ({n}, {c})"
        return ""

    def _check_inputs(self, inputs: Mapping[str, torch.Tensor], ts: list) -> None:
        """KeyError for an unknown input name, ValueError naming an input of the wrong size or
        shape. NaN passes (an image of NaN; derivative-free fits score it as a failed
        evaluation)."""
        unknown = [n for n in inputs if n not in self.keys]
        if unknown:
            raise KeyError(f"DiffScene.render: unknown inputs {unknown}; inputs: {self._names}")
        for n, t in zip(self._names, ts):
            if t.numel() not in self._sizes[n]:
                want = " or ".join(str(k) for k in self._sizes[n])
                raise ValueError(
                    f"DiffScene.render: input {n!r} ({self.keys[n]}) has {t.numel()} values "
                    f"(shape {tuple(t.shape)}); it takes {want}"
                )
            if t.requires_grad and self._non_differentiable(self.keys[n]):
                raise ValueError(
                    f"DiffScene.render: input {n!r} ({self.keys[n]}) requires grad, but Mitsuba "
                    "does not differentiate this parameter (it is flagged non-differentiable, "
                    "as a point light's position is): give it without requires_grad (a "
                    "derivative-free fit), or differentiate another parameter"
                )
            problem = self._shape_problem(self.keys[n], tuple(t.shape))
            if problem:
                raise ValueError(
                    f"DiffScene.render: input {n!r} ({self.keys[n]}) has shape "
                    f"{tuple(t.shape)}; it {problem}"
                )

    def _assign(self, tensors) -> None:
        """Write Dr.Jit tensors into the scene parameters, keeping their AD links (flat storage
        for mesh arrays; colours unravelled or broadcast, never indexed to Python)."""
        dr, mi = self._dr, self._mi
        self._assigned = {}
        for name, t in zip(self._names, tensors):
            key = self.keys[name]
            cur = self.params[key]
            a = t.array
            if self._layouts[key]:
                value = a  # (N, C) row-major = x0, y0, z0, x1... (Mitsuba's layout)
            elif self._is_vec3(cur):
                value = dr.unravel(type(cur), a)
            elif not isinstance(cur, (mi.TensorXf, mi.Color3f)):
                value = type(cur)(a) if dr.width(a) == 1 else a
            elif isinstance(cur, mi.TensorXf):
                value = t
            else:
                value = dr.unravel(mi.Color3f, a) if dr.width(a) == 3 else mi.Color3f(a)
            self.params[key] = self._assigned[key] = value
        self.params.update()

    def _make_wrapped(self):
        mi = self._mi

        # dr.wrap, differentiable more than once; `ordered`: a one-thread backward, and a
        # one-thread forward (the film scatter-adds each pixel's samples)
        ordered = self.ordered_backward

        @functools.partial(
            bridge,
            ordered=ordered,
            ordered_forward=ordered,
            state=lambda: scene_state(
                self.params, self._touched, given=self._assigned, before=self._first_values
            ),
        )
        def fn(*tensors, sensor=0, spp=16, seed=0):
            self._assign(tensors)
            return mi.render(
                self.scene, self.params, sensor=sensor, spp=spp, seed=seed, seed_grad=seed + 1
            )

        return fn

    def set(self, key: str, value) -> None:
        """Non-differentiable in-place update of any scene parameter (e.g. a light position);
        renders made before it are still differentiated with the value they saw."""
        if key not in self._touched:  # earlier renders saved no state of it: they saw this
            self._first_values[key] = handle_copy(self.params[key])
        self._touched[key] = None
        self.params[key] = value
        self.params.update()

    def render(
        self,
        inputs: Mapping[str, torch.Tensor],
        sensor: int = 0,
        spp: Optional[int] = 16,
        seed: int = 0,
    ) -> torch.Tensor:
        """(H, W, C) float32 image, differentiable w.r.t. every tensor in `inputs`.

        spp: samples per pixel; None renders with the scene's own counts: the sensor's sampler
        and a projective integrator's `sppc` / `sppp` / `sppi`, which an explicit spp
        overrides (Mitsuba's `mi.render`)."""
        missing = [n for n in self._names if n not in inputs]
        if missing:
            raise KeyError(f"DiffScene.render: missing inputs {missing}")
        for n in self._names:
            x = inputs[n]
            if x.is_complex() if torch.is_tensor(x) else np.iscomplexobj(x):
                raise ValueError(f"DiffScene.render: input {n!r} is complex; it takes real numbers")
        ts = [
            torch.as_tensor(inputs[n], dtype=torch.float32, device=self.device).contiguous()
            for n in self._names
        ]
        self._check_inputs(inputs, ts)
        spp = 0 if spp is None else int(spp)  # 0: mi.render's "not given"
        if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
            return self._fn(*ts, sensor=int(sensor), spp=spp, seed=int(seed) % SEED_MOD)
        # forward only: no AD graph and no dr.wrap round trip (several times faster for the
        # many evaluations of a derivative-free fit)
        mi = self._mi
        self._assign([mi.TensorXf(t.detach()) for t in ts])
        img = mi.render(self.scene, sensor=int(sensor), spp=spp, seed=int(seed) % SEED_MOD)
        return img.torch().to(self.device)
