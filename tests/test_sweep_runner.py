"""A sweep as its runner sees it: spec checks, worker count, SIGTERM midway, stale 'running'."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from drlab.framework.lab import sweep
from drlab.framework.lab.sweep import run as sweep_run

ROOT = Path(__file__).resolve().parent.parent


def _write(tmp_path, spec, name="spec.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(spec))
    return p


@pytest.mark.parametrize(
    "extra, want",
    [
        ({"random": {"n": 2, "space": {"lr": {"uniform": [0.1, 0.01]}}}}, "random.space.lr"),
        ({"random": {"n": 2, "space": {"lr": {"loguniform": [0.1, 0.01]}}}}, "random.space.lr"),
        ({"random": {"n": 0, "space": {"lr": {"uniform": [0.01, 0.1]}}}}, "random.n"),
        ({"random": {"n": 1, "space": {}}}, "random.space"),
        (
            {"grid": {"lr": [0.01, 0.1]}, "random": {"n": 1, "space": {"lr": [0.5]}}},
            "lr in both grid and random.space",
        ),
    ],
)
def test_spec_mistakes_refused(tmp_path, capsys, extra, want):
    """Before: low > high was sampled silently, n: 0 ran a sweep of no trials with exit 0 and a
    key in both grid and random.space lost every grid value to the random one."""
    out = tmp_path / "out"
    spec = _write(tmp_path, {"experiment": "toy", "overrides": {"steps": 2}, **extra})
    assert sweep.cli_sweep([str(spec), "--out", str(out)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and want in err[0], err
    assert not out.exists()


def test_workers_capped_at_the_number_of_trials(tmp_path, monkeypatch):
    """``--workers 64`` for one trial starts one worker process (each one imports torch)."""
    seen = []
    real = sweep_run.LocalEngine

    def engine(workers):
        seen.append(workers)
        return real(workers)

    monkeypatch.setattr(sweep_run, "LocalEngine", engine)
    spec = _write(tmp_path, {"experiment": "toy", "overrides": {"steps": 1, "image_size": 2}})
    assert sweep.cli_sweep([str(spec), "--out", str(tmp_path / "sw"), "--workers", "64"]) == 0
    assert seen == [1]


def _rows(db):
    con = sqlite3.connect(db)
    try:
        con.row_factory = sqlite3.Row
        return [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY idx")]
    finally:
        con.close()


def test_sigterm_midway_marks_the_stopped_trials(tmp_path):
    """A sweep stopped by SIGTERM exits 143, says so in one line, and its killed trials are
    'failed' with why (before: 'running' for ever, with the pid of a dead worker); a rerun
    finishes them."""
    over = {"steps": 400, "delay": 0.02, "checkpoint_every": 5, "image_size": 2}
    spec = _write(tmp_path, {"experiment": "toy", "overrides": over, "grid": {"seed": [0, 1]}})
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "drlab", "sweep", str(spec), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                running = sum(r["status"] == "running" for r in _rows(out / "index.sqlite"))
                if running == 2 and len(list(out.glob("trials/*/metrics.jsonl"))) == 2:
                    break  # both trials under way in their folders
            except sqlite3.Error:
                pass
            assert proc.poll() is None
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143
    assert "interrupted: 2 trial(s) stopped" in err
    rows = _rows(out / "index.sqlite")
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert all("interrupted (SIGTERM)" in r["error"] for r in rows)
    # and the trials' own folders say so (they had kept "running pid N" of a killed worker)
    for d in sorted((out / "trials").iterdir()):
        state = (d / "status").read_text().splitlines()
        assert state[0] == "failed" and "interrupted (SIGTERM)" in state[1], (d.name, state)


def test_drlab_tensorboard_0_honoured_by_sweeps(tmp_path, monkeypatch):
    """``DRLAB_TENSORBOARD=0`` turns TensorBoard off for a sweep's trials as for ``drlab run``
    (before, only ``--no-tensorboard`` did: every trial wrote ``tb/``)."""
    monkeypatch.setenv("DRLAB_TENSORBOARD", "0")
    spec = _write(tmp_path, {"experiment": "toy", "overrides": {"steps": 2, "image_size": 2}})
    assert sweep.cli_sweep([str(spec), "--out", str(tmp_path / "sw")]) == 0
    (trial,) = (tmp_path / "sw" / "trials").iterdir()
    assert (trial / "summary.json").is_file() and not (trial / "tb").exists()


def test_one_dead_worker_fails_only_its_trial(tmp_path):
    """A worker killed mid-trial (SIGKILL: the OOM killer, a segfault) fails that trial only;
    the others finish. Before, the broken process pool failed every trial of the sweep, also
    those never started (attempts 0), and stopped the other worker's trial with SIGTERM."""
    over = {"steps": 40, "delay": 0.03, "checkpoint_every": 5, "image_size": 2}
    grid = {"seed": [0, 1, 2, 3]}
    spec = _write(tmp_path, {"experiment": "toy", "overrides": over, "grid": grid})
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "drlab", "sweep", str(spec), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        victim, deadline = None, time.time() + 120
        while victim is None and time.time() < deadline:
            try:
                running = [r for r in _rows(out / "index.sqlite") if r["status"] == "running"]
            except sqlite3.Error:
                running = []
            if len(running) == 2:
                victim = running[0]
            assert proc.poll() is None
            time.sleep(0.1)
        os.kill(victim["pid"], signal.SIGKILL)
        log = proc.communicate(timeout=120)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, log
    rows = {r["id"]: r for r in _rows(out / "index.sqlite")}
    assert rows.pop(victim["id"])["status"] == "failed"
    assert "worker died" in _rows(out / "index.sqlite")[victim["idx"]]["error"]
    assert [r["status"] for r in rows.values()] == ["done"] * 3, log
