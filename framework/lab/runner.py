"""``drlab run EXPERIMENT [--flags] [key=value ...] [--out DIR] [--resume DIR]``.

Options: ``--out DIR`` (default ``runs/out/EXPERIMENT/TIMESTAMP``), ``--resume DIR`` (continue
the run in DIR from its last checkpoint; extra ``key=value`` overrides are applied on top of
its saved config), ``--config FILE.yaml`` (merged after ``runs/EXPERIMENT/config.yaml``),
``--plugin MODULE_OR_FILE`` (repeatable; also ``DRLAB_PLUGINS``), ``--no-tensorboard``,
``--quick``, ``--seed N`` and the experiment's own flags. ``drlab run EXPERIMENT --help`` lists
the config keys. Exit codes: 0 done, 1 failed (status file says why), 2 bad input (nothing
written), 130/143 interrupted.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

from drlab.framework.atomic import atomic_write_text, check_writable_dir, out_path
from drlab.framework.errors import DrlabInputError
from drlab.framework.lab import config as cfgmod
from drlab.framework.lab import registry
from drlab.framework.lab.checkpoints import load_latest_checkpoint
from drlab.framework.lab.files import (
    jsonable,
    read_json,
    read_json_strict,
    read_text_strict,
    write_json,
)
from drlab.framework.lab.rundir import (
    STATUS_DONE,
    STATUS_FAILED,
    STATUS_RUNNING,
    RunDirError,
    RunLock,
    environment,
    is_run_dir,
    read_status,
    write_status,
)

USAGE = (
    "usage: drlab run EXPERIMENT [--quick] [--seed N] [--EXPERIMENT-FLAGS] [key=value ...] "
    "[--out DIR | --resume DIR] [--config FILE.yaml] [--plugin MODULE_OR_FILE] "
    "[--no-tensorboard]"
)


@dataclass
class RunArgs:
    experiment: Optional[str] = None
    out: Optional[Path] = None
    resume: Optional[Path] = None
    overrides: List[str] = field(default_factory=list)
    plugins: List[str] = field(default_factory=list)
    config_files: List[Path] = field(default_factory=list)
    tensorboard: bool = True
    help: bool = False
    rest: List[str] = field(default_factory=list)


def _take_value(argv: List[str], i: int, opt: str) -> tuple:
    a = argv[i]
    if "=" in a and a.startswith("--"):
        return a.split("=", 1)[1], i + 1
    if i + 1 >= len(argv):
        raise DrlabInputError(f"option {opt} needs a value")
    return argv[i + 1], i + 2


def nonfinite_keys(tree, prefix: str = "") -> List[str]:
    """Dotted keys of the NaN / inf floats in a nested dict / list summary (list items as
    ``key.0``)."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree)
    out: List[str] = []
    for k, v in items:
        key = f"{prefix}{k}"
        if isinstance(v, (dict, list, tuple)):
            out += nonfinite_keys(v, key + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            out.append(f"{key}={v}")
    return out


def tensorboard_from_env() -> bool:
    """TensorBoard logging unless ``DRLAB_TENSORBOARD`` is 0, false or no (``drlab run`` and
    ``drlab sweep``; ``--no-tensorboard`` turns it off too)."""
    return os.environ.get("DRLAB_TENSORBOARD", "1").strip().lower() not in ("0", "false", "no")


def parse_args(argv: Sequence[str]) -> RunArgs:
    """First pass: the options every experiment has; experiment flags stay in `rest`."""
    argv = list(argv)
    a = RunArgs(tensorboard=tensorboard_from_env())
    i = 0
    while i < len(argv):
        arg = argv[i]
        opt = arg.split("=", 1)[0] if arg.startswith("--") else arg
        if opt in ("-h", "--help"):
            a.help, i = True, i + 1
        elif opt == "--out":
            v, i = _take_value(argv, i, opt)
            a.out = Path(v)
        elif opt == "--resume":
            v, i = _take_value(argv, i, opt)
            a.resume = Path(v)
        elif opt == "--plugin":
            v, i = _take_value(argv, i, opt)
            a.plugins.append(v)
        elif opt == "--config":
            v, i = _take_value(argv, i, opt)
            a.config_files.append(Path(v))
        elif opt == "--no-tensorboard":
            a.tensorboard, i = False, i + 1
        elif not arg.startswith("-") and "=" not in arg and a.experiment is None:
            a.experiment, i = arg, i + 1
        else:
            a.rest.append(arg)
            i += 1
    return a


def _field_types(cls: type) -> Dict[str, Any]:
    import dataclasses

    return {f.name: f.type for f in dataclasses.fields(cls)}


def experiment_overrides(spec, rest: Sequence[str]) -> List[str]:
    """Turn ``--quick``, ``--seed N`` and the experiment's flags into ``key=value`` overrides."""
    flags = {"--quick": "quick", "--seed": "seed", **spec.flags}
    types = _field_types(spec.config)
    out, i, rest = [], 0, list(rest)
    while i < len(rest):
        arg = rest[i]
        if arg.startswith("--"):
            opt = arg.split("=", 1)[0]
            no = opt.startswith("--no-") and f"--{opt[5:]}" in flags
            key = flags.get(f"--{opt[5:]}" if no else opt)
            if key is None:
                known = ", ".join(
                    sorted(
                        set(flags)
                        | {"--out", "--resume", "--config", "--plugin", "--no-tensorboard"}
                    )
                )
                raise DrlabInputError(
                    f"unknown option {opt} for experiment {spec.name}; options: {known}"
                )
            top = key.split(".")[0]
            is_bool = types.get(top) in (bool, "bool") and "." not in key
            if is_bool and "=" not in arg:
                out.append(f"{key}={'false' if no else 'true'}")
                i += 1
            else:
                v, i = _take_value(rest, i, opt)
                out.append(f"{key}={v}")
        elif "=" in arg:
            out.append(arg)
            i += 1
        else:
            raise DrlabInputError(f"unexpected argument {arg!r} (overrides are key=value)")
    return out


def default_out(name: str) -> Path:
    base = Path.cwd() / "runs" / "out" / name
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    p, n = base / stamp, 1
    while p.exists():
        n += 1
        p = base / f"{stamp}-{n}"
    return p


@dataclass
class Prepared:
    spec: Any
    cfg: Any  # dataclass instance
    cfg_dict: dict
    out: Path
    resume: bool
    overrides: List[str]
    argv: List[str]
    tensorboard: bool = True
    already_done: bool = False
    checkpoint: Optional[dict] = None  # the newest checkpoint of a resumed run, loaded as data
    was_done: bool = False  # resuming a finished run (status done, summary.json) to change it
    changed: List[str] = field(default_factory=list)  # resume: "key old -> new" vs config.yaml
    plugins: List[dict] = field(default_factory=list)  # run.json's plugin records (resume loads)
    inputs: Dict[str, Dict[str, str]] = field(default_factory=dict)  # `input_files`, for run.json


def load_saved_config(path: Path) -> dict:
    """The saved ``config.yaml`` of a run being resumed: a non-empty YAML mapping, else a
    `RunDirError` naming the file (an empty file must not resume with the defaults)."""
    import yaml

    text = read_text_strict(path, RunDirError)
    if text is None or not text.strip():
        raise RunDirError(
            f"--resume {path.parent}: {path.name} is empty (the run's saved config); "
            "restore it, or start a new run with --out"
        )
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RunDirError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise RunDirError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def prepare(
    name: Optional[str],
    overrides: Sequence[str] = (),
    out: Optional[Path] = None,
    resume: Optional[Path] = None,
    *,
    config_files: Sequence[Path] = (),
    plugins: Sequence[str] = (),
    tensorboard: bool = True,
    argv: Sequence[str] = (),
    rest: Sequence[str] = (),
    auto_resume: bool = False,
) -> Prepared:
    """Validate everything (experiment, flags, config, directory) without writing anything.

    `auto_resume`: resume when `out` already holds a run of this experiment (used by sweeps).
    """
    registry.load_plugins(plugins)
    if resume is not None and out is not None and Path(out).resolve() != Path(resume).resolve():
        raise DrlabInputError("give either --out DIR or --resume DIR, not both")
    run_dir = Path(resume if resume is not None else out) if (resume or out) else None
    if auto_resume and run_dir is not None and is_run_dir(run_dir):
        resume = run_dir
    base = None
    if resume is not None:
        resume = Path(resume)
        if not is_run_dir(resume):
            raise RunDirError(f"--resume {resume}: not a run directory (no config.yaml/run.json)")
        info = read_json_strict(resume / "run.json", dict, RunDirError) or {}
        saved = info.get("experiment")
        if saved is not None and not isinstance(saved, str):
            raise RunDirError(f"{resume / 'run.json'}: 'experiment' must be a name, got {saved!r}")
        if name and saved and name != saved:
            raise RunDirError(f"--resume {resume}: holds a run of {saved!r}, not {name!r}")
        name = name or saved
        base = load_saved_config(resume / "config.yaml")
        # the plugins the run was started with, before its experiment and losses are looked up
        registry.load_recorded_plugins(info.get("plugins"), str(resume / "run.json"))
    if not name:
        raise DrlabInputError("missing EXPERIMENT; " + USAGE)
    spec = registry.get_experiment(name)
    ovr = list(overrides) + experiment_overrides(spec, rest)
    cfg, cfg_dict = cfgmod.load_experiment_config(
        spec,
        ovr,
        config_files,
        base=base,
        base_where=None if resume is None else f"saved config {Path(resume) / 'config.yaml'}",
    )
    check_loss_names(cfg_dict)
    check_loss_calls(cfg_dict, spec.loss_args)
    if spec.check is not None:  # the files the config names, before the run dir is written
        try:
            spec.check(cfg)
        except DrlabInputError as exc:
            started = (info.get("cwd") if resume is not None else None) or os.getcwd()
            if Path(started) != Path(os.getcwd()):  # a relative path of config.yaml, elsewhere
                raise DrlabInputError(
                    f"{exc} (the run was started in {started}, and its config's relative paths "
                    "are read from the current directory: resume from there)"
                ) from None
            raise
        except Exception as exc:  # np.load, PIL, open...: what the check met is the input's
            one = " ".join(str(exc).split())
            raise DrlabInputError(
                f"{spec.name}: the config's check failed: {type(exc).__name__}: {one}"
            ) from None
    if spec.quick is not None and getattr(cfg, "quick", False):
        warn_quick_caps(spec.quick, cfg, ovr)
    already_done = False
    checkpoint = None
    inputs: Dict[str, Dict[str, str]] = {}
    if resume is None:
        inputs = input_files(cfg_dict)
        run_dir = out_path(out) if out is not None else default_out(name)
        check_writable_dir(run_dir, "--out")  # first: a name too long fails exists() too
        if run_dir.exists():
            if is_run_dir(run_dir):
                raise RunDirError(
                    f"--out {run_dir}: already holds a run; continue it with --resume {run_dir}"
                )
            if run_dir.is_file() or not run_dir.is_dir() or any(run_dir.iterdir()):
                raise RunDirError(f"--out {run_dir}: exists and is not an empty directory")
    else:
        check_writable_dir(resume, "--resume")
        state, _ = read_status(resume)
        was_done = state == STATUS_DONE and (Path(resume) / "summary.json").exists()
        # overrides that resolve to the saved config change nothing: a no-op as well
        # (a --config file counts as overrides: it was ignored on a done run, "nothing to do")
        already_done = was_done and ((not ovr and not config_files) or _same_config(cfg_dict, base))
        if not already_done:  # data-only load, refused before anything is written
            inputs = input_files(cfg_dict)
            check_inputs_unchanged(info.get("inputs"), inputs, f"--resume {resume}")
            checkpoint = load_latest_checkpoint(resume)
    return Prepared(
        spec,
        cfg,
        cfg_dict,
        Path(run_dir),
        resume is not None,
        ovr,
        list(argv),
        tensorboard,
        already_done,
        checkpoint,
        was_done=resume is not None and was_done and not already_done,
        changed=config_changes(base, cfg_dict) if resume is not None else [],
        plugins=registry.plugin_records(
            info.get("plugins") if resume is not None else None, plugins
        ),
        inputs=inputs,
    )


def input_files(cfg_dict: dict) -> Dict[str, Dict[str, str]]:
    """{dotted key (``key[i]`` for a list's or a comma list's i-th): {"path": resolved path,
    "sha256": hex}} of the config values that name existing files (a user's meshes, label
    maps, images): run.json keeps them, so that a resume can tell when one changed."""
    from drlab.framework.lab.files import file_sha256

    out: Dict[str, Dict[str, str]] = {}
    for key, v in cfgmod.flatten_dotted(json.loads(json.dumps(jsonable(cfg_dict)))).items():
        parts = v if isinstance(v, list) else v.split(",") if isinstance(v, str) else []
        for i, part in enumerate(parts):
            if not isinstance(part, str) or not part.strip() or "\n" in part:
                continue
            path = Path(part.strip()).expanduser()
            try:
                if not path.is_file():
                    continue
                digest = file_sha256(path)
            except OSError:
                continue
            name = key if len(parts) == 1 else f"{key}[{i}]"
            out[name] = {"path": str(path.resolve()), "sha256": digest}
    return out


def check_inputs_unchanged(saved: Any, now: Dict[str, Dict[str, str]], where: str) -> None:
    """A `RunDirError` when a file the run was started with (run.json's ``inputs``, `saved`)
    is named by the resumed config too (`now`, `input_files`) but its content changed: the
    resumed steps would learn from another file than the checkpoint's (measured: a LeGO run
    trained 20 steps on one exemplar and 40 on another, and said nothing)."""
    if not isinstance(saved, dict):
        return
    for key, rec in now.items():
        old = saved.get(key)
        if (
            isinstance(old, dict)
            and old.get("path") == rec["path"]
            and old.get("sha256") != rec["sha256"]
        ):
            raise RunDirError(
                f"{where}: {key}'s file {rec['path']} changed since the run started (the resumed "
                "steps would learn from another file than the checkpoint's); put it back, or "
                "start a new run with --out"
            )


def config_changes(saved: Optional[dict], cfg_dict: dict) -> List[str]:
    """``["key old -> new", ...]``: the dotted keys a resume's overrides change in the saved
    config (what the resumed run does differently), sorted."""
    norm = lambda d: cfgmod.flatten_dotted(json.loads(json.dumps(jsonable(d or {}))))  # noqa: E731
    a, b = norm(saved), norm(cfg_dict)
    return [
        f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)
    ]


