"""Checkpoints of a run: ``checkpoints/step_NNNNNNNN.pt`` holding the experiment's state and the
RNG states, written atomically; the newest `keep` are kept."""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from drlab.framework.atomic import atomic_write_bytes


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
    for p in d.glob("step_*.pt") if d.exists() else []:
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
    atomic_write_bytes(path, buf.getvalue())
    if keep > 0:
        for _, old in list_checkpoints(run_dir)[:-keep]:
            try:
                old.unlink()
            except FileNotFoundError:
                pass
    return path


def load_latest_checkpoint(run_dir: Path) -> Optional[dict]:
    """The newest readable checkpoint ``{"step", "state", "rng"}``, or None."""
    import torch

    for step, path in reversed(list_checkpoints(run_dir)):
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception:  # a torn file cannot exist (atomic writes) but be tolerant anyway
            continue
    return None
