"""Checkpoints of a run: ``checkpoints/step_NNNNNNNN.pt`` holding the experiment's state and the
RNG states, written atomically; the newest `keep` are kept.

Loading is data-only: ``torch.load(..., weights_only=True)`` with a short list of extra safe
globals (numpy arrays, dtypes and scalars, which RNG states and experiments' result dicts hold).
A checkpoint that needs anything else (a ``__reduce__`` payload, a custom class) is refused with
a `CheckpointError` naming the file; nothing in it runs. What a checkpoint may hold: tensors,
numpy arrays and scalars, dicts, lists, tuples, str, int, float, bool, None (optimiser and
module state dicts are made of these)."""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from drlab.framework.atomic import atomic_write_bytes
from drlab.framework.errors import DrlabInputError


class CheckpointError(DrlabInputError):
    """A checkpoint that cannot be loaded as data (unsafe content, corrupt, wrong layout)."""


def rng_states() -> Dict[str, Any]:
    import torch

    st = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "random": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_states(st: Dict[str, Any]) -> None:
    import torch

    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["random"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def checkpoint_path(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{int(step):08d}.pt"


def list_checkpoints(run_dir: Path) -> List[tuple]:
    """[(step, path)] sorted by step."""
    d = Path(run_dir) / "checkpoints"
    out = []
    for p in d.glob("step_*.pt") if d.is_dir() else []:
        try:
            out.append((int(p.stem.split("_")[1]), p))
        except (IndexError, ValueError):
            continue
    return sorted(out)


def save_checkpoint(run_dir: Path, step: int, state: Dict[str, Any], keep: int = 2) -> Path:
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"step": int(step), "state": state, "rng": rng_states(), "time": time.time()}, buf)
    path = checkpoint_path(run_dir, step)
    data = buf.getvalue()
    # read back as a resume will (data only): a state holding a Path, a set or an object wrote
    # checkpoints fine that every later --resume refused, found only after the crash
    try:
        load_checkpoint(path, data=data)
    except CheckpointError as exc:
        why = str(exc).split("plain data", 1)[-1].strip()
        raise TypeError(
            f"checkpoint of step {step}: its state holds objects a resume could not load "
            f"{why}; keep to tensors, numpy arrays, dicts, lists, tuples, str, numbers, bool, None"
        ) from None
    atomic_write_bytes(path, data)
    if keep > 0:
        for _, old in list_checkpoints(run_dir)[:-keep]:
            try:
                old.unlink()
            except FileNotFoundError:
                pass
    return path


def _numpy_safe_globals() -> list:
    """numpy's array / dtype / scalar reconstruction globals, under the module names numpy 1.x
    (``numpy.core``) and 2.x (``numpy._core``) pickles use. They build arrays of plain data;
    an object-dtype array's items are unpickled by the same restricted unpickler."""
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray
    out: list = [np.ndarray, np.dtype]
    for name in ("_reconstruct", "scalar"):
        fn = getattr(multiarray, name)
        out += [fn, (fn, f"numpy.core.multiarray.{name}"), (fn, f"numpy._core.multiarray.{name}")]
    dtypes = getattr(np, "dtypes", None)  # numpy >= 1.25: one class per dtype
    if dtypes is not None:
        out += [getattr(dtypes, n) for n in dir(dtypes) if n.endswith("DType")]
    return out


def load_checkpoint(path: Path, data: Optional[bytes] = None) -> dict:
    """One checkpoint ``{"step": int, "state": ..., "rng": {...}}``, loaded as data only
    (from `data`, the file's bytes, when given; `path` then only names it).

    Raises `CheckpointError` (one line naming the file) for content that is not plain data,
    an unreadable or corrupt file, or a layout drlab did not write."""
    import io
    import pickle

    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            src = path if data is None else io.BytesIO(data)
            ck = torch.load(src, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # what weights_only raises
        text = str(exc)
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        detail = next((ln for ln in lines if "GLOBAL" in ln or "Unsupported" in ln), "")
        why = f" ({detail[:160]})" if detail else ""
        if "GLOBAL" in text or "global" in detail:  # a class or function: code, not data
            raise CheckpointError(
                f"checkpoint {path}: refused, it holds code or objects that are not plain data{why}"
            ) from None
        raise CheckpointError(f"checkpoint {path}: unreadable, not a torch file{why}") from None
    except Exception as exc:  # zip / storage errors: a file drlab did not write
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"checkpoint {path}: unreadable ({msg[:160]})") from None
    if not isinstance(ck, dict) or not isinstance(ck.get("step"), int) or "state" not in ck:
        raise CheckpointError(f"checkpoint {path}: not a drlab checkpoint (no step/state)")
    rng = ck.get("rng")
    if not isinstance(rng, dict) or not {"torch", "numpy", "random"} <= set(rng):
        raise CheckpointError(f"checkpoint {path}: not a drlab checkpoint (no RNG states)")
    return ck


def check_rng_states(path: Path, rng: Dict[str, Any]) -> None:
    """Apply-able RNG states, checked on copies so a bad one raises before anything changes."""
    import torch

    try:
        g = torch.Generator()
        g.set_state(rng["torch"])
        np.random.RandomState().set_state(rng["numpy"])
        random.Random().setstate(rng["random"])
    except Exception as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"checkpoint {path}: bad RNG state ({msg[:160]})") from None


def load_latest_checkpoint(run_dir: Path) -> Optional[dict]:
    """The newest checkpoint ``{"step", "state", "rng", "path"}``, or None when there is none.

    The newest file must load (see `load_checkpoint`): checkpoints are written atomically, so
    a bad one was not written by drlab and is refused (`CheckpointError`) rather than skipped."""
    cks = list_checkpoints(run_dir)
    if not cks:
        return None
    step, path = cks[-1]
    ck = load_checkpoint(path)
    if ck["step"] != step:
        raise CheckpointError(f"checkpoint {path}: holds step {ck['step']}, named step {step}")
    check_rng_states(path, ck["rng"])
    ck["path"] = str(path)
    return ck
