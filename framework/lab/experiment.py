"""The experiment API: ``@experiment`` and the `RunContext` an experiment function receives.

```python
@dataclass
class MyConfig:
    seed: int = 0
    quick: bool = False
    steps: int = 200

@experiment("myexp", config=MyConfig, flags={"--style": "style"})
def run_myexp(cfg: MyConfig, run: RunContext) -> dict:
    run.seed_everything()
    model = ...; opt = ...
    state = run.restore()                       # None, or the dict of the last run.checkpoint()
    if state:
        model.load_state_dict(state["model"]); opt.load_state_dict(state["opt"])
    for step in run.steps(run.start_step, cfg.steps, desc="fit"):
        ...
        run.log_scalars(step, {"loss/total": float(loss)})
        run.check_finite(step, {"total": loss})
        run.check_finite_grads(step, model)
        if step % 10 == 9 or step == cfg.steps - 1:
            run.checkpoint(step, {"model": model.state_dict(), "opt": opt.state_dict()})
    run.log_image("final/front", image_hwc_float_linear)
    return {"metric": 1.0}                       # -> summary.json
```

Resume semantics: ``run.checkpoint(step, state)`` means *step is complete*. ``run.restore()``
loads the newest checkpoint, restores the torch/numpy/random RNG states saved with it, drops
``metrics.jsonl`` records after that step and returns the saved dict with ``"step"`` added when
the experiment did not store one; ``run.start_step`` is then ``step + 1`` (0 on a fresh run).
"""

from __future__ import annotations

import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

from drlab.framework.lab import registry
from drlab.framework.lab.checkpoints import load_latest_checkpoint, save_checkpoint, set_rng_states
from drlab.framework.lab.config import check_config_class
from drlab.framework.lab.files import jsonable
from drlab.framework.lab.metrics import MetricsLog, TensorBoardLog, truncate_metrics


class NonFiniteError(RuntimeError):
    """A loss term or gradient that is NaN/Inf; the run is marked failed."""

    def __init__(self, step: int, term: str, value: Any = None, checkpoint: Any = "unknown"):
        self.step, self.term = int(step), term
        what = f" ({value})" if value is not None else ""
        if checkpoint is None:  # (it said "the last good checkpoint is kept" with none there)
            kept = "no checkpoint had been written yet"
        elif checkpoint == "unknown":
            kept = "the last good checkpoint is kept"
        else:
            kept = f"the last good checkpoint (step {checkpoint}) is kept"
        super().__init__(f"non-finite {term} at step {step}{what}; {kept}")


@dataclass
class ExperimentSpec:
    name: str
    fn: Callable
    config: type
    flags: Dict[str, str] = field(default_factory=dict)
    yaml_path: Optional[Path] = None
    doc: str = ""
    # check(cfg): the inputs the config names (user files), checked before the run directory
    # is written; raises DrlabInputError naming the key and file
    check: Optional[Callable[[Any], None]] = None
    # quick(cfg): the settings a quick=true run uses (a config or a dict by key), so that
    # `drlab run` can say which of the keys a user set quick=true caps
    quick: Optional[Callable[[Any], Any]] = None
    # loss_args: the positional arguments the experiment passes to each loss of its top-level
    # `losses:` (and `*_losses:`) dicts (("pred", "target"), ("terms",)...); a registered
    # loss that cannot take them is refused before the run directory is written
    # (`registry.loss_call_problem`)
    loss_args: Optional[tuple] = None

    @property
    def module(self) -> str:
        return self.fn.__module__


#: the flags of `drlab run` itself, which an experiment's `flags` cannot take
RESERVED_FLAGS = frozenset(
    {
        "--out",
        "--resume",
        "--config",
        "--plugin",
        "--no-tensorboard",
        "--quick",
        "--seed",
        "--help",
        "-h",
    }
)


