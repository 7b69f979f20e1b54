"""The sweep index ``DIR/index.sqlite``: one row per trial (WAL journal, busy timeouts, one short
IMMEDIATE transaction per update, so workers and the parent can write concurrently)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sqlite3
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from drlab.framework.lab import config as cfgmod
from drlab.framework.lab.rundir import STATUS_DONE

SCHEMA = """
CREATE TABLE IF NOT EXISTS trials(
    id TEXT PRIMARY KEY,
    idx INTEGER,
    status TEXT NOT NULL DEFAULT 'pending',
    params TEXT,
    config TEXT,
    run_dir TEXT,
    metrics TEXT,
    metric REAL,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    pid INTEGER,
    started REAL,
    finished REAL,
    updated REAL
);
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT);
"""


class Index:
    """``DIR/index.sqlite``: every operation is one short IMMEDIATE transaction.

    `readonly`: only reads (for looking at an index before deciding whether to touch it, and
    for reports). It still opens the file read-write: a WAL database opened with ``mode=ro``
    leaves its ``-wal``/``-shm`` files behind, a normal connection that only reads removes
    them on close and leaves the file byte-identical."""

    def __init__(self, path: Path, timeout_s: float = 60.0, readonly: bool = False):
        self.path = Path(path)
        self.timeout_s = timeout_s
        self.readonly = readonly

    def _connect(self) -> sqlite3.Connection:
        if self.readonly and not self.path.is_file():
            raise sqlite3.OperationalError(f"no such index file {self.path}")
        return sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)

    @contextlib.contextmanager
    def _tx(self, write: bool = True):
        if write and self.readonly:
            raise RuntimeError(f"{self.path}: opened read-only")
        con = self._connect()
        try:
            con.execute(f"PRAGMA busy_timeout={int(self.timeout_s * 1000)}")
            con.row_factory = sqlite3.Row
            for attempt in range(20):
                try:
                    con.execute("BEGIN IMMEDIATE" if write else "BEGIN")
                    break
                except sqlite3.OperationalError as exc:
                    if "locked" not in str(exc) and "busy" not in str(exc):
                        raise
                    time.sleep(0.05 * (attempt + 1))
            try:
                yield con
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
        finally:
            con.close()

    def create(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            con.execute(f"PRAGMA busy_timeout={int(self.timeout_s * 1000)}")
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=FULL")
            con.executescript(SCHEMA)
        finally:
            con.close()

    def set_meta(self, key: str, value: Any) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, json.dumps(value))
            )

    def meta(self) -> Dict[str, Any]:
        """``{key: value}`` of the meta table (a value that is not valid JSON reads as None)."""
        out: Dict[str, Any] = {}
        with self._tx(write=False) as c:
            for r in c.execute("SELECT key, value FROM meta"):
                try:
                    out[str(r["key"])] = json.loads(r["value"])
                except (TypeError, ValueError):
                    out[str(r["key"])] = None
        return out

    def add(self, trial: Dict[str, Any]) -> None:
        """Insert a pending trial; a trial already there (the same resolved config, from an
        earlier spec) keeps its status and results but takes this spec's params and place, so
        the report's columns are the current spec's (it showed the old spec's keys)."""
        with self._tx() as c:
            c.execute(
                "INSERT INTO trials(id, idx, status, params, config, run_dir, updated)"
                " VALUES (?, ?, 'pending', ?, ?, ?, ?)"
                " ON CONFLICT(id) DO UPDATE SET params = excluded.params, idx = excluded.idx",
                (
                    trial["id"],
                    trial["idx"],
                    json.dumps(trial["params"]),
                    json.dumps(trial["config"]),
                    self.stored_run_dir(trial["run_dir"]),
                    time.time(),
                ),
            )

    def stored_run_dir(self, run_dir) -> str:
        """`run_dir` as the index stores it: relative to the index's folder when inside it
        (``trials/ID``), so the sweep folder can be moved or copied and read from any working
        directory; absolute otherwise."""
        here = os.path.abspath(self.path.parent)
        there = os.path.abspath(run_dir)
        rel = os.path.relpath(there, here)
        return there if rel == os.pardir or rel.startswith(os.pardir + os.sep) else rel

    def resolve_run_dir(self, stored) -> Optional[str]:
        """A stored ``run_dir`` as a path to open: ``trials/ID`` against the index's folder.
        Indexes written before drlab stored that form hold the path as the sweep's command line
        named it (relative to the directory it ran in, or absolute); a sweep always puts its
        trials in ``DIR/trials/ID``, so such a path is read as this folder's ``trials/ID``
        too (a moved or copied sweep reads its own trials, never the original's)."""
        if not stored:
            return stored
        p = Path(str(stored))
        if p.parent.name == "trials":
            return str(self.path.parent / "trials" / p.name)
        return str(p if p.is_absolute() else self.path.parent / p)

    def mark_running(self, tid: str, pid: int) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE trials SET status='running', pid=?, attempts=attempts+1, started=?,"
                " error=NULL, updated=? WHERE id=?",
                (pid, time.time(), time.time(), tid),
            )

    def mark_result(self, tid: str, res: Dict[str, Any], metric_name: Optional[str]) -> None:
        now = time.time()
        with self._tx() as c:
            row = c.execute("SELECT status, finished FROM trials WHERE id=?", (tid,)).fetchone()
            if res["status"] == STATUS_DONE:
                if row is not None and row["status"] == "done":
                    return  # already reconciled (worker and parent both report)
                summary = res.get("summary") or {}
                m = trial_metric({"metrics": summary}, metric_name)
                c.execute(
                    "UPDATE trials SET status='done', metrics=?, metric=?, error=NULL,"
                    " finished=?, updated=? WHERE id=?",
                    (json.dumps(summary), m, now, now, tid),
                )
            else:
                if row is not None and row["status"] == "done":
                    return
                c.execute(
                    "UPDATE trials SET status='failed', error=?, finished=?, updated=? WHERE id=?",
                    (str(res.get("error")), now, now, tid),
                )

    def reconcile_with_disk(self, ids, metric_name: Optional[str]) -> List[str]:
        """Check the done trials among `ids` against their run directories: a trial whose
        summary.json is gone (or whose status file no longer says done) goes back to pending,
        so the sweep runs it again (it stayed done, and could stay the best, pointing at a
        missing folder); a trial whose summary.json changed (extended by hand with --resume)
        takes the summary's numbers. Returns one line per trial changed."""
        from drlab.framework.lab.rundir import read_status

        said = []
        wanted = set(ids)
        for r in self.trials():
            if r["id"] not in wanted or r["status"] != STATUS_DONE or not r["run_dir"]:
                continue
            run_dir = Path(r["run_dir"])
            try:
                summary = json.loads((run_dir / "summary.json").read_text())
            except (OSError, ValueError):
                summary = None
            state = read_status(run_dir)[0] if run_dir.is_dir() else None
            with self._tx() as c:
                if not isinstance(summary, dict) or state != STATUS_DONE:
                    c.execute(
                        "UPDATE trials SET status='pending', metrics=NULL, metric=NULL,"
                        " updated=? WHERE id=?",
                        (time.time(), r["id"]),
                    )
                    said.append(f"trial {r['id']}: {run_dir} holds no finished run; rerun")
                elif summary != r["metrics"]:
                    m = trial_metric({"metrics": summary}, metric_name)
                    c.execute(
                        "UPDATE trials SET metrics=?, metric=?, updated=? WHERE id=?",
                        (json.dumps(summary), m, time.time(), r["id"]),
                    )
                    said.append(f"trial {r['id']}: its summary.json changed; the index follows it")
        return said

    def set_metric_column(self, metric_name: Optional[str]) -> None:
        """Recompute every done trial's ``metric`` from its stored summary (``metrics``) for
        `metric_name` (after a spec changed its metric)."""
        rows = self.trials()
        with self._tx() as c:
            for r in rows:
                m = trial_metric(r, metric_name) if r["status"] == STATUS_DONE else None
                c.execute("UPDATE trials SET metric=? WHERE id=?", (m, r["id"]))

    def trials(self) -> List[Dict[str, Any]]:
        """Every row, ``params``/``config``/``metrics`` decoded (a cell that is not valid JSON
        of the right type reads as None), ``run_dir`` resolved (`resolve_run_dir`)."""
        with self._tx(write=False) as c:
            rows = c.execute("SELECT * FROM trials ORDER BY idx, id").fetchall()
        return [self._decode(r) for r in rows]

    def trial(self, trial_id: str) -> Optional[Dict[str, Any]]:
        """One row by id, decoded as `trials` decodes it, or None (one indexed lookup: a sweep
        reads each finished trial back without decoding the whole index)."""
        with self._tx(write=False) as c:
            r = c.execute("SELECT * FROM trials WHERE id = ?", (trial_id,)).fetchone()
        return None if r is None else self._decode(r)

    def _decode(self, r) -> Dict[str, Any]:
        """A row as a dict: ``params``/``config``/``metrics`` decoded (None unless a JSON
        object), ``metric`` None unless a number, ``run_dir`` resolved."""
        d = dict(r)
        for k in ("params", "config", "metrics"):
            try:
                v = json.loads(d[k]) if d[k] else None
            except (TypeError, ValueError):
                v = None
            d[k] = v if isinstance(v, dict) else None
        if not isinstance(d.get("metric"), (int, float)) or isinstance(d.get("metric"), bool):
            d["metric"] = None
        d["run_dir"] = self.resolve_run_dir(d.get("run_dir"))
        return d


def trial_metric(row: Dict[str, Any], metric_name: Optional[str]) -> Optional[float]:
    """The finite float `metric_name` (a dotted key) of a trial's summary, else None."""
    if not metric_name:
        return None
    m = cfgmod.get_dotted(row.get("metrics") or {}, metric_name)
    if isinstance(m, bool):
        return None
    try:
        m = float(m) if m is not None else None
    except (TypeError, ValueError):
        return None
    return m if m is not None and math.isfinite(m) else None
