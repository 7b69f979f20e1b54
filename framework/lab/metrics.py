"""Per-step scalars of a run: ``metrics.jsonl`` (one JSON object per step, flushed and fsync'ed
at checkpoints) and TensorBoard event files."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from drlab.framework.atomic import atomic_write_text
from drlab.framework.lab.files import jsonable


def read_metrics(run_dir: Path) -> List[dict]:
    """All complete records of ``metrics.jsonl`` (a torn last line is skipped)."""
    out = []
    try:
        with open(Path(run_dir) / "metrics.jsonl") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    break
    except FileNotFoundError:
        pass
    return out


def truncate_metrics(run_dir: Path, last_step: int) -> int:
    """Keep only records with ``step <= last_step`` (atomically); returns how many were kept."""
    keep = [r for r in read_metrics(run_dir) if int(r.get("step", -1)) <= last_step]
    atomic_write_text(Path(run_dir) / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in keep))
    return len(keep)


class MetricsLog:
    """Appends one JSON object per step; calls for the same step are merged into one record."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.f = open(self.path, "a")
        self.pending: Optional[dict] = None

    def log(self, step: int, values: Dict[str, Any]) -> None:
        if self.pending is not None and self.pending["step"] != step:
            self.flush()
        if self.pending is None:
            self.pending = {"step": int(step), "time": round(time.time(), 3)}
        self.pending.update({str(k): jsonable(v) for k, v in values.items()})

    def flush(self, sync: bool = False) -> None:
        if self.pending is not None:
            self.f.write(json.dumps(self.pending) + "\n")
            self.pending = None
        self.f.flush()
        if sync:
            os.fsync(self.f.fileno())

    def close(self) -> None:
        if not self.f.closed:
            self.flush(sync=True)
            self.f.close()


class TensorBoardLog:
    def __init__(self, log_dir: Path, purge_step: Optional[int] = None):
        from torch.utils.tensorboard import SummaryWriter

        self.w = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step, flush_secs=10)

    def scalars(self, step: int, values: Dict[str, float]) -> None:
        for k, v in values.items():
            try:
                self.w.add_scalar(k, float(v), step)
            except (TypeError, ValueError):
                pass

    def image(self, name: str, png: np.ndarray, step: int) -> None:
        self.w.add_image(name, png, step, dataformats="HWC")

    def flush(self) -> None:
        self.w.flush()

    def close(self) -> None:
        self.w.close()