def experiment(
    name: str,
    config: type,
    flags: Optional[Mapping[str, str]] = None,
    yaml: Optional[str] = None,
    check: Optional[Callable[[Any], None]] = None,
    quick: Optional[Callable[[Any], Any]] = None,
    loss_args: Optional[Sequence[str]] = None,
    replace: bool = False,
):
    """Register `fn(cfg, run) -> dict` as experiment `name` with dataclass config `config`.

    `flags` maps extra CLI flags to config keys (``{"--style": "style"}``: ``--style X`` is
    ``style=X``; a flag for a bool key takes no value). ``--quick`` and ``--seed N`` always
    exist. `yaml` overrides the default config file, ``config.yaml`` beside the defining module
    (``runs/NAME/config.yaml``). `check(cfg)` validates the files a config names (a user's
    meshes, images) before anything is written: `drlab run` exits 2 on its `DrlabInputError`
    and leaves no run directory behind (the config dataclass's `__post_init__` checks values;
    this is for what needs loading). `quick(cfg)`: the settings a ``quick=true`` run uses (a
    config or a dict by key); `drlab run` warns when they differ from a key the user set.
    `loss_args`: how the experiment calls the losses of its `losses:` (and `*_losses:`) dicts (e.g.
    ``("pred", "target")`` for ``fn(pred, target)``); a loss that cannot be called so is refused
    (exit 2, naming ``losses.NAME`` and the loss's signature) before anything is written.
    `replace`: take a name drlab or another plugin holds (refused otherwise, naming who).
    """
    check_config_class(config)
    flags = dict(flags or {})
    import dataclasses

    keys = {f.name for f in dataclasses.fields(config)}
    for f, key in flags.items():
        if not f.startswith("--"):
            raise TypeError(f"experiment {name}: flag {f!r} must start with --")
        if f in RESERVED_FLAGS:
            raise TypeError(f"experiment {name}: flag {f} is drlab run's own")
        if str(key).split(".")[0] not in keys:
            raise TypeError(
                f"experiment {name}: flag {f} sets {key!r}, which is not a key of "
                f"{config.__name__} ({', '.join(sorted(keys))})"
            )

    def deco(fn: Callable) -> Callable:
        spec = ExperimentSpec(
            name=name,
            fn=fn,
            config=config,
            flags=flags,
            yaml_path=Path(yaml) if yaml else None,
            doc=(fn.__doc__ or "").strip(),
            check=check,
            quick=quick,
            loss_args=None if loss_args is None else tuple(loss_args),
        )
        registry.register_experiment(name, spec, replace=replace)
        fn.__drlab_experiment__ = spec
        return fn

    return deco


def _fmt(v: Any) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f"{f:.4g}"