def _same_config(cfg_dict: dict, saved: Optional[dict]) -> bool:
    """Whether a resolved config equals a run's saved ``config.yaml`` (compared as JSON, so
    1 and 1.0 are the same value)."""
    norm = lambda d: json.loads(json.dumps(jsonable(d), sort_keys=True))  # noqa: E731
    return saved is not None and norm(cfg_dict) == norm(saved)


#: where a resumed run's config change moves the summary of the config before it
PREVIOUS_SUMMARY = "summary.before_resume.json"
#: the files a resume with a changed config puts back when it is refused after running (it ran
#: no step under the new config)
DONE_RUN_FILES = (
    "config.yaml",
    "run.json",
    "env.json",
    "status",
    "summary.json",
    PREVIOUS_SUMMARY,
    "metrics.jsonl",
)


def _all_files(out: Path) -> set:
    return {f for f in out.rglob("*") if f.is_file() and f.name != ".lock"}


def _snapshot(out: Path, names: Sequence[str]) -> Dict[str, Any]:
    """{name: bytes} of the files `names` of `out` that exist, and the set of every file there
    (TensorBoard events, images, meshes...)."""
    snap: Dict[str, Any] = {n: (out / n).read_bytes() for n in names if (out / n).is_file()}
    return {"files": snap, "all": _all_files(out)}


