"""Experiment configs: a dataclass (OmegaConf structured config), a YAML file merged over it,
then ``key=value`` dotted overrides.

Precedence (last wins): dataclass defaults < ``runs/NAME/config.yaml`` < extra YAML files
(``--config FILE``) < ``key=value`` overrides. A dict-typed field (``losses: {name: weight}``)
given in a YAML file is *replaced*, not merged, so ``losses: {vert: 80}`` means only ``vert``;
a dotted override ``losses.l1=0.5`` adds or changes one entry. An unknown key or a value of the
wrong type raises `ConfigError` naming the key and listing the valid ones.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from omegaconf.nodes import BooleanNode

from drlab.framework.errors import ConfigError

REQUIRED_FIELDS = ("seed", "quick")


def check_config_class(cls: type) -> None:
    """A config class must be a dataclass with `seed` and `quick` fields (programming error)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"experiment config {cls!r} must be a dataclass")
    names = {f.name for f in dataclasses.fields(cls)}
    missing = [n for n in REQUIRED_FIELDS if n not in names]
    if missing:
        raise TypeError(f"experiment config {cls.__name__} lacks the field(s) {missing}")


def _is_plain_dict(node: Any) -> bool:
    """A dict-typed field (open keys), as opposed to a nested dataclass."""
    return isinstance(node, DictConfig) and OmegaConf.get_type(node) in (dict, None)


def valid_keys(cfg: DictConfig, prefix: str = "") -> List[str]:
    keys = []
    for k in cfg.keys():
        node = cfg._get_node(k)
        full = f"{prefix}{k}"
        if isinstance(node, DictConfig) and not _is_plain_dict(node):
            keys += valid_keys(node, full + ".")
        elif _is_plain_dict(node):
            keys.append(f"{full}.<name>")
        else:
            keys.append(full)
    return keys


def _type_name(cfg: DictConfig, key: str) -> str:
    parent, _, leaf = key.rpartition(".")
    try:
        node = OmegaConf.select(cfg, parent) if parent else cfg
        t = node._get_node(leaf)._metadata.ref_type
        return getattr(t, "__name__", str(t))
    except Exception:
        return "?"


def _annotation_label(cls: type, key: str) -> Optional[str]:
    """The dataclass annotation of dotted `key` as written (``Optional[float]``, ``List[int]``,
    ``Literal['a', 'b']``), or None when `key` is not a field of `cls` (or its sections)."""
    import typing

    t: Any = cls
    for part in key.split("."):
        try:
            hints = typing.get_type_hints(t) if dataclasses.is_dataclass(t) else {}
        except Exception:
            return None
        if part not in hints:
            return None
        t = hints[part]
    if isinstance(t, type) and not typing.get_args(t):
        return t.__name__
    return str(t).replace("typing.", "")


def _err(cfg: DictConfig, key: str, problem: str, where: str) -> ConfigError:
    return ConfigError(f"{where}: {problem}; valid keys: {', '.join(valid_keys(cfg))}")


def _set(cfg: DictConfig, key: str, value: Any, where: str, replace_dicts: bool) -> None:
    parts = key.split(".")
    node = cfg
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node, DictConfig) or p not in node:
            raise _err(cfg, key, f"unknown config key {'.'.join(parts[: i + 1])!r}", where)
        node = node._get_node(p)
    leaf = parts[-1]
    if not isinstance(node, DictConfig) or (leaf not in node and not _is_plain_dict(node)):
        raise _err(cfg, key, f"unknown config key {key!r}", where)
    current = node._get_node(leaf) if leaf in node else None
    try:
        if isinstance(current, DictConfig) and not _is_plain_dict(current):
            if not isinstance(value, dict):
                raise _err(cfg, key, f"config key {key!r} is a section, got {value!r}", where)
            for k, v in value.items():  # recurse so unknown nested keys are reported by name
                _set(cfg, f"{key}.{k}", v, where, replace_dicts)
            return
        if _is_plain_dict(current) and isinstance(value, dict) and not replace_dicts:
            for k, v in value.items():
                _set(cfg, f"{key}.{k}", v, where, replace_dicts)
            return
        if isinstance(current, BooleanNode) and not isinstance(value, bool) and value is not None:
            # OmegaConf would read "yes", "on", "1" (YAML 1.1's booleans) as true
            raise _err(
                cfg, key, f"config key {key!r} is true or false (YAML 1.2), got {value!r}", where
            )
        with warnings.catch_warnings():  # int -> float for float-typed keys is what we want
            warnings.simplefilter("ignore", FutureWarning)
            node[leaf] = value
    except ConfigError:
        raise
    except OmegaConfBaseException as exc:
        problem = (
            f"config key {key!r} expects {_type_name(cfg, key)}, "
            f"got {value!r} ({str(exc).splitlines()[0]})"
        )
        if value is None:  # `key=` on the command line (or `key:` in YAML) reads as null
            problem = f"config key {key!r} has no value (nothing after {key}=)"
        raise _err(cfg, key, problem, where) from None


