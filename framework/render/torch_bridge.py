"""Calling a Dr.Jit function on torch tensors, differentiably, as often as torch asks.

`dr.wrap(source="torch", target="drjit")` runs its backward with Dr.Jit's default AD flags,
which destroy the recorded graph: a second backward through the same output (torch's
`retain_graph=True`, `torch.autograd.grad` once per loss term, a Hessian-vector product) then
silently returns the FIRST call's input gradient, whatever gradient arrives from above
(measured on the normals pass: every later call returned the first gradient exactly). `bridge`
is the same conversion with a backward that keeps the graph's edges and clears only the
gradients (`dr.ADFlag.ClearVertices`, and the inputs' own gradients, which Dr.Jit otherwise
accumulates across traversals), so every backward propagates its own output gradient.
The graph lives as long as torch's does (until the output tensor and its autograd node go).

    @bridge
    def shade(verts, prim, seed=0):   # Dr.Jit tensors in (mi.TensorXf / TensorXi), one out
        ...
    img = shade(verts_torch, prim_torch, seed=3)   # a torch tensor, differentiable in verts

Tensor arguments are positional (float32 or int32 torch tensors); keyword arguments are passed
through unchanged (seeds, flags). The function returns one Dr.Jit tensor. `bridge(fn,
ordered=True)` runs the backward on one Dr.Jit thread (gradients with the same bits every run).

A Mitsuba render's backward (`mi.render`'s custom op) re-renders the scene as it is WHEN the
backward runs, into the scene parameters it then holds. A function that renders a shared scene
(`DiffScene`, the `shaded` pass) therefore passes `state=`: called right after each forward, it
returns a `restore()` that puts that call's parameters back (returning an `undo()`), and the
backward runs between the two. Without it, of two renders made before one backward the first got
a gradient of exactly zero (its inputs were no longer in the scene): measured, a loss over two
seeds got half its albedo gradient (`tests/test_diff_scene_user_scenes.py`).
"""

from __future__ import annotations

import functools
from typing import Callable, Iterable, Mapping, Optional

import torch


def _to_drjit(t: torch.Tensor):
    import mitsuba as mi

    t = t.detach().contiguous()
    if t.dtype == torch.float32:
        return mi.TensorXf(t)
    if t.dtype == torch.int32:
        return mi.TensorXi(t)
    raise TypeError(f"bridge: tensors must be float32 or int32, got {t.dtype}")


def new_scope() -> None:
    """A fresh Dr.Jit variable scope (as dr.wrap opens): no common-subexpression reuse of
    variables mapped onto torch memory that torch may since have reused."""
    import drjit as dr

    for b in (dr.JitBackend.LLVM, dr.JitBackend.CUDA):
        if dr.has_backend(b):
            dr.detail.new_scope(b)


class _Bridge(torch.autograd.Function):
    @staticmethod
    def forward(ctx, fn, ordered, kwargs, *tensors):
        import drjit as dr

        from drlab.framework.render.backend import render_threads

        ordered_backward, ordered_forward, state, retrace = ordered
        new_scope()
        inputs = [_to_drjit(t) for t in tensors]
        ctx.diff = [t.requires_grad and t.dtype.is_floating_point for t in tensors]
        if not retrace:
            for x, d in zip(inputs, ctx.diff):
                if d:
                    dr.enable_grad(x)
        # the function's kernels are traced here and run at .torch(): both on one thread when
        # the forward is ordered
        with render_threads(1 if ordered_forward else None):
            with torch.enable_grad():  # the function may itself use torch
                out = fn(*inputs, **kwargs)
            res = out.torch().clone()  # own memory: Dr.Jit may reuse the output's buffer
        ctx.ordered, ctx.ordered_forward, ctx.retrace = ordered_backward, ordered_forward, retrace
        if retrace:  # no graph kept: the backward traces a fresh one from the same inputs
            ctx.fn, ctx.kwargs, ctx.inputs, ctx.output = fn, kwargs, None, None
            ctx.save_for_backward(*tensors)  # torch refuses the backward if one changed since
        else:
            ctx.inputs, ctx.output = inputs, out
            # the Dr.Jit inputs share the tensors' memory: saved, so that torch refuses a
            # backward after one changed in place (an optimiser step between two backwards of one
            # render), which had read the new values into the old graph (a gradient off by 1e6)
            ctx.save_for_backward(*tensors)
        ctx.restore = state() if state is not None else None
        new_scope()
        return res

    @staticmethod
    def backward(ctx, grad):
        if torch.is_grad_enabled():  # a create_graph=True backward
            # the gradient comes from Dr.Jit, with no torch graph: torch would differentiate
            # it as a constant (a depth pass's d^T H d came out 0.0 against 834.7 by finite
            # differences), and `once_differentiable` is no refusal where the second
            # derivative's path reaches the vertices through torch code after the bridge
            raise RuntimeError(
                "drlab render passes have no second derivatives: their gradients come from "
                "Dr.Jit without a torch graph; differentiate them without create_graph=True"
            )
        import drjit as dr
        import mitsuba as mi

        from drlab.framework.render.backend import render_threads

        saved = ctx.saved_tensors  # torch's check: no input changed in place since the forward
        if not any(ctx.diff):
            return (None, None, None) + (None,) * len(ctx.diff)
        new_scope()
        undo = ctx.restore() if ctx.restore is not None else None  # this call's scene
        try:
            if ctx.retrace:
                inputs = [_to_drjit(t) for t in saved]
                for x, d in zip(inputs, ctx.diff):
                    if d:
                        dr.enable_grad(x)
                # the forward again, on the forward's threads (the same values as then); only
                # the traversal below runs on one thread when the backward is ordered
                with render_threads(1 if ctx.ordered_forward else None):
                    with torch.enable_grad():
                        output = ctx.fn(*inputs, **ctx.kwargs)
                    dr.sync_thread()
                flags = dr.ADFlag.Default  # traversed once, then released
            else:
                inputs, output = ctx.inputs, ctx.output
                # keep the edges (a later backward traverses them again), clear the gradients
                flags = dr.ADFlag.ClearVertices
            with render_threads(1 if ctx.ordered else None):
                wanted = [x for x, d in zip(inputs, ctx.diff) if d]
                dr.set_grad(output, mi.TensorXf(grad.detach().float().contiguous()))
                # the whole graph below the output, not `dr.backward_to(inputs)`: that walks
                # only what the forward recorded, so a variable the restore made since (a
                # 3-channel bitmap's 4-channel copy of its input) kept its gradient, and the
                # texture's gradient was exactly zero
                dr.enqueue(dr.ADMode.Backward, output)
                dr.traverse(dr.ADMode.Backward, flags)
                it = iter([dr.grad(x) for x in wanted])
                out = [next(it).torch().clone() if d else None for d in ctx.diff]
        finally:
            if undo is not None:
                undo()  # the scene as the caller last left it
        for x in wanted:  # the inputs' gradients accumulate across traversals: reset them
            dr.clear_grad(x)
        new_scope()
        return (None, None, None, *out)