class RunContext:
    """What an experiment function uses to log, checkpoint and resume (see module docstring)."""

    def __init__(
        self,
        out: Path,
        cfg: Any,
        experiment_name: str = "",
        *,
        tensorboard: bool = True,
        keep_checkpoints: int = 2,
        progress: Optional[bool] = None,
        progress_every_s: float = 10.0,
    ):
        self.out = Path(out)
        self.cfg = cfg
        self.experiment = experiment_name
        self.start_step = 0
        self.resumed_from: Optional[int] = None
        self.keep_checkpoints = keep_checkpoints
        self._progress = sys.stdout.isatty() if progress is None else progress
        self._progress_every_s = progress_every_s
        self._last_scalars: Dict[str, Any] = {}  # the latest logged step's values
        self._last_scalars_step: Optional[int] = None
        self._last_ckpt_step: Optional[int] = None
        #: steps the `steps()` loops of this invocation have run (a resume whose new config runs
        #: none has results that are all the checkpoint's config's)
        self.steps_run = 0
        (self.out / "images").mkdir(parents=True, exist_ok=True)
        self.metrics = MetricsLog(self.out / "metrics.jsonl")
        self._tb_enabled = tensorboard
        self._tb: Optional[TensorBoardLog] = None
        self.resuming = False  # set by the runner for --resume
        self._restored = False
        #: the checkpoint the runner loaded (and checked) before the run started, or None
        self.preloaded_checkpoint: Optional[dict] = None
        #: called once when the run has started: the first step, log or checkpoint (the
        #: runner commits a resumed run's config.yaml then, not before)
        self.on_started: Optional[Callable[[], None]] = None

    # ---------------------------------------------------------------- seeds and resume
    def seed_everything(self, seed: Optional[int] = None) -> int:
        """Seed torch, numpy and random with `seed` (default ``cfg.seed``); returns it."""
        import torch

        seed = int(getattr(self.cfg, "seed", 0) if seed is None else seed)
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
        return seed

    def _started(self) -> None:
        hook, self.on_started = self.on_started, None
        if hook is not None:
            hook()

    def restore(self) -> Optional[dict]:
        """The dict of the newest checkpoint (RNG states restored, later metrics dropped).

        Checkpoints load as data only (`checkpoints.load_checkpoint`); a refused one raises
        `CheckpointError`. Corrupt lines in the middle of metrics.jsonl are kept (and reported
        on stderr), only a torn last line is dropped."""
        if self.preloaded_checkpoint is not None:
            ck, self.preloaded_checkpoint = self.preloaded_checkpoint, None
        else:
            ck = load_latest_checkpoint(self.out)
        self._restored = True
        self.metrics.flush()
        if ck is None:
            truncate_metrics(self.out, -1)
            self._reopen_metrics()
            self.start_step = 0
            return None
        step = int(ck["step"])
        set_rng_states(ck["rng"])
        truncate_metrics(self.out, step)
        self._reopen_metrics()
        self.start_step = step + 1
        self.resumed_from = step
        self._last_ckpt_step = step
        state = ck["state"]
        if isinstance(state, dict) and "step" not in state:
            state = dict(state)
            state["step"] = step
        return state

    def restore_none(self) -> None:
        """Start over in a resumed directory: drop all metrics (used when restore() is not)."""
        self._restored = True
        self.metrics.flush()
        truncate_metrics(self.out, -1)
        self._reopen_metrics()

    def _reopen_metrics(self) -> None:
        self.metrics.close()
        self.metrics = MetricsLog(self.out / "metrics.jsonl")

    # ------------------------------------------------------------------------- logging
    def _tensorboard(self) -> Optional[TensorBoardLog]:
        if self._tb is None and self._tb_enabled:
            self._tb = TensorBoardLog(self.out / "tb", purge_step=self.start_step or None)
        return self._tb

    def log_scalars(self, step: int, values: Mapping[str, Any]) -> None:
        """One record per step in metrics.jsonl (+ TensorBoard scalars)."""
        if self.resuming and not self._restored:  # resumed, but the experiment restarts at 0
            self.restore_none()
        self._started()
        vals = {k: jsonable(v) for k, v in values.items()}
        self.metrics.log(step, vals)
        # the progress line shows the latest step's values: keys kept from earlier steps showed
        # a term that had stopped being logged (neo3df's first stage) in place of the live ones
        if step != self._last_scalars_step:
            self._last_scalars = {}
            self._last_scalars_step = step
        self._last_scalars.update(vals)
        tb = self._tensorboard()
        if tb:
            tb.scalars(step, {k: v for k, v in vals.items() if isinstance(v, (int, float))})

    def log_image(self, name: str, image: Any, step: Optional[int] = None) -> Path:
        """``images/NAME.exr`` (float32 linear) + ``images/NAME.png`` (sRGB); returns the PNG."""
        from drlab.framework.imaging.files import write_image
        from drlab.framework.imaging.previews import preview

        self._started()
        exr, png = write_image(self.out / "images" / name, image)
        tb = self._tensorboard()
        if tb:
            tb.image(name, preview(image), step if step is not None else 0)
        return png

    def log_mesh(self, name: str, vertices: Any, faces: Any, fmt: str = "ply") -> Path:
        """``meshes/NAME.ply`` (or ``.obj``), vertex order kept (`geometry.mesh.save_mesh`)."""
        from drlab.framework.geometry.mesh import Mesh, save_mesh

        self._started()
        v = vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else vertices
        f = faces.detach().cpu().numpy() if hasattr(faces, "detach") else faces
        mesh = Mesh(np.asarray(v, np.float64), np.asarray(f, np.int64), name=name)
        return save_mesh(self.out / "meshes" / f"{name}.{fmt}", mesh)

    # ------------------------------------------------------------------------ guards
    def check_finite(self, step: int, terms: Mapping[str, Any]) -> None:
        """Raise `NonFiniteError` naming the first term (tensor or float) that is NaN/Inf."""
        for name, v in terms.items():
            if v is None:
                continue
            if hasattr(v, "detach"):
                import torch

                t = v.detach()
                if not bool(torch.isfinite(t).all()):
                    raise NonFiniteError(
                        step,
                        f"loss term {name!r}",
                        _fmt(t.flatten()[~torch.isfinite(t.flatten())][0]),
                        self._last_ckpt_step,
                    )
            else:
                arr = np.asarray(v, dtype=np.float64).ravel()
                bad = ~np.isfinite(arr)
                if bad.any():  # (the message named the first entry, finite or not)
                    raise NonFiniteError(
                        step, f"loss term {name!r}", _fmt(arr[bad][0]), self._last_ckpt_step
                    )

    def check_finite_grads(self, step: int, params: Any) -> None:
        """Raise `NonFiniteError` naming the first parameter whose ``.grad`` is NaN/Inf.

        `params`: a torch module, a dict name -> tensor, or an iterable of tensors.
        """
        import torch

        if isinstance(params, torch.nn.Module):
            items: Iterable = params.named_parameters()
        elif isinstance(params, Mapping):
            items = params.items()
        elif isinstance(params, torch.Tensor):
            items = [("param", params)]
        else:
            items = ((f"param[{i}]", p) for i, p in enumerate(params))
        for name, p in items:
            g = getattr(p, "grad", None)
            if g is not None and not bool(torch.isfinite(g).all()):
                raise NonFiniteError(step, f"gradient of {name!r}", checkpoint=self._last_ckpt_step)

    # --------------------------------------------------------------------- checkpoints
    def checkpoint(self, step: int, state: Dict[str, Any]) -> Path:
        """Save `state` (+ RNG states) as the checkpoint of completed step `step` (atomic)."""
        self._started()
        self.metrics.flush(sync=True)
        path = save_checkpoint(self.out, step, state, keep=self.keep_checkpoints)
        self._last_ckpt_step = int(step)
        return path

    # ------------------------------------------------------------------------ progress
    def steps(self, start: int, stop: int, desc: str = "") -> Iterator[int]:
        """``range(start, stop)`` with a progress bar (TTY) or plain periodic lines."""
        start, stop = int(start), int(stop)
        self._started()
        label = f"[{self.experiment}] {desc}".strip()
        if self._progress and stop > start:
            from tqdm import tqdm

            bar = tqdm(
                range(start, stop),
                desc=label,
                initial=0,
                total=stop - start,
                dynamic_ncols=True,
                leave=True,
            )
            for step in bar:
                self.steps_run += 1
                yield step
                if self._last_scalars:
                    bar.set_postfix(
                        {k: _fmt(v) for k, v in list(self._last_scalars.items())[:4]}, refresh=False
                    )
            bar.close()
            return
        n = stop - start
        every = max(1, n // 10)
        t0 = last = time.time()
        for i, step in enumerate(range(start, stop)):
            self.steps_run += 1
            yield step
            now = time.time()
            if i == n - 1 or (i + 1) % every == 0 or now - last > self._progress_every_s:
                last = now
                vals = " ".join(f"{k}={_fmt(v)}" for k, v in list(self._last_scalars.items())[:4])
                print(f"{label} {step + 1}/{stop} {vals} ({now - t0:.1f}s)", flush=True)

    # --------------------------------------------------------------------------- close
    def close(self) -> None:
        self.metrics.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None
