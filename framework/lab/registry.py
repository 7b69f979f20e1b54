"""Name registries for losses, scenes and experiments, and plugin loading.

Researchers extend drlab without editing it:

* decorators: ``@register_loss("my_loss")``, ``@register_scene("my_scene")`` and
  ``@framework.experiment.experiment("my_exp", config=...)``;
* entry points of another installed package, in the groups ``drlab.losses``, ``drlab.scenes``
  and ``drlab.experiments`` (the entry point's name is the registered name for losses and
  scenes; an experiment entry point may name a module, whose ``@experiment`` decorators run on
  import, or the decorated function itself);
* plugin modules given to the CLI with ``--plugin MODULE_OR_FILE.py`` (repeatable) or listed in
  the ``DRLAB_PLUGINS`` environment variable (separated by ``os.pathsep`` or commas).

Lookups are lazy: built-in modules (``losses.*``, ``scenes.*``, ``runs.*``) and entry points are
imported the first time a name is not found, so ``drlab run toy`` never imports Mitsuba.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import os
import pkgutil
import re
import sys
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

from drlab.framework.errors import DrlabInputError

GROUPS = {"loss": "drlab.losses", "scene": "drlab.scenes", "experiment": "drlab.experiments"}
# where the built-in ones live: losses and scenes are modules of a package; experiments are
# packages `drlab.runs.NAME` whose `experiment` module registers NAME
_BUILTIN_PACKAGES = {"loss": "drlab.losses", "scene": "drlab.scenes", "experiment": "drlab.runs"}

_REG: Dict[str, Dict[str, Any]] = {"loss": {}, "scene": {}, "experiment": {}}
_REGISTRATIONS = [0]  # every `_register` call that took a name (`_count`)
_SCANNED: Dict[str, bool] = {"loss": False, "scene": False, "experiment": False}
_EP_LOADED: Dict[str, bool] = {"loss": False, "scene": False, "experiment": False}
# module name -> one-line error, for built-in/entry-point modules that failed to import
IMPORT_ERRORS: Dict[str, str] = {}
_PLUGINS_LOADED: set = set()


class RegistryError(DrlabInputError):
    """An unknown or duplicate name, or a plugin that cannot be loaded."""


def _origin(obj: Any) -> tuple:
    """(module, qualname) of what defines `obj`: an `ExperimentSpec`'s function, else `obj`."""
    target = getattr(obj, "fn", obj) if hasattr(obj, "config") and hasattr(obj, "fn") else obj
    return getattr(target, "__module__", None), getattr(target, "__qualname__", None)


def _is_builtin(obj: Any) -> bool:
    """Whether `obj` is defined inside the drlab package (not a plugin or another package)."""
    mod = _origin(obj)[0] or ""
    return mod == "drlab" or mod.startswith("drlab.")


def _describe_origin(obj: Any) -> str:
    """``module (file)`` of what registered `obj`, for clash messages."""
    mod = _origin(obj)[0] or "?"
    f = getattr(sys.modules.get(mod), "__file__", None)
    return f"{mod} ({f})" if f and not mod.startswith("drlab.") else mod


def _builtin_first(kind: str, name: str) -> None:
    """Import the built-in definitions of `kind` that could hold `name`, so that a plugin
    registering a built-in name clashes now, instead of shadowing it silently (or breaking
    the built-in module that registers it later)."""
    if kind == "experiment":
        mod = f"{_BUILTIN_PACKAGES[kind]}.{name}.experiment"
        try:
            found = name.isidentifier() and importlib.util.find_spec(mod) is not None
        except ImportError:
            found = False
        if found:
            _import_quietly(mod)
    else:
        _scan_builtin(kind)