def handle_copy(value):
    """A new Dr.Jit array (or Transform) naming the same variables as `value`; a value of a type
    that cannot copy itself is kept as it is."""
    try:
        return type(value)(value)
    except Exception:  # noqa: BLE001  (plain Python values and other parameter types)
        return value


def scene_state(
    params,
    keys: Iterable[str],
    given: Optional[Mapping] = None,
    before: Optional[Mapping] = None,
) -> Callable[[], Callable[[], None]]:
    """`restore` for the current values of `keys` in Mitsuba `SceneParameters` `params`:
    `restore()` writes them back (and `params.update()`s) and returns an `undo()` that writes
    back the values it replaced. For `bridge(..., state=lambda: scene_state(params, keys))`.

    given: the values the function itself assigned to some keys in this call, restored as
    those very variables. Reading a parameter back may give a converted copy that the render's
    backward does not lead back through: a 3-channel bitmap's data (Mitsuba stores it padded
    to 4 channels) read back and restored gave every earlier render a texture gradient of
    exactly zero; `undo` leaves them (the function's next call assigns them anew).

    before: a mapping, read when `restore()` runs, from keys that were not yet among `keys`
    when this state was saved to the value they had until then (`DiffScene.set` on a key for
    the first time): restored too, so a render keeps the value it saw."""
    # copies of the handles: `params[k]` is the scene's own field, which later updates change
    # in place (the Dr.Jit variables it names are reference-counted, not copied)
    saved = {k: handle_copy(params[k]) for k in keys}
    saved.update(given or {})
    # the function assigns these at every call, so `undo` need not put them back; reading a
    # 3-channel bitmap's data back and writing it again crashed Mitsuba (a segfault in
    # `params.update()`)
    fresh_each_call = frozenset(given or ())

    def put(values: dict) -> None:
        for k, v in values.items():
            params[k] = v  # a no-op where the same variable is still there
        params.update()

    def restore() -> Callable[[], None]:
        values = {k: v for k, v in (before or {}).items() if k not in saved}
        values.update(saved)
        now = {k: handle_copy(params[k]) for k in values if k not in fresh_each_call}
        put(values)
        return lambda: put(now)

    return restore


def bridge(
    fn: Callable,
    ordered: bool = False,
    ordered_forward: bool = False,
    state: Optional[Callable[[], Callable[[], Callable[[], None]]]] = None,
    retrace: bool = False,
) -> Callable:
    """Decorate a Dr.Jit function of Dr.Jit tensors (returning one Dr.Jit tensor) so that it
    takes and returns torch tensors and can be differentiated any number of times (module
    docstring). `ordered`: its backward runs on one Dr.Jit thread, so that the gradients
    scatter-added into an input (a gather's adjoint: every sample that reads vertex i adds to
    vertex i's gradient) are summed in one order and have the same bits in every run; with
    several threads they are added in the order the threads finish. `ordered_forward`: the
    forward too, for functions whose forward scatter-adds (`mi.render` accumulating a pixel's
    samples into its film: measured, 1 run in 5 of `drlab render --passes shaded` had other
    last bits in ~1 % of the pixels). `state`: for functions that render a shared Mitsuba
    scene, called after each forward; returns the `restore` its backward needs (module
    docstring; `scene_state`). `retrace`: no AD graph is recorded in the forward; each backward
    calls `fn` again on the saved inputs and traverses that fresh graph once (for a function
    cheap to re-run whose graph Dr.Jit should not traverse more than once: the ray cast's
    shading, whose packet gathers crashed Dr.Jit 1.5 in the 4th traversal of a retained
    graph)."""

    @functools.wraps(fn)
    def call(*tensors: torch.Tensor, **kwargs):
        return _Bridge.apply(fn, (ordered, ordered_forward, state, retrace), kwargs, *tensors)

    return call
