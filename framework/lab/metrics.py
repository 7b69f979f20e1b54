"""Per-step scalars of a run: ``metrics.jsonl`` (one JSON object per step, flushed and fsync'ed
at checkpoints) and TensorBoard event files."""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from drlab.framework.atomic import atomic_write_bytes
from drlab.framework.lab.files import jsonable


@dataclass
class MetricsScan:
    """What ``metrics.jsonl`` holds: the good records, the corrupt lines and a torn tail.

    records: the JSON objects with an integer ``step``, in file order.
    bad_lines: ``[(line number, raw bytes)]`` of lines in the MIDDLE of the file that are not
    such an object (undecodable, not UTF-8, not an object, no integer step); they are kept in
    the file and skipped by readers. torn_tail: the last line, when it is not newline-terminated
    and does not parse (a write cut short by a kill): the only line drlab may drop."""

    records: List[dict] = field(default_factory=list)
    bad_lines: List[Tuple[int, bytes]] = field(default_factory=list)
    torn_tail: Optional[bytes] = None

    def problem(self, path: Path) -> Optional[str]:
        """One line describing the corrupt lines (None when there are none)."""
        if not self.bad_lines:
            return None
        nums = ", ".join(str(n) for n, _ in self.bad_lines[:5])
        more = f" and {len(self.bad_lines) - 5} more" if len(self.bad_lines) > 5 else ""
        return (
            f"{path}: {len(self.bad_lines)} corrupt line(s) (line {nums}{more}) kept in the file "
            "and skipped"
        )


def _parse_record(line: bytes) -> Optional[dict]:
    try:
        rec = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(rec, dict) or isinstance(rec.get("step"), bool):
        return None
    if not isinstance(rec.get("step"), int):
        return None
    return rec


def scan_metrics(run_dir: Path) -> MetricsScan:
    """Read ``RUN/metrics.jsonl`` without trusting it (see `MetricsScan`)."""
    scan = MetricsScan()
    try:
        data = (Path(run_dir) / "metrics.jsonl").read_bytes()
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
        return scan
    lines = data.split(b"\n")
    complete = data.endswith(b"\n")
    if complete or not data:
        lines = lines[:-1]  # the empty string after the final newline
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        rec = _parse_record(line.strip())
        if rec is not None:
            scan.records.append(rec)
        elif i == len(lines) - 1 and not complete:
            scan.torn_tail = line
        else:
            scan.bad_lines.append((i + 1, line))
    return scan


def read_metrics(run_dir: Path) -> List[dict]:
    """All good records of ``metrics.jsonl``: corrupt lines and a torn last line are skipped
    (`scan_metrics` says which)."""
    return scan_metrics(run_dir).records


def truncate_metrics(run_dir: Path, last_step: int, warn=None) -> int:
    """Keep only records with ``step <= last_step`` (atomically); returns how many were kept.

    Corrupt lines in the middle stay in the file, where they were (and `warn` gets one line
    about them, default: stderr); only a torn last line is dropped. The file is rewritten only
    when something changes."""
    path = Path(run_dir) / "metrics.jsonl"
    try:
        data = path.read_bytes()
    except (FileNotFoundError, NotADirectoryError):
        return 0
    scan = scan_metrics(run_dir)
    lines = data.split(b"\n")
    if data.endswith(b"\n") or not data:
        lines = lines[:-1]
    elif scan.torn_tail is not None:
        lines = lines[:-1]
    out, kept = [], 0
    for line in lines:
        if not line.strip():
            continue
        rec = _parse_record(line.strip())
        if rec is None:
            out.append(line)  # a corrupt middle line: kept as it was
        elif rec["step"] <= last_step:
            out.append(line)
            kept += 1
    new = b"".join(x + b"\n" for x in out)
    if new != data:
        atomic_write_bytes(path, new)
    msg = scan.problem(path)
    if msg:
        (warn or _warn_stderr)(msg)
    return kept


def _warn_stderr(msg: str) -> None:
    print(f"drlab: warning: {msg}", file=sys.stderr, flush=True)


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


def _wait_past_the_newest_second(files) -> None:
    """Readers order a run's event files by name: ``events.out.tfevents.<seconds>.<host>.<pid>
    .<counter>``; a file opened in the same second as an older one sorts by the counter, where
    "10" comes before "9" (a restart in one process: the purge then applied to the wrong
    file, and the old events stayed). Wait, at most a second, until the clock is past the
    newest file's second, so the new file sorts last."""
    import time

    newest = 0
    for f in files:
        part = f.name.split(".")[3:4]
        if part and part[0].isdigit():
            newest = max(newest, int(part[0]))
    deadline = time.time() + 1.5  # a file from a clock ahead (another machine): no wait
    while newest and int(time.time()) <= newest and time.time() < deadline:
        time.sleep(0.02)


class TensorBoardLog:
    """TensorBoard event files of a run. `purge_step`: the step a resumed run continues from;
    readers drop the earlier files' events from that step on. When `log_dir` already holds
    event files and no step is given, the run starts over (killed before its first
    checkpoint), so all of them are dropped (step 0): else every redone step shows twice."""

    def __init__(self, log_dir: Path, purge_step: Optional[int] = None):
        from torch.utils.tensorboard import SummaryWriter

        old = list(Path(log_dir).glob("events.out.tfevents.*"))
        if purge_step is None and old:
            purge_step = 0
        _wait_past_the_newest_second(old)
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
