"""Sweeps: grid expansion, the SQLite index under concurrency, SIGKILL + resume, Ray engine."""

import json
import multiprocessing as mp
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
from drlab.framework.lab.metrics import read_metrics
from drlab.framework.lab.sweep.run import run_sweep

ROOT = Path(__file__).resolve().parent.parent


def _spec(tmp_path, **kw):
    spec = {
        "experiment": "toy",
        "overrides": {"steps": 30, "checkpoint_every": 5},
        "grid": {"lr": [0.01, 0.03], "losses.toy_l1": [0.0, 0.5]},
        "metric": {"name": "mse", "mode": "min"},
    }
    spec.update(kw)
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(spec))
    return p


def _rows(db):
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        con.row_factory = sqlite3.Row
        rows = [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY idx")]
    finally:
        con.close()
    for r in rows:  # a sweep's own trials are stored relative to its folder (``trials/ID``)
        r["run_dir"] = str(Path(db).parent / r["run_dir"])
    return rows


def test_expand_grid_and_random():
    pts = sweep.expand({"grid": {"a": [1, 2], "b.c": ["x", "y", "z"]}})
    assert len(pts) == 6 and {"a": 2, "b.c": "z"} in pts
    spec = {
        "random": {
            "n": 5,
            "seed": 3,
            "space": {"lr": {"loguniform": [1e-3, 1e-1]}, "h": {"choice": [8, 16]}},
        }
    }
    a, b = sweep.expand(spec), sweep.expand(spec)
    assert a == b and len(a) == 5
    assert all(1e-3 <= p["lr"] <= 1e-1 and p["h"] in (8, 16) for p in a)


def test_bad_spec_exit_2_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    bad = [
        {"experiment": "nope"},
        {"experiment": "toy", "grid": {"stepz": [1]}},
        {"experiment": "toy", "grid": {"steps": ["many"]}},
        {"experiment": "toy", "gird": {}},
        {"experiment": "toy", "metric": {"name": "mse", "mode": "best"}},
    ]
    for s in bad:
        p = tmp_path / "bad.yaml"
        p.write_text(yaml.safe_dump(s))
        assert sweep.cli_sweep([str(p), "--out", str(out)]) == 2, s
        err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
        assert len(err) == 1, err
        assert not out.exists()
    assert sweep.cli_sweep([str(tmp_path / "missing.yaml"), "--out", str(out)]) == 2
    assert sweep.cli_sweep([str(p)]) == 2  # no --out
    assert not out.exists()


def _hammer(db, worker, n):
    idx = sweep.Index(Path(db))
    for i in range(n):
        tid = f"w{worker}-{i}"
        idx.add(
            {"id": tid, "idx": worker * 1000 + i, "params": {"i": i}, "config": {}, "run_dir": tid}
        )
        idx.mark_running(tid, os.getpid())
        idx.mark_result(tid, {"status": "done", "summary": {"m": i}}, "m")


def test_spec_changes_reads_overrides_in_either_form():
    """A mapping and a list of key=value that say the same are no change; a value is."""
    from drlab.framework.lab.sweep.spec import spec_changes

    old = {"experiment": "toy", "overrides": {"steps": 3, "lr": 0.1}}
    assert spec_changes(old, {"experiment": "toy", "overrides": ["steps=3", "lr=0.1"]}) == []
    assert spec_changes(old, {"experiment": "toy", "overrides": ["steps=4", "lr=0.1"]}) == [
        "overrides.steps"
    ]


def test_index_safe_under_concurrent_writers(tmp_path):
    db = tmp_path / "index.sqlite"
    sweep.Index(db).create()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hammer, args=(str(db), w, 40)) for w in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    rows = _rows(db)
    assert len(rows) == 160 and all(r["status"] == "done" and r["attempts"] == 1 for r in rows)
    assert sorted(r["metric"] for r in rows) == sorted(
        float(i) for i in range(40) for _ in range(4)
    )
    assert sqlite3.connect(db).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_sigkill_sweep_then_resume(tmp_path):
    spec = _spec(tmp_path, overrides={"steps": 30, "checkpoint_every": 5, "delay": 0.06})
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "drlab", "sweep", str(spec), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    db = out / "index.sqlite"
    try:
        deadline = time.time() + 150
        while time.time() < deadline:  # kill once a trial is done and others are mid-way
            if db.exists():
                try:
                    rows = _rows(db)
                except sqlite3.Error:
                    rows = []
                if any(r["status"] == "done" for r in rows) and any(
                    r["status"] == "running" for r in rows
                ):
                    break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its workers
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    rows = _rows(db)  # intact and readable
    assert len(rows) == 4
    done_before = {r["id"]: r["finished"] for r in rows if r["status"] == "done"}
    assert 1 <= len(done_before) < 4
    time.sleep(0.5)
    r = subprocess.run(
        cmd[:-2] + ["--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(done_before)} done, {4 - len(done_before)} to run" in r.stdout
    rows = _rows(db)
    assert all(x["status"] == "done" and x["metric"] is not None for x in rows)
    for x in rows:
        if x["id"] in done_before:  # finished trials were skipped, not rerun
            assert x["finished"] == done_before[x["id"]] and x["attempts"] == 1
        recs = read_metrics(x["run_dir"])
        assert [q["step"] for q in recs] == list(range(30))
        assert json.loads(x["metrics"])["steps"] == 30
        assert json.loads(x["config"])["steps"] == 30
    assert any(x["attempts"] == 2 for x in rows)  # killed ones ran again
    best = min(rows, key=lambda x: x["metric"])
    assert f"best {best['id']}" in r.stdout


def test_ray_engine_local_cluster(tmp_path):
    """Trials run in Ray worker processes: each trial's log names its Ray worker (written by
    the trial itself, from inside the worker) and its pid is neither the sweep's nor pytest's."""
    import ray  # noqa: F401  (a test dependency: missing, the test fails instead of skipping)

    spec = _spec(tmp_path, grid={"lr": [0.01, 0.03]}, overrides={"steps": 10})
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "drlab", "sweep", str(spec), "--out", str(out)]
    proc = subprocess.Popen(
        cmd + ["--engine", "ray", "--workers", "2"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    try:
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    rows = _rows(out / "index.sqlite")
    assert len(rows) == 2 and all(x["status"] == "done" for x in rows)
    for x in rows:
        log = (out / "logs" / f"{x['id']}.log").read_text()
        header = next(ln for ln in log.splitlines() if ln.startswith(f"=== trial {x['id']} pid"))
        assert f"pid {x['pid']} " in header and " ray worker " in header, header
        assert len(header.split(" ray worker ")[1].strip()) >= 16  # a Ray worker id
        assert x["pid"] not in (proc.pid, os.getpid())
        assert [q["step"] for q in read_metrics(x["run_dir"])] == list(range(10))


def _summary(row):
    return json.loads((Path(row["run_dir"]) / "summary.json").read_text())


def test_edited_spec_keeps_old_trials_out_and_best_uses_its_metric(tmp_path, capsys):
    out = tmp_path / "sw"
    a = _spec(tmp_path, overrides={"steps": 6}, grid={"lr": [0.01, 0.05]})
    assert sweep.cli_sweep([str(a), "--out", str(out), "--workers", "2"]) == 0
    first = {r["id"]: r for r in _rows(out / "index.sqlite")}
    capsys.readouterr()
    # edited: one lr kept (same resolved config -> same trial, reused), one new, a new metric
    b = _spec(
        tmp_path,
        overrides={"steps": 6},
        grid={"lr": [0.05, 0.1]},
        metric={"name": "final_loss", "mode": "max"},
    )
    assert sweep.cli_sweep([str(b), "--out", str(out), "--workers", "2"]) == 0
    log = capsys.readouterr().out
    assert "spec changed" in log and "grid.lr" in log and "metric.mode" in log
    assert "metric.name" in log and "1 trial(s) of the old spec" in log
    rows = {r["id"]: r for r in _rows(out / "index.sqlite")}
    assert len(rows) == 3  # the old trial stays in the index ...
    cur = [r for r in rows.values() if json.loads(r["params"])["lr"] in (0.05, 0.1)]
    assert "2/2 trials done" in log  # ... but not in the results
    reused = next(r for r in cur if json.loads(r["params"])["lr"] == 0.05)
    assert reused["id"] in first and reused["finished"] == first[reused["id"]]["finished"]
    # best by the NEW metric and mode, from the trials' own summaries
    want = max(cur, key=lambda r: _summary(r)["final_loss"])
    assert f"best {want['id']} final_loss={_summary(want)['final_loss']:.6g}" in log
    for r in rows.values():  # the stored metric column follows the spec's metric
        assert r["metric"] == pytest.approx(_summary(r)["final_loss"])
    # the report shows the current trials only
    from drlab.framework.lab.report import write_sweep_report

    html = write_sweep_report(out, trial_reports=False).read_text()
    old_id = next(i for i in first if i not in {r["id"] for r in cur})
    assert old_id not in html and all(r["id"] in html for r in cur)
    assert "1 trial(s) of an earlier spec" in html
    # a spec naming a default value too (nan_at_step=-1) resolves to the same configs: the
    # trials are reused and take this spec's params (the index kept the first spec's, so the
    # report's table showed another spec's columns)
    c = _spec(tmp_path, overrides={"steps": 6}, grid={"lr": [0.05, 0.1], "nan_at_step": [-1]})
    assert sweep.cli_sweep([str(c), "--out", str(out), "--workers", "2"]) == 0
    assert "2 done, 0 to run" in capsys.readouterr().out
    rows = {r["id"]: r for r in _rows(out / "index.sqlite")}
    for r in cur:
        assert json.loads(rows[r["id"]]["params"]) == {**json.loads(r["params"]), "nan_at_step": -1}


def test_duplicate_grid_points_run_once(tmp_path, capsys):
    out = tmp_path / "dup"
    # 0.02 twice, and lr=0.02 is also the default: three spellings of one config
    spec = _spec(tmp_path, overrides={"steps": 4}, grid={"lr": [0.02, 0.02, 2e-2]})
    assert sweep.cli_sweep([str(spec), "--out", str(out), "--workers", "2"]) == 0
    log = capsys.readouterr().out
    assert "1 trials (2 duplicate point(s) merged), 0 done, 1 to run" in log
    rows = _rows(out / "index.sqlite")
    assert len(rows) == 1 and rows[0]["attempts"] == 1
    assert [q["step"] for q in read_metrics(rows[0]["run_dir"])] == list(range(4))
    # one row read back by id (what the sweep does after each trial) equals the full listing's
    from drlab.framework.lab.sweep.index import Index

    idx = Index(out / "index.sqlite", readonly=True)
    assert [idx.trial(r["id"]) for r in idx.trials()] == idx.trials()
    assert idx.trial("no-such-trial") is None


def test_edited_optuna_spec_refused(tmp_path, capsys):
    import optuna  # noqa: F401  (a test dependency: missing, the test fails instead of skipping)

    out = tmp_path / "opt"
    base = {"overrides": {"steps": 3}, "grid": None}
    a = _spec(tmp_path, **base, optuna={"n_trials": 1, "space": {"lr": {"uniform": [0.01, 0.1]}}})
    assert sweep.cli_sweep([str(a), "--out", str(out)]) == 0
    capsys.readouterr()
    b = _spec(tmp_path, **base, optuna={"n_trials": 1, "space": {"lr": {"uniform": [0.01, 0.5]}}})
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert sweep.cli_sweep([str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "optuna.space.lr.uniform" in err[0], err
    assert "holds an optuna sweep" in err[0]
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # an optuna spec pointed at a grid sweep's folder: said as such (it said "an optuna sweep")
    grid = tmp_path / "grid"
    g = _spec(tmp_path, overrides={"steps": 3}, grid={"lr": [0.01]})
    assert sweep.cli_sweep([str(g), "--out", str(grid)]) == 0
    capsys.readouterr()
    b = _spec(tmp_path, **base, optuna={"n_trials": 1, "space": {"lr": {"uniform": [0.01, 0.5]}}})
    assert sweep.cli_sweep([str(b), "--out", str(grid)]) == 2
    assert "holds a grid/random sweep of another spec" in capsys.readouterr().err


def test_a_metric_that_is_there_but_not_a_number_is_said_so():
    """The no-best-trial warning told a key that every trial has but that holds no number (a
    dict of losses) "none of the trials has it"; now it says which of the two it is."""
    from drlab.framework.lab.sweep.run import missing_metric_warning

    rows = [{"status": "done", "metrics": {"loss": 0.5, "losses": {"a": 1.0}, "note": "x"}}]
    assert "'losses' is no finite number in any of the 1" in missing_metric_warning(rows, "losses")
    assert "'note' is no finite number" in missing_metric_warning(rows, "note")
    typo = missing_metric_warning(rows, "los")
    assert "'los' is in none of the 1" in typo and "loss, losses.a" in typo
    assert missing_metric_warning(rows, "loss") is None
    # some trials without a finite metric: named, with what they hold (it said nothing)
    rows = [
        {"id": "a", "status": "done", "metrics": {"loss": 0.5}},
        {"id": "b", "status": "done", "metrics": {"loss": "nan"}},
        {"id": "c", "status": "done", "metrics": {}},
    ]
    w = missing_metric_warning(rows, "loss")
    assert "in 2 of the 3 finished trial(s)" in w and "b (nan), c (None)" in w, w


def test_the_index_follows_the_trial_directories(tmp_path, capsys):
    """The sweep trusted its index over the disk: a done trial whose folder was deleted stayed
    done (and the best, pointing at a missing folder), and a trial extended by hand kept its
    old metric in the index while its summary.json said otherwise. A rerun now runs the first
    again and reads the second's summary; a rerun with nothing changed says nothing."""
    import shutil

    from drlab.framework.lab.runner import cli_run

    out = tmp_path / "sw"
    spec = _spec(tmp_path, overrides={"steps": 4}, grid={"lr": [0.01, 0.03]})
    assert sweep.cli_sweep([str(spec), "--out", str(out), "--no-tensorboard"]) == 0
    capsys.readouterr()
    assert sweep.cli_sweep([str(spec), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "2 done, 0 to run" in log and "sweep: trial" not in log
    gone, grown = _rows(out / "index.sqlite")
    shutil.rmtree(gone["run_dir"])
    assert cli_run(["toy", "--resume", grown["run_dir"], "steps=6", "--no-tensorboard"]) == 0
    capsys.readouterr()
    assert sweep.cli_sweep([str(spec), "--out", str(out), "--no-tensorboard"]) == 0
    log = capsys.readouterr().out
    assert f"trial {gone['id']}:" in log and "holds no finished run" in log
    assert f"trial {grown['id']}: its summary.json changed" in log and "1 to run" in log
    rows = {r["id"]: r for r in _rows(out / "index.sqlite")}
    assert rows[gone["id"]]["status"] == "done"
    assert (Path(gone["run_dir"]) / "summary.json").exists()
    mse = json.loads((Path(grown["run_dir"]) / "summary.json").read_text())["mse"]
    assert rows[grown["id"]]["metric"] == pytest.approx(mse)


def test_a_rerun_sweep_keeps_its_plugins(tmp_path, capsys):
    """A sweep started with a plugin that replaces a built-in loss, rerun with one more trial
    and no --plugin: the new trial runs with the plugin's loss too (the index records the
    plugins), not drlab's own under the same name ranked beside the others."""
    plug = tmp_path / "rep.py"
    plug.write_text(
        "from drlab import register_loss\n\n"
        '@register_loss("toy_l1", replace=True)\n'
        "def toy_l1(pred, target):\n"
        "    return (pred - target).abs().mean() * 0 + 7.0\n"
    )
    out = tmp_path / "sw"
    kw = dict(overrides={"steps": 2, "losses.toy_l1": 1.0}, metric={"name": "mse"})
    spec = _spec(tmp_path, grid={"lr": [0.01]}, **kw)
    assert run_sweep(spec, out, plugins=[str(plug)], tensorboard=False, log=lambda *a, **k: 0) == 0
    spec = _spec(tmp_path, grid={"lr": [0.01, 0.02]}, **kw)
    assert run_sweep(spec, out, tensorboard=False, log=lambda *a, **k: 0) == 0
    rows = _rows(out / "index.sqlite")
    assert len(rows) == 2
    for x in rows:
        l1 = [q["loss/toy_l1"] for q in read_metrics(x["run_dir"])]
        assert l1 == pytest.approx([7.0, 7.0]), (x["params"], l1)


def test_a_late_failure_report_leaves_a_done_trial_done(tmp_path):
    """The worker and the parent both report each trial: once one of them has reported it done
    (with its metric), a failure report that comes after (the parent losing the worker after
    its result was written) changes nothing, and a second done report does not overwrite the
    first; a failure before any done report marks the trial failed."""
    idx = sweep.Index(tmp_path / "index.sqlite")
    idx.create()
    for tid in ("a", "b"):
        idx.add({"id": tid, "idx": 0, "params": {}, "config": {}, "run_dir": tmp_path / tid})
        idx.mark_running(tid, 123)
    idx.mark_result("a", {"status": "done", "summary": {"loss": 0.25}}, "loss")
    idx.mark_result("a", {"status": "failed", "error": "worker lost"}, "loss")
    idx.mark_result("a", {"status": "done", "summary": {"loss": 9.0}}, "loss")
    a = idx.trial("a")
    assert a["status"] == "done" and a["metric"] == 0.25 and not a["error"], a
    idx.mark_result("b", {"status": "failed", "error": "boom"}, "loss")
    b = idx.trial("b")
    assert b["status"] == "failed" and b["error"] == "boom" and b["metric"] is None, b


def test_random_sweep_distributions_follow_their_laws():
    """4,000 draws of a `random:` space: loguniform is uniform in log (a quarter of the draws in
    each quarter of [log lo, log hi]), uniform uniform, randint covers both ends evenly, choice
    picks each option about equally. The bounds are 5 binomial spreads (0.034 for a quarter)."""
    spec = {
        "random": {
            "n": 4000,
            "seed": 1,
            "space": {
                "lr": {"loguniform": [1e-4, 1e-0]},
                "w": {"uniform": [-2.0, 2.0]},
                "k": {"randint": [1, 4]},
                "h": {"choice": ["a", "b"]},
            },
        }
    }
    pts = sweep.expand(spec)
    assert len(pts) == 4000
    lr = [p["lr"] for p in pts]
    w = [p["w"] for p in pts]
    for q in range(4):
        in_lr = sum(10.0 ** (-4 + q) <= x < 10.0 ** (-3 + q) for x in lr) / len(lr)
        in_w = sum(-2.0 + q <= x < -1.0 + q for x in w) / len(w)
        assert abs(in_lr - 0.25) < 0.034 and abs(in_w - 0.25) < 0.034, (q, in_lr, in_w)
    ks = [p["k"] for p in pts]
    assert set(ks) == {1, 2, 3, 4} and all(abs(ks.count(k) / 4000 - 0.25) < 0.034 for k in set(ks))
    assert abs([p["h"] for p in pts].count("a") / 4000 - 0.5) < 0.04


def test_best_trial_is_a_done_trial_by_the_mode():
    """`best_trial` picks among DONE trials only (a failed or pending row may still carry the
    metric of an earlier run), the lowest for mode min and the highest for max, reading each
    trial's own summary; None when no done trial has the metric."""
    from drlab.framework.lab.sweep.run import best_trial

    def row(tid, status, mse):
        return {"id": tid, "status": status, "metrics": {"mse": mse}}

    rows = [
        row("a", "done", 0.5),
        row("b", "failed", 0.01),
        row("c", "pending", 0.02),
        row("d", "done", 0.3),
        row("e", "done", 0.9),
        row("f", "running", 5.0),
    ]
    assert best_trial(rows, "mse", "min")["id"] == "d"
    assert best_trial(rows, "mse", "max")["id"] == "e"
    assert best_trial(rows, "mse", "min")["metric"] == 0.3
    assert best_trial(rows, "other", "min") is None
    assert best_trial([row("b", "failed", 0.01)], "mse") is None
