"""JSON files of a run (summary, env, run.json...): written atomically, read leniently."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np

from drlab.framework.atomic import atomic_write_text
from drlab.framework.errors import DrlabInputError


def jsonable(x: Any) -> Any:
    """`x` with tensors, arrays and numpy scalars turned into JSON types (non-finite floats
    become the strings "nan" / "inf", which JSON cannot hold)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else str(x)
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu()
        return jsonable(x.item() if x.numel() == 1 else x.tolist())
    if isinstance(x, np.ndarray):
        return jsonable(x.item() if x.size == 1 else x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, Path):
        return str(x)
    return str(x)


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(jsonable(obj), indent=2, sort_keys=False) + "\n")


def read_json(path: Path, default: Any = None, expect: Optional[type] = None) -> Any:
    """Lenient: the JSON value in `path`, or `default` when the file is missing, unreadable, not
    UTF-8, not JSON or (with `expect`) of another type."""
    try:
        value = json.loads(Path(path).read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return default
    if expect is not None and not isinstance(value, expect):
        return default
    return value


def read_json_strict(path: Path, expect: type = dict, error: type = DrlabInputError) -> Any:
    """The JSON value in `path`, or None when there is no such file.

    Raises `error` (one line naming the file) for a file that is not UTF-8, not JSON, or whose
    top level is not an `expect` (a ``list`` where a ``dict`` belongs, say)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        value = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise error(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(value, expect):
        raise error(
            f"{path}: expected a JSON {_JSON_NAMES.get(expect, expect.__name__)}, "
            f"got {_JSON_NAMES.get(type(value), type(value).__name__)}"
        )
    return value


_JSON_NAMES = {dict: "object", list: "array", str: "string", int: "number", float: "number"}


def read_text_strict(path: Path, error: type = DrlabInputError) -> Optional[str]:
    """UTF-8 text of `path`, None when missing; `error` naming the file when it is not UTF-8."""
    path = Path(path)
    try:
        return path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return None
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None


def file_sha256(path, h=None) -> str:
    """The sha256 (hex) of a file's bytes, read in 1 MiB blocks; with `h` (a hashlib object),
    the bytes are added to it and its hex digest returned."""
    import hashlib

    h = hashlib.sha256() if h is None else h
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
