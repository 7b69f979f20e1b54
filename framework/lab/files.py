"""JSON files of a run (summary, env, run.json...): written atomically, read leniently."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from drlab.framework.atomic import atomic_write_text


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


def read_json(path: Path, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return default