def _put_back(out: Path, snap: Dict[str, Any]) -> None:
    """Write the snapshot's files back (atomically) and drop the files made since (TensorBoard
    events, the images and meshes an experiment writes after its loop)."""
    from drlab.framework.atomic import atomic_write_bytes

    for name, data in snap["files"].items():
        atomic_write_bytes(out / name, data)
    for f in _all_files(out) - snap["all"]:
        f.unlink(missing_ok=True)


def _failed(out: Path, msg: str, rc: int = 2, refused: bool = True) -> Dict[str, Any]:
    """The result of a run that did not finish; `refused`: a resume refused after it ran, with
    nothing changed (the files were put back, the status file says what it said before)."""
    return {
        "status": STATUS_FAILED,
        "rc": rc,
        "summary": None,
        "error": msg,
        "run_dir": str(out),
        "refused": refused,
    }


def _no_step_error(p: Prepared, step: int) -> Dict[str, Any]:
    """The result of a run resumed from its checkpoint at `step` with overrides under which it
    ran no step (a new lr on a finished run, fewer steps than the checkpoint's, a run stopped
    after its last checkpoint): its results would be those of the checkpoint's config."""
    ovr = " ".join(p.overrides)
    if p.was_done:
        msg = (
            f"RunDirError: --resume {p.out}: the run is done (last checkpoint step {step}) and "
            f"with {ovr} it ran no further step, so its results were kept as they were; start "
            "a new run with --out for another config"
        )
    else:
        msg = (
            f"RunDirError: --resume {p.out}: resumed from its checkpoint at step {step}, with "
            f"{ovr} it ran no further step, so its results would be those of the config it was "
            "checkpointed with; the run was kept as it was: continue it without those "
            "overrides, or start a new run with --out for that config"
        )
    return _failed(p.out, msg)