#: a loss's or scene's name as `register_loss` / `register_scene` take it
NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def _register(kind: str, name: str, obj: Any, replace: bool = False) -> Any:
    """Register `obj` as `name`; a name held by something else is a `RegistryError` unless
    `replace` (a plugin's name is checked against the built-ins first)."""
    if not isinstance(name, str) or not name:
        raise RegistryError(f"{kind} name must be a non-empty string, got {name!r}")
    reg = _REG[kind]
    if not _is_builtin(obj):
        _builtin_first(kind, name)
    old = reg.get(name)
    if old is not None and old is not obj and not replace:
        if _origin(old) != _origin(obj) or _origin(obj) == (None, None):
            raise RegistryError(
                f"{kind} {name!r} is already registered by {_describe_origin(old)}; "
                "choose another name, or pass replace=True to replace it"
            )
        # the same definition again (a module imported twice, e.g. as __main__ and by name)
    reg[name] = obj
    _REGISTRATIONS[0] += 1
    return obj


def _decorator(kind: str, name: Optional[str], replace: bool):
    if name is not None and (not isinstance(name, str) or not NAME.match(name)):
        # a dotted name cannot be set from the command line (losses.a.b is a nested key)
        raise RegistryError(
            f"{kind} name {name!r}: use letters, digits, _ and - (not starting with a digit), "
            "so that `losses.NAME=w` can name it"
        )

    def deco(obj):
        _register(kind, name or obj.__name__, obj, replace)
        return obj

    return deco


def register_loss(name: Optional[str] = None, *, replace: bool = False):
    """Decorator registering a loss function (or class) under `name` (default: its __name__).

    The callable is what ``get_loss(name)`` returns; an experiment decides how to call it.
    """
    if callable(name) and not isinstance(name, str):  # bare @register_loss
        return _decorator("loss", None, replace)(name)
    return _decorator("loss", name, replace)


def register_scene(name: Optional[str] = None, *, replace: bool = False):
    """Decorator registering a scene builder under `name` (default: its __name__)."""
    if callable(name) and not isinstance(name, str):
        return _decorator("scene", None, replace)(name)
    return _decorator("scene", name, replace)


def register_experiment(name: str, spec: Any, replace: bool = False) -> Any:
    """Used by `framework.experiment.experiment`; `spec` is an `ExperimentSpec`."""
    return _register("experiment", name, spec, replace)


# ---------------------------------------------------------------------------------- discovery
def _import_quietly(modname: str) -> None:
    try:
        importlib.import_module(modname)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        # only when the module exists but one of its imports is missing (not the module itself
        # or its package: `drlab.runs.NAME` of a plugin's experiment NAME)
        if missing != modname and not modname.startswith(missing + "."):
            IMPORT_ERRORS[modname] = f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # keep the others usable; report when the name is asked for
        IMPORT_ERRORS[modname] = f"{type(exc).__name__}: {exc}"
        if os.environ.get("DRLAB_DEBUG"):
            traceback.print_exc()


def _scan_builtin(kind: str) -> None:
    if _SCANNED[kind]:
        return
    _SCANNED[kind] = True
    pkg_name = _BUILTIN_PACKAGES[kind]
    try:
        pkg = importlib.import_module(pkg_name)
    except ImportError:
        return
    for info in pkgutil.iter_modules(getattr(pkg, "__path__", [])):
        if info.name.startswith("_"):
            continue
        if kind == "experiment":
            if info.ispkg:
                _import_quietly(f"{pkg_name}.{info.name}.experiment")
        else:
            _import_quietly(f"{pkg_name}.{info.name}")
    if kind in ("loss", "scene"):  # a method's own losses and scenes come with its experiment
        _scan_builtin("experiment")


def _warn(msg: str) -> None:
    """One-line warning (the CLI prints it as ``drlab COMMAND: warning: ...``)."""
    warnings.warn(msg, RuntimeWarning, stacklevel=3)


