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

import importlib
import importlib.metadata
import importlib.util
import os
import pkgutil
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Optional

from drlab.framework.errors import DrlabInputError

GROUPS = {"loss": "drlab.losses", "scene": "drlab.scenes", "experiment": "drlab.experiments"}
# where the built-in ones live: losses and scenes are modules of a package; experiments are
# packages `drlab.runs.NAME` whose `experiment` module registers NAME
_BUILTIN_PACKAGES = {"loss": "drlab.losses", "scene": "drlab.scenes", "experiment": "drlab.runs"}

_REG: Dict[str, Dict[str, Any]] = {"loss": {}, "scene": {}, "experiment": {}}
_SCANNED: Dict[str, bool] = {"loss": False, "scene": False, "experiment": False}
_EP_LOADED: Dict[str, bool] = {"loss": False, "scene": False, "experiment": False}
# module name -> one-line error, for built-in/entry-point modules that failed to import
IMPORT_ERRORS: Dict[str, str] = {}
_PLUGINS_LOADED: set = set()


class RegistryError(DrlabInputError):
    """An unknown or duplicate name, or a plugin that cannot be loaded."""


def _register(kind: str, name: str, obj: Any, replace: bool = False) -> Any:
    reg = _REG[kind]
    old = reg.get(name)
    if old is not None and old is not obj and not replace:
        same = (getattr(old, "__module__", None), getattr(old, "__qualname__", None)) == (
            getattr(obj, "__module__", None),
            getattr(obj, "__qualname__", None),
        )
        if not same:  # a module imported twice (e.g. as __main__ and by name) re-registers itself
            raise RegistryError(
                f"{kind} {name!r} is already registered by {getattr(old, '__module__', '?')}"
            )
    reg[name] = obj
    return obj


def _decorator(kind: str, name: Optional[str], replace: bool):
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
        if exc.name != modname:  # the module exists but one of its imports is missing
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


def _load_entry_points(kind: str) -> None:
    if _EP_LOADED[kind]:
        return
    _EP_LOADED[kind] = True
    for ep in importlib.metadata.entry_points(group=GROUPS[kind]):
        try:
            obj = ep.load()
        except Exception as exc:
            IMPORT_ERRORS[f"entry point {GROUPS[kind]}:{ep.name}"] = f"{type(exc).__name__}: {exc}"
            continue
        if kind == "experiment":
            continue  # importing the module (or the decorated function's module) registered it
        if ep.name not in _REG[kind] and callable(obj):
            _register(kind, ep.name, obj)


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


# ------------------------------------------------------------------------------------ plugins
def load_plugin(spec: str) -> None:
    """Import a plugin: a dotted module name, or a path to a ``.py`` file or a package folder."""
    spec = spec.strip()
    if not spec or spec in _PLUGINS_LOADED:
        return
    path = Path(spec).expanduser()
    try:
        if spec.endswith(".py") or path.exists():
            if not path.exists():
                raise RegistryError(f"plugin {spec}: no such file")
            path = path.resolve()
            if path.is_dir():
                sys.path.insert(0, str(path.parent))
                importlib.import_module(path.name)
            else:
                modname = f"drlab_plugin_{path.stem}"
                mspec = importlib.util.spec_from_file_location(modname, path)
                mod = importlib.util.module_from_spec(mspec)
                sys.modules[modname] = mod
                mspec.loader.exec_module(mod)
        else:
            importlib.import_module(spec)
    except RegistryError:
        raise
    except Exception as exc:
        raise RegistryError(f"plugin {spec}: {type(exc).__name__}: {exc}") from None
    _PLUGINS_LOADED.add(spec)


def load_plugins(specs: Iterable[str]) -> None:
    for s in specs:
        load_plugin(s)


def env_plugins() -> list:
    raw = os.environ.get("DRLAB_PLUGINS", "")
    parts = []
    for chunk in raw.split(os.pathsep):
        parts += [p for p in chunk.split(",") if p.strip()]
    return parts


def load_env_plugins() -> None:
    load_plugins(env_plugins())