def warn_quick_caps(quick: Callable, cfg: Any, overrides: Sequence[str]) -> None:
    """One warning naming each top-level key given as `key=value` that ``quick=true`` runs at
    another value (`quick(cfg)`: the experiment's quick settings, a config or a dict); a
    smoke run keeps its caps, but not silently."""
    import copy
    import warnings

    eff = quick(copy.deepcopy(cfg))
    used = eff if isinstance(eff, dict) else vars(eff)
    asked = {o.split("=", 1)[0].strip() for o in overrides if "=" in o}
    capped = [
        f"{k}={getattr(cfg, k)!r} -> {used[k]!r}"
        for k in sorted(asked)
        if k in used and hasattr(cfg, k) and used[k] != getattr(cfg, k)
    ]
    if capped:
        warnings.warn(
            f"quick=true runs {', '.join(capped)} (a smoke run's caps; without quick=true "
            "they run as set)",
            stacklevel=2,
        )


def check_loss_names(cfg_dict: dict, prefix: str = "") -> None:
    """Every ``losses: {name: weight}`` dict of a config (and ``*_losses``, e.g. NEO-3DF's
    ``joint_losses``) must name registered losses with finite weights >= 0: a `ConfigError`
    naming the key otherwise (a negative weight maximises its loss: `joint_losses={soft_iou:
    -1}` had run, pushing the fit away from its target)."""
    from drlab.framework.errors import ConfigError

    for k, v in cfg_dict.items():
        if not isinstance(v, dict):
            continue
        if k == "losses" or str(k).endswith("_losses"):
            for name, w in v.items():
                try:
                    registry.get_loss(name)
                except registry.RegistryError as exc:
                    raise ConfigError(f"config key {prefix}{k}.{name}: {exc}") from None
                ok = isinstance(w, (int, float)) and not isinstance(w, bool)
                if not (ok and math.isfinite(w) and w >= 0):
                    raise ConfigError(
                        f"config key {prefix}{k}.{name}={w!r}: a loss weight must be a finite "
                        "number >= 0 (0 leaves the term out)"
                    )
        else:
            check_loss_names(v, f"{prefix}{k}.")