def _load_entry_points(kind: str) -> None:
    """Import the installed packages' entry points of `kind`; a broken or clashing one is
    skipped with a warning naming it (the others stay usable)."""
    if _EP_LOADED[kind]:
        return
    _EP_LOADED[kind] = True
    for ep in importlib.metadata.entry_points(group=GROUPS[kind]):
        where = f"entry point {GROUPS[kind]}:{ep.name} = {ep.value}"
        try:
            obj = ep.load()
            if kind != "experiment" and callable(obj):
                # an experiment's module (or decorated function's) registered it on import
                _register(kind, ep.name, obj)
        except Exception as exc:
            IMPORT_ERRORS[f"entry point {GROUPS[kind]}:{ep.name}"] = _one_line(exc)
            _warn(f"{where}: skipped, {_one_line(exc)}")


def _lookup(kind: str, name: str, hint_module: Optional[str] = None) -> Any:
    load_env_plugins()
    reg = _REG[kind]
    if name in reg:
        return reg[name]
    if hint_module:  # drlab.runs.NAME.experiment defines experiment NAME: try that module first
        _import_quietly(hint_module)
        if name in reg:
            return reg[name]
    _load_entry_points(kind)
    if name not in reg:
        _scan_builtin(kind)
    if name in reg:
        return reg[name]
    known = ", ".join(sorted(reg)) or "none"
    msg = f"unknown {kind} {name!r}; registered: {known}"
    errs = [f"{m} ({e})" for m, e in IMPORT_ERRORS.items() if name in m]
    if errs:
        msg += "; failed to import " + "; ".join(errs)
    elif kind == "experiment":
        msg += " (an experiment of a plugin needs --plugin FILE_OR_MODULE or DRLAB_PLUGINS)"
    raise RegistryError(msg)


def _all(kind: str) -> Dict[str, Any]:
    load_env_plugins()
    _load_entry_points(kind)
    _scan_builtin(kind)
    return dict(sorted(_REG[kind].items()))


def get_loss(name: str) -> Callable:
    """The loss registered as `name` (built-in `losses.*`, plugins, `drlab.losses` entry points)."""
    return _lookup("loss", name)


def get_scene(name: str) -> Callable:
    return _lookup("scene", name)


def check_scene_kind(name: str, expected: type, experiment: str, key: str = "scene") -> None:
    """A `ConfigError` (before the run directory is written) when `key`=`name` is one of drlab's
    own scenes (`drlab.scenes`) that is not `expected` or a subclass of it: each experiment
    calls its scene with its own arguments and methods, so another experiment's scene fails
    only once the run is under way. A user's scene (registered from elsewhere) is not checked:
    its interface is the user's to match."""
    from drlab.framework.errors import ConfigError

    try:
        obj = get_scene(name)
    except RegistryError:  # an unknown name: `config.check_scene_names` says so
        return

    def builtin(o) -> bool:
        return str(getattr(o, "__module__", "")).startswith("drlab.scenes.")

    def fits(o) -> bool:
        return not builtin(o) or (isinstance(o, type) and issubclass(o, expected))

    if not fits(obj):
        mine = sorted(n for n, o in _REG["scene"].items() if fits(o))
        raise ConfigError(
            f"{key}={name}: {experiment} needs a {expected.__name__} (or a scene of your own); "
            f"{name} renders something else. Usable here: {', '.join(mine)}"
        )


def get_experiment(name: str):
    """The `ExperimentSpec` registered as `name` (``drlab.runs.NAME.experiment`` is tried first)."""
    return _lookup(
        "experiment",
        name,
        hint_module=f"drlab.runs.{name}.experiment" if name.isidentifier() else None,
    )


def is_experiment_registered(name: str) -> bool:
    try:
        get_experiment(name)
        return True
    except RegistryError:
        return False


def list_losses() -> Dict[str, Any]:
    return _all("loss")


def list_scenes() -> Dict[str, Any]:
    return _all("scene")


def list_experiments() -> Dict[str, Any]:
    return _all("experiment")