# ------------------------------------------------------------------ YAML 1.2 numbers, no dupes
class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's numbers and no duplicate keys.

    PyYAML resolves YAML 1.1: ``010`` is octal 8, ``1:05`` is base-60 65 and ``1_000`` is 1000,
    so ``steps: 010`` ran 8 steps without a word; here ``010`` is 10, ``0o10`` is 8, ``0x10``
    is 16 and ``1:05`` stays the text "1:05" (a type error for a number key). A mapping with
    a key given twice (the first silently lost: a whole ``grid:`` of a sweep spec) is an
    error naming the key and its line."""


_INT12 = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT12 = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)"
    r"|\.(?:nan|NaN|NAN))$"
)
_BOOL12 = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
StrictLoader.yaml_implicit_resolvers = {
    ch: [
        (tag, rx)
        for tag, rx in rs
        if tag not in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float", "tag:yaml.org,2002:bool")
    ]
    for ch, rs in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:int", _INT12, list("-+0123456789"))
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT12, list("-+0123456789."))
# YAML 1.2's booleans only: yes / no / on / off / y / n are text (YAML 1.1 read them as bools)
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:bool", _BOOL12, list("tTfF"))


def _construct_int12(loader, node) -> int:
    v = loader.construct_scalar(node)
    if v.startswith("0o"):
        return int(v[2:], 8)
    if v.startswith("0x"):
        return int(v[2:], 16)
    return int(v, 10)


def _construct_mapping_once(loader, node, deep=False) -> dict:
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if isinstance(key, (str, int, float, bool)) and key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"key {key!r} given twice (lines {seen[key] + 1} and "
                f"{key_node.start_mark.line + 1}; the first would be lost)",
                key_node.start_mark,
            )
        if isinstance(key, (str, int, float, bool)):
            seen[key] = key_node.start_mark.line
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


StrictLoader.add_constructor("tag:yaml.org,2002:int", _construct_int12)
StrictLoader.add_constructor(
    "tag:yaml.org,2002:map",
    lambda loader, node: _construct_mapping_once(loader, node, deep=True),
)


def strict_yaml_load(text):
    """`yaml.safe_load` with `StrictLoader` (YAML 1.2 numbers, duplicate keys refused)."""
    return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a SafeLoader subclass


#: values YAML 1.1 (PyYAML, OmegaConf) reads otherwise than YAML 1.2: zero-padded integers
#: (octal there), base-60 forms, and 0o octal (text there)
_YAML11_ONLY_NUMBER = re.compile(
    r"^\s*[-+]?(?:0[0-9_]+|[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?|0o[0-7]+|0x[0-9a-fA-F]+)\s*$"
)


#: YAML 1.1's booleans that YAML 1.2 reads as text (OmegaConf's parser takes them as bools)
_YAML11_ONLY_BOOL = re.compile(r"^\s*(?:y|Y|yes|Yes|YES|n|N|no|No|NO|on|On|ON|off|Off|OFF)\s*$")


def parse_override(text: str) -> tuple:
    """``a.b=VALUE`` -> (``"a.b"``, parsed VALUE) with YAML/OmegaConf value syntax."""
    if "=" not in text or text.startswith("="):
        raise ConfigError(f"override {text!r} is not of the form key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not all(p.isidentifier() or p.isdigit() for p in key.split(".")):
        raise ConfigError(f"override {text!r}: {key!r} is not a dotted key")
    if _YAML11_ONLY_NUMBER.match(raw) or _YAML11_ONLY_BOOL.match(raw):
        return key, strict_yaml_load(raw)  # steps=010 is 10, not octal 8; 1:05, yes are text
    try:
        parsed = OmegaConf.from_dotlist([f"v={raw}"])
        value = OmegaConf.to_container(parsed, resolve=True)["v"]
    except Exception:
        try:
            value = strict_yaml_load(raw)
        except yaml.YAMLError:
            value = raw
    if _colon_keys(value):
        value = _reparse_flow_mapping(raw, value)
    return key, value


def _colon_keys(value) -> bool:
    """Whether a parsed value holds a mapping key like 'a:1' with no value: how YAML reads
    ``{a:1}``, which needs ``{a: 1}`` (Hydra's override grammar, and users, write no space)."""
    if isinstance(value, dict):
        return any(
            (isinstance(k, str) and ":" in k and v is None) or _colon_keys(v)
            for k, v in value.items()
        )
    if isinstance(value, list):
        return any(_colon_keys(v) for v in value)
    return False


def _reparse_flow_mapping(raw: str, value):
    """``{a:1,b:{c:2}}`` read as ``{a: 1, b: {c: 2}}``; `value` (the first reading) when the
    spaced text does not parse or still has such keys."""
    spaced = re.sub(r":(?=\S)", ": ", raw)
    try:
        again = strict_yaml_load(spaced)
    except yaml.YAMLError:
        return value
    return value if _colon_keys(again) else again


def _flatten(d: dict, prefix: str = "") -> Iterable[tuple]:
    for k, v in d.items():
        yield f"{prefix}{k}", v


def load_yaml(path: Path, what: str = "config file", error: type = ConfigError) -> dict:
    """A YAML mapping from `path` (an empty file is {}); one-line `error` naming `what` and the
    file for a missing file, invalid YAML or a non-mapping top level."""
    try:
        data = strict_yaml_load(Path(path).read_bytes().decode("utf-8")) or {}
    except FileNotFoundError:
        raise error(f"{what} {path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{what} {path}: is a directory") from None
    except UnicodeDecodeError:
        raise error(f"{what} {path}: not UTF-8 text") from None
    except OSError as exc:
        raise error(f"{what} {path}: cannot read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise error(f"{what} {path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise error(f"{what} {path}: top level must be a mapping, got {type(data).__name__}")
    return data


def build_config(
    cls: type,
    yaml_files: Sequence[Path] = (),
    overrides: Sequence[str] = (),
    *,
    base: Optional[dict] = None,
    base_where: Optional[str] = None,
) -> DictConfig:
    """Structured DictConfig for `cls`: defaults < `base` dict < YAML files < overrides.

    The dataclass is built at the end (`OmegaConf.to_object`), so its ``__post_init__`` checks
    the values: the convention is to raise ``ConfigError("KEY=VALUE: problem")`` there, which
    the CLI turns into exit code 2 before anything is written."""
    check_config_class(cls)
    cfg = OmegaConf.structured(cls)
    if base:
        for k, v in _flatten(base):
            _set(cfg, k, v, base_where or "saved config", replace_dicts=True)
    for path in yaml_files:
        for k, v in _flatten(load_yaml(path)):
            _set(cfg, k, v, f"config file {path}", replace_dicts=True)
    for text in overrides:  # "key=value" strings or (key, value) pairs (sweeps)
        if isinstance(text, (tuple, list)):
            k, v = text
            text = f"{k}={v!r}"
        else:
            k, v = parse_override(text)
        _set(cfg, k, v, f"override {text!r}", replace_dicts=False)
    try:
        OmegaConf.to_object(cfg)  # checks missing values (???) and builds the dataclass
    except OmegaConfBaseException as exc:
        raise ConfigError(f"config for {cls.__name__}: {str(exc).splitlines()[0]}") from None
    except ConfigError:  # the convention: __post_init__ raises ConfigError("KEY=VALUE: ...")
        raise
    except (ValueError, TypeError, AssertionError) as exc:  # another __post_init__ check
        text = " ".join(str(exc).split()) or "invalid value"
        raise ConfigError(f"config for {cls.__name__}: {type(exc).__name__}: {text}") from None
    values = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    check_seeds(values)
    check_learning_rates(values)
    check_integer_sizes(values)
    return cfg


INT_MAX = 2**63 - 1  # torch's and numpy's int64: a step count past it never ends


def check_integer_sizes(cfg_dict: dict, prefix: str = "") -> None:
    """Every integer of a config (at any depth, in lists too) fits in int64: a `ConfigError`
    naming the key otherwise. `steps=9999999999999999999999` had been taken, and the run went on
    for ever (Python's integers have no size; torch's and numpy's do)."""
    items = cfg_dict.items() if isinstance(cfg_dict, dict) else enumerate(cfg_dict)
    for k, v in items:
        key = f"{prefix}{k}" if isinstance(cfg_dict, dict) else f"{prefix[:-1]}[{k}]"
        if isinstance(v, (dict, list)):
            check_integer_sizes(v, f"{key}.")
        elif isinstance(v, int) and not isinstance(v, bool) and not -INT_MAX - 1 <= v <= INT_MAX:
            raise ConfigError(f"{key}={v}: an integer must fit in 64 bits (|value| < 2^63)")


SEED_RANGE = (0, 2**32 - 1)  # what every generator a run seeds takes (numpy's, Mitsuba's PCG32)


def check_seeds(cfg_dict: dict, prefix: str = "") -> None:
    """Every integer ``seed`` or ``*_seed`` key of a config (at any depth) lies in `SEED_RANGE`:
    a `ConfigError` naming the key otherwise. numpy and Mitsuba's samplers refuse a negative
    seed or one of 2^32 or more (torch would take it), which a run would only find out after
    its directory was written."""
    for k, v in cfg_dict.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            check_seeds(v, f"{key}.")
        elif (k == "seed" or str(k).endswith("_seed")) and isinstance(v, int):
            lo, hi = SEED_RANGE
            if not lo <= v <= hi and not isinstance(v, bool):
                raise ConfigError(f"{key}={v}: a seed must be an integer in {lo}..{hi}")


#: the largest learning rate (or lr scale) a config takes: 1e30, far beyond any useful rate and
#: 3e8 below float32's largest number. torch's optimisers hold the rate in float32 kernels, and
#: Adam divides it by its first bias correction (1 - beta1: 0.1 by default): float32's largest
#: number itself failed at step 0 ("cannot be converted to type float without overflow", exit
#: 1, after the run dir existed); what a gradient's size makes of a huge rate is a NaN stop
LR_MAX = 1e30


def _is_lr_key(k) -> bool:
    """``lr``, ``lr_end``, ``pretrain_lr``, ``code_lr_scale``...: "lr" as a word of the key."""
    return "lr" in str(k).split("_")


def check_learning_rates(cfg_dict: dict, prefix: str = "") -> None:
    """Every number under a learning-rate key (`_is_lr_key`, at any depth) is finite and in
    [0, `LR_MAX`]: a `ConfigError` naming the key otherwise (a negative rate ascends; torch's
    Adam refuses it only at the first step). An experiment's own checks (lr > 0) come first."""
    for k, v in cfg_dict.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            check_learning_rates(v, f"{key}.")
        elif _is_lr_key(k) and isinstance(v, (int, float)) and not isinstance(v, bool):
            if not (math.isfinite(v) and 0 <= v <= LR_MAX):
                raise ConfigError(
                    f"{key}={v}: a learning rate must be a finite number in [0, {LR_MAX:.4g}]"
                )


def default_yaml(spec) -> Optional[Path]:
    """The experiment's default config file: ``config.yaml`` beside the module that defines it
    (``runs/NAME/config.yaml`` for the reference experiments), or None."""
    import sys

    mod = sys.modules.get(spec.module)
    f = getattr(mod, "__file__", None)
    if not f:
        return None
    p = Path(f).resolve().with_name("config.yaml")
    return p if p.exists() else None


def load_experiment_config(
    spec,
    overrides: Sequence[str] = (),
    extra_yaml: Sequence[Path] = (),
    base: Optional[dict] = None,
    base_where: Optional[str] = None,
):
    """(dataclass instance, resolved plain dict) for an `ExperimentSpec`.

    With `base` (the saved ``config.yaml`` of a run being resumed) the default YAML is not
    re-applied: the saved config already contains it.
    """
    files = []
    if base is None:
        y = spec.yaml_path or default_yaml(spec)
        if y is not None:
            files.append(y)
    files += list(extra_yaml)
    cfg = build_config(spec.config, files, overrides, base=base, base_where=base_where)
    check_scene_names(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    # enums as their names: config.yaml, run.json and sweep trial ids are plain YAML/JSON, and
    # a name is what a resume or an override gives back
    return OmegaConf.to_object(cfg), OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)


def check_scene_names(cfg_dict: dict, prefix: str = "") -> None:
    """Every ``scene:`` name of a config (the key experiments select their registered scene
    with, docs/CONVENTIONS.md, at any depth) must be registered: a `ConfigError` naming the key
    and the registered scenes, before the run directory is written. A value that is not an
    identifier (``my_scene.xml``) is left to the experiment."""
    from drlab.framework.lab import registry

    for k, v in cfg_dict.items():
        if isinstance(v, dict):
            check_scene_names(v, f"{prefix}{k}.")
        elif k == "scene" and isinstance(v, str) and v.isidentifier():  # not a file path
            try:
                registry.get_scene(v)
            except registry.RegistryError as exc:
                raise ConfigError(f"config key {prefix}scene: {exc}") from None


def to_yaml(d: dict) -> str:
    return yaml.safe_dump(d, sort_keys=False)


def set_dotted(d: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    for p in parts[:-1]:
        d = d.setdefault(p, {})
    d[parts[-1]] = value


def flatten_dotted(d: Any, prefix: str = "") -> Dict[str, Any]:
    """{dotted key: leaf value} of a nested dict (an empty dict is a leaf)."""
    if isinstance(d, dict) and d:
        out: Dict[str, Any] = {}
        for k, v in d.items():
            out.update(flatten_dotted(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def get_dotted(d: dict, key: str, default: Any = None) -> Any:
    for p in key.split("."):
        if not isinstance(d, dict) or p not in d:
            return default
        d = d[p]
    return d


def is_listlike(v: Any) -> bool:
    return isinstance(v, (list, tuple, ListConfig))


# ------------------------------------------------------------------------------ field docs
def field_docs(cls: type) -> dict:
    """``{dotted key: documentation}`` of a config dataclass, read from its source the way
    nerfstudio's configs are documented: an attribute docstring (a string literal on the line
    after the field), else the comment at the end of the field's line, else the comment lines
    right above it. Nested dataclass fields are documented under ``field.sub``."""
    import ast
    import inspect
    import io
    import textwrap
    import tokenize
    import typing

    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    comments = {}  # line number (1-based) -> comment text
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    body = ast.parse(src).body[0].body
    docs = {}
    for i, node in enumerate(body):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name, doc = node.target.id, ""
        nxt = body[i + 1] if i + 1 < len(body) else None
        if (
            isinstance(nxt, ast.Expr)
            and isinstance(getattr(nxt, "value", None), ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            doc = " ".join(nxt.value.value.split())
        elif node.end_lineno in comments and lines[node.end_lineno - 1].split("#")[0].strip():
            doc = comments[node.end_lineno]
        else:
            above, ln = [], node.lineno - 1
            while ln in comments and not lines[ln - 1].split("#")[0].strip():
                above.insert(0, comments[ln])
                ln -= 1
            doc = " ".join(above)
        docs[name] = doc
    try:
        hints = typing.get_type_hints(cls)
    except Exception:
        hints = {}
    for name, t in hints.items():
        if dataclasses.is_dataclass(t):
            for k, v in field_docs(t).items():
                docs[f"{name}.{k}"] = v
    return docs


def _plain(value: Any) -> Any:
    """An enum member as its name (what ``key=NAME`` takes); other values unchanged."""
    import enum

    return value.name if isinstance(value, enum.Enum) else value


def describe_config(cls: type, cfg: Optional[DictConfig] = None) -> str:
    """One line per config key: ``key = default  (type)  documentation``."""
    cfg = cfg if cfg is not None else OmegaConf.structured(cls)
    docs = field_docs(cls)
    rows = []

    def walk(node: DictConfig, prefix: str) -> None:
        for k in node.keys():
            child = node._get_node(k)
            key = f"{prefix}{k}"
            if isinstance(child, DictConfig) and not _is_plain_dict(child):
                walk(child, key + ".")
                continue
            value = (
                OmegaConf.to_container(child, enum_to_str=True)
                if isinstance(child, (DictConfig, ListConfig))
                else _plain(child._value())
            )
            rows.append(
                (
                    key,
                    repr(value) if isinstance(value, str) else str(value),
                    _annotation_label(cls, key) or _type_name(cfg, key),
                    docs.get(key, ""),
                )
            )

    walk(cfg, "")
    wk = max(len(r[0]) for r in rows) if rows else 0
    wv = min(24, max(len(r[1]) for r in rows)) if rows else 0
    out = []
    for key, value, typ, doc in rows:
        out.append(f"  {key:<{wk}} = {value:<{wv}}  ({typ}) {doc}".rstrip())
    return "\n".join(out)