def check_loss_calls(cfg_dict: dict, loss_args: Optional[tuple]) -> None:
    """Every loss with a non-zero weight in the config's top-level ``losses:`` dict (and
    ``*_losses:`` dicts such as NEO-3DF's ``joint_losses``) can be called as the experiment
    calls it (`ExperimentSpec.loss_args`; None: not declared, not checked). A `ConfigError`
    naming the key, before the run directory is written: a user's loss with the wrong signature
    used to fail at the first step, after it."""
    if loss_args is None:
        return
    from drlab.framework.errors import ConfigError

    for key, losses in cfg_dict.items():
        if not (key == "losses" or key.endswith("_losses")) or not isinstance(losses, dict):
            continue
        for name, w in losses.items():
            try:
                if float(w) == 0.0:
                    continue
            except (TypeError, ValueError):
                pass  # the config's own check names a bad weight
            problem = registry.loss_call_problem(registry.get_loss(name), loss_args)
            if problem:
                raise ConfigError(f"config key {key}.{name}: {problem}")


class _Terminated(BaseException):
    pass


def execute(p: Prepared, *, progress: Optional[bool] = None) -> Dict[str, Any]:
    """Run a prepared experiment; returns {"status", "rc", "summary", "error", "run_dir"}."""
    out = p.out
    if p.already_done:
        return {
            "status": STATUS_DONE,
            "rc": 0,
            "run_dir": str(out),
            "error": None,
            "summary": read_json(out / "summary.json", {}),
            "skipped": True,
        }
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DrlabInputError(f"{out}: cannot create the run directory ({exc.strerror})") from None
    lock = RunLock(out).acquire()
    old_handler = None
    if threading.current_thread() is threading.main_thread():

        def _on_term(signum, frame):
            raise _Terminated()

        old_handler = signal.signal(signal.SIGTERM, _on_term)
    from drlab.framework.lab.experiment import NonFiniteError, RunContext

    run = None
    committed = False
    # a resume that changes the config (a finished run included): if the new config makes it
    # run no step from its checkpoint (lr=... on a finished run, steps=15 with a checkpoint at
    # 19), its summary would hold the old config's results under the new one's name
    changed = p.resume and bool(p.changed)
    done_snap = _snapshot(out, DONE_RUN_FILES) if changed else None

    def commit() -> None:
        """run.json + config.yaml: at once for a new run; for a resumed one only when it has
        started (restored and logging), so a failed resume leaves the saved config as it was."""
        nonlocal committed
        if committed:
            return
        committed = True
        info = read_json(out / "run.json", {}, dict) if p.resume else {}
        info.update({"experiment": p.spec.name, "module": p.spec.module})
        info.setdefault("created", time.time())
        info.setdefault("argv", p.argv)
        info.setdefault("cwd", os.getcwd())  # where the config's relative paths are read from
        info.setdefault("overrides", p.overrides)
        if p.plugins:
            info["plugins"] = p.plugins
        # the files the config names, by content (a resume refuses one that changed)
        info["inputs"] = {**(info.get("inputs") or {}), **p.inputs}
        if p.resume:
            info["resumes"] = int(info.get("resumes", 0) or 0) + 1
            if p.overrides:
                info.setdefault("resume_overrides", []).append(p.overrides)
        write_json(out / "run.json", info)
        atomic_write_text(out / "config.yaml", cfgmod.to_yaml(p.cfg_dict))
        if p.resume and p.changed and (out / "summary.json").exists():
            # the summary is the old config's: beside the new config (and a failed status) it
            # read as this config's results; the refusals below put it back
            os.replace(out / "summary.json", out / PREVIOUS_SUMMARY)

    try:
        if not p.resume:
            commit()
        write_status(out, STATUS_RUNNING, f"pid {os.getpid()}")
        # torch's threads and deterministic scatters for every experiment, rendering or not
        # (`render.backend.init` sets them again for its variant)
        from drlab.framework.numerics import pin_torch

        pin_torch()
        write_json(out / "env.json", environment())
        run = RunContext(out, p.cfg, p.spec.name, tensorboard=p.tensorboard, progress=progress)
        run.resuming = p.resume
        run.preloaded_checkpoint = p.checkpoint
        p.checkpoint = None
        run.on_started = commit
        summary = p.spec.fn(p.cfg, run)
        if summary is None:
            summary = {}
        if not isinstance(summary, dict):
            summary = {"result": summary}
        bad = nonfinite_keys(summary)
        if bad:  # a sweep reads such a metric as missing; say so where the run ends
            shown = ", ".join(bad[:6]) + (f" (+{len(bad) - 6} more)" if len(bad) > 6 else "")
            warnings.warn(f"{p.spec.name}: the summary has non-finite values: {shown}")
        run.close()
        if changed and run.resumed_from is not None and run.steps_run == 0:
            _put_back(out, done_snap)
            return _no_step_error(p, run.resumed_from)
        commit()
        write_json(out / "summary.json", summary)
        env = environment()  # now with the backend variant, if the run rendered
        write_json(out / "env.json", env)
        write_status(out, STATUS_DONE)
        return {
            "status": STATUS_DONE,
            "rc": 0,
            "summary": jsonable(summary),
            "error": None,
            "run_dir": str(out),
        }
    except BaseException as exc:  # noqa: BLE001 - everything ends in the status file
        if isinstance(exc, _Terminated):
            msg, rc = "terminated (SIGTERM)", 143
        elif isinstance(exc, KeyboardInterrupt):
            msg, rc = "interrupted (KeyboardInterrupt)", 130
        elif isinstance(exc, NonFiniteError):
            msg, rc = f"NonFiniteError: {exc}", 1
        elif isinstance(exc, DrlabInputError):
            # 2 means "bad input, nothing written": once the run has written its directory, an
            # input error raised while it runs is a failed run (1)
            msg, rc = f"{type(exc).__name__}: {exc}", 1 if committed else 2
        elif isinstance(exc, SystemExit):  # only the documented exit codes
            code = exc.code if isinstance(exc.code, int) else 1
            msg, rc = f"SystemExit({exc.code})", code if code in (1, 2, 130, 143) else 1
        else:
            msg, rc = f"{type(exc).__name__}: {exc}", 1
        if run is not None:
            try:
                run.close()
            except Exception:
                pass
        if done_snap is not None and not committed:
            # a resume with a new config that failed before it started (an override its
            # checkpoint cannot take): the run is left as it was (a finished one stays done)
            _put_back(out, done_snap)
            one = " ".join(ln.strip() for ln in msg.splitlines() if ln.strip())
            one = one if len(one) <= 300 else one[:297] + "..."
            return _failed(
                out, f"{one} (the resumed run did not start; {out} was left as it was)", rc
            )
        atomic_write_text(out / "error.txt", traceback.format_exc())
        write_status(out, STATUS_FAILED, msg)
        return _failed(out, msg, rc, refused=False)
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
        lock.release()