def resolve_losses(weights: Dict[str, float]) -> Dict[str, tuple]:
    """``{name: weight}`` -> ``{name: (loss_fn, weight)}``; zero weights are dropped.

    Raises `RegistryError` naming the unknown loss and the registered ones.
    """
    out = {}
    for name, w in dict(weights).items():
        fn = get_loss(name)
        if float(w) != 0.0:
            out[name] = (fn, float(w))
    return out


def loss_call_problem(fn: Callable, args: Iterable[str]) -> str:
    """'' when `fn` can be called with the positional arguments named `args` (how an
    experiment calls its losses, e.g. ("pred", "target")); else why not, in one clause.

    A loss with a `prepare` attribute (a prepared loss: `prepare(target)` caches the target's
    statistics and returns `pred -> scalar`) is judged by `prepare(target)` when `args` ends in
    "target". A callable whose signature Python cannot read is not judged ('')."""
    args = tuple(args)
    call, names = fn, args
    prep = getattr(fn, "prepare", None)
    if prep is not None and args and args[-1] == "target":
        call, names = prep, ("target",)
    try:
        sig = inspect.signature(call)
    except (TypeError, ValueError):
        return ""
    try:
        sig.bind(*names)
    except TypeError as exc:
        what = "prepare" if call is prep else getattr(fn, "__name__", type(fn).__name__)
        return f"{what}{sig} cannot be called as {what}({', '.join(names)}): {exc}"
    return ""


# ------------------------------------------------------------------------------------ plugins
def _one_line(exc: BaseException) -> str:
    """``Type: message`` of `exc` on one line."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _count() -> int:
    """How many registrations were made so far (a `replace=True` of a held name counts: the
    registry's size does not change, and such a plugin was said to register nothing)."""
    return _REGISTRATIONS[0]


def _module_name(path: Path) -> str:
    """A module name for plugin file `path`, ``drlab_plugin_STEM``, made unique when another
    file of the same stem is loaded already (it must not replace that module)."""
    base = name = f"drlab_plugin_{path.stem}"
    n = 1
    while name in sys.modules and Path(getattr(sys.modules[name], "__file__", "") or "") != path:
        n += 1
        name = f"{base}_{n}"
    return name


def _exec_file(path: Path) -> None:
    modname = _module_name(path)
    mspec = importlib.util.spec_from_file_location(modname, path)
    mod = importlib.util.module_from_spec(mspec)
    sys.modules[modname] = mod
    try:
        mspec.loader.exec_module(mod)
    except BaseException:
        sys.modules.pop(modname, None)
        raise


def _plugin_key(spec: str) -> str:
    """What identifies a plugin: its resolved path for a file or folder, else the module."""
    path = Path(spec).expanduser()
    return str(path.resolve()) if spec.endswith(".py") or path.exists() else spec


def _module_origin(name: str) -> Optional[str]:
    """The resolved file a module name would import (its ``__init__.py`` for a package), or
    None when it cannot be found without importing a parent that fails."""
    try:
        found = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    origin = getattr(found, "origin", None)
    if not origin or not Path(origin).is_file():
        return None
    path = Path(origin).resolve()
    return str(path.parent if path.name == "__init__.py" else path)


def load_plugin(spec: str) -> None:
    """Import a plugin: a dotted module name, or a path to a ``.py`` file or a package folder.

    Each plugin is loaded once (a file by its resolved path). Failures are one-line
    `RegistryError`s naming the plugin; a plugin that registers nothing is a warning."""
    spec = spec.strip()
    if not spec:
        return
    key = _plugin_key(spec)
    path = Path(spec).expanduser()
    origin = None if spec.endswith(".py") or path.exists() else _module_origin(spec)
    if key in _PLUGINS_LOADED or (origin is not None and origin in _PLUGINS_LOADED):
        return  # (a module and its file's path are one plugin: loaded twice, it clashed itself)
    before = _count()
    try:
        if spec.endswith(".py") or path.exists():
            if not path.exists():
                raise RegistryError(f"plugin {spec}: no such file")
            path = path.resolve()
            if path.is_dir():
                sys.path.insert(0, str(path.parent))
                importlib.import_module(path.name)
            else:
                _exec_file(path)
        else:
            importlib.import_module(spec)
    except RegistryError as exc:
        msg = str(exc)
        raise RegistryError(msg if msg.startswith("plugin ") else f"plugin {spec}: {msg}") from None
    except Exception as exc:
        raise RegistryError(f"plugin {spec}: {_one_line(exc)}") from None
    except SystemExit as exc:  # a script's sys.exit() at import: not drlab's exit code
        raise RegistryError(f"plugin {spec}: called sys.exit({exc.code!r}) on import") from None
    _PLUGINS_LOADED.add(key)
    if origin is not None:
        _PLUGINS_LOADED.add(origin)
    if _count() == before:
        _warn(f"plugin {spec} registered no loss, scene or experiment")


def load_plugins(specs: Iterable[str]) -> None:
    for s in specs:
        load_plugin(s)


def plugin_record(spec: str) -> Dict[str, Any]:
    """What a run directory keeps of a plugin it ran with, so that ``--resume`` loads it again:
    ``{"plugin": resolved path or module name, "sha256": its code's hash or None}`` (a file's,
    a package folder's ``.py`` files', a module's file or package; None for a module that
    cannot be found without importing it)."""
    key = _plugin_key(spec.strip())
    path = Path(key) if Path(key).exists() else Path(_module_origin(key) or key)
    return {"plugin": key, "sha256": _code_digest(path)}


def _code_digest(path: Path) -> Optional[str]:
    """sha256 of a plugin's code: a file's bytes, or a package folder's ``.py`` files (their
    relative paths and bytes, in sorted order); None when `path` is neither."""
    from drlab.framework.lab.files import file_sha256

    if path.is_file():
        return file_sha256(path)
    if not path.is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(path.rglob("*.py")):
        h.update(str(f.relative_to(path)).encode() + b"\0")
        file_sha256(f, h)
    return h.hexdigest()


def load_recorded_plugins(records: Any, where: str) -> None:
    """Load the plugins a run was started with (`plugin_record`s from its run.json, `where`):
    without them a resumed run would swap a plugin's loss, scene or experiment for drlab's own
    and go on with other numbers. A file that is gone is a `RegistryError` naming it; one whose
    content changed since the run started is loaded with a warning."""
    if records is None:
        return
    if not isinstance(records, list) or not all(
        isinstance(r, dict) and isinstance(r.get("plugin"), str) for r in records
    ):
        raise RegistryError(f"{where}: 'plugins' must be a list of {{plugin, sha256}} records")
    for r in records:
        spec = r["plugin"]
        path = Path(spec)
        if path.is_absolute() and not path.exists():
            raise RegistryError(
                f"{where}: the run was started with plugin {spec}, which no longer exists; "
                "put it back (a resume without it would run other code)"
            )
        now = plugin_record(spec)["sha256"]
        if r.get("sha256") and now and now != r["sha256"]:
            _warn(
                f"{where}: plugin {spec} changed since the run started; resuming with the new code"
            )
        load_plugin(spec)


def plugin_records(saved: Optional[list], given: Sequence[str]) -> List[dict]:
    """The plugin records a run (run.json) or a sweep (its index) keeps: those it was started
    with (`saved`), then the ones given now and in ``DRLAB_PLUGINS`` that are new, each once
    (`plugin_record`)."""
    records = list(saved or [])
    seen = {r["plugin"] for r in records}
    for spec in [*given, *env_plugins()]:
        if spec.strip() and (r := plugin_record(spec))["plugin"] not in seen:
            records.append(r)
            seen.add(r["plugin"])
    return records


def env_plugins() -> list:
    raw = os.environ.get("DRLAB_PLUGINS", "")
    parts = []
    for chunk in raw.split(os.pathsep):
        parts += [p for p in chunk.split(",") if p.strip()]
    return parts


def load_env_plugins() -> None:
    load_plugins(env_plugins())