def run_experiment(
    name: str,
    overrides: Sequence[str] = (),
    out: Optional[Path] = None,
    *,
    plugins: Sequence[str] = (),
    tensorboard: bool = True,
    auto_resume: bool = True,
    progress: Optional[bool] = None,
) -> Dict[str, Any]:
    """Programmatic ``drlab run`` (resumes when `out` already holds a run). Raises
    `DrlabInputError` for bad input before writing anything."""
    p = prepare(
        name,
        overrides,
        out,
        None,
        plugins=plugins,
        tensorboard=tensorboard,
        argv=[name, *overrides],
        auto_resume=auto_resume,
    )
    return execute(p, progress=progress)


def describe(spec) -> str:
    """``drlab run NAME --help``: the experiment, its flags, and every config key with its
    default (after the experiment's config.yaml), type and documentation."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.structured(spec.config)
    files = [y for y in [spec.yaml_path or cfgmod.default_yaml(spec)] if y is not None]
    try:
        cfg = cfgmod.build_config(spec.config, files)
    except Exception:  # a broken config.yaml still gets help on the dataclass defaults
        files = []
    flags = ", ".join(["--quick", "--seed N"] + [f"{f} (= {k})" for f, k in spec.flags.items()])
    where = f" (defaults from {files[0]})" if files else ""
    return (
        f"{USAGE}\n\nexperiment {spec.name} ({spec.module}): "
        f"{spec.doc.splitlines()[0] if spec.doc else ''}\n"
        f"flags: {flags}\n\nconfig keys{where}; set with key=value:\n"
        f"{cfgmod.describe_config(spec.config, cfg)}"
    )


def cli_run(argv: Sequence[str]) -> int:
    argv = list(argv)
    try:
        a = parse_args(argv)
        if a.help:
            registry.load_plugins(a.plugins)
            if a.experiment:
                print(describe(registry.get_experiment(a.experiment)))
            else:
                print(USAGE)
                print("experiments: " + ", ".join(registry.list_experiments()))
            return 0
        p = prepare(
            a.experiment,
            [],
            a.out,
            a.resume,
            config_files=a.config_files,
            plugins=a.plugins,
            tensorboard=a.tensorboard,
            argv=argv,
            rest=a.rest,
        )
    except DrlabInputError as exc:
        print(f"drlab run: {exc}", file=sys.stderr)
        return 2
    except RunDirError as exc:  # pragma: no cover - RunDirError is a DrlabInputError
        print(f"drlab run: {exc}", file=sys.stderr)
        return 2
    if p.already_done:
        print(f"run: {p.out} is already done (summary.json); nothing to do")
        return 0
    what = f"resuming {p.spec.name} in {p.out}" if p.resume else f"running {p.spec.name} -> {p.out}"
    if p.changed:  # say what the overrides change on top of the saved config
        what += f" (changed from its config.yaml: {', '.join(p.changed[:8])})"
    print(f"run: {what}", flush=True)
    try:
        res = execute(p)
    except DrlabInputError as exc:  # e.g. the directory is locked by another process
        print(f"drlab run: {exc}", file=sys.stderr)
        return 2
    if res["status"] == STATUS_DONE:
        print(f"run: done {p.out}")
        print("summary: " + json.dumps(res["summary"], sort_keys=True))
        return 0
    if res.get("refused"):
        print(f"drlab run: {str(res['error']).split(': ', 1)[1]}", file=sys.stderr)
        return 2
    one = " ".join(ln.strip() for ln in str(res["error"]).splitlines() if ln.strip()) or "error"
    one = one if len(one) <= 400 else one[:397] + "..."
    print(f"drlab run: failed: {one} (see {p.out}/status)", file=sys.stderr)
    return int(res["rc"]) or 1


if __name__ == "__main__":  # python -m framework.runner toy ...
    sys.exit(cli_run(sys.argv[1:]))
