"""Refusals and interruptions found by a probe of the CLI: bench options, face seeds, demo --out,
SIGTERM cleanup, and sweeps (paths relative to the sweep folder, a metric no trial has, an
unknown distribution). Every refusal: exit 2, one stderr line ``drlab COMMAND: ...``, nothing
written."""

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from drlab.framework.testing import drlab_main

ROOT = Path(__file__).resolve().parent.parent


_main = drlab_main  # main() in process, the SIGPIPE disposition it sets put back


def _files(d: Path) -> dict:
    """Every path under `d` (hidden ones included) with its bytes: what "nothing written" means."""
    return {str(p.relative_to(d)): p.read_bytes() if p.is_file() else None for p in d.rglob("*")}


def _refused(capsys, args, *needles, cmd=None):
    """Run `args`, assert the refusal rules, return the stderr line."""
    rc = _main(args)
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, (out, err)
    assert len(lines) == 1, err
    assert lines[0].startswith(f"drlab {cmd or args[0]}: "), lines[0]
    assert "Traceback" not in err and "usage:" not in err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ----------------------------------------------------------------------------------- bench
BAD_BENCH = [
    ("render", ["--res", "0"], "--res"),
    ("render", ["--res", "-8"], "--res"),
    ("render", ["--res", "abc"], "--res"),
    ("render", ["--res", "64,,128"], "--res"),
    ("render", ["--spp", "0"], "--spp"),
    ("render", ["--steps", "0"], "--steps"),
    ("render", ["--steps", "-2"], "--steps"),
    ("render", ["--sizes", "abc"], "--sizes"),
    ("render", ["--sizes", "0,16"], "--sizes"),
    ("render", ["--sppp", "-1"], "--sppp"),
    ("render", ["--quick"], "--quick"),
    ("arap", ["--bogus"], "--bogus"),
    ("arap", ["--sizes", "0"], "--sizes"),
    ("arap", ["--iters", "0"], "--iters"),
    ("arap", ["--repeats", "0"], "--repeats"),
    ("arap", ["--threads", "0"], "--threads"),
    ("arap", ["--cases", "sorkine:nope"], "--cases"),
    ("lego", ["--res", "2"], "--res"),
    ("lego", ["--steps", "0"], "--steps"),
    ("lego", ["--width", "0"], "--width"),
    ("lego", ["--style-codes", "0"], "--style-codes"),
    ("lego", ["--support-mask", "nan"], "--support-mask"),
    ("lego", ["--shared-lr-scale", "0"], "--shared-lr-scale"),
    ("lego", ["--memory-steps", "-1"], "--memory-steps"),
    ("lego", ["--quick"], "--quick"),
    ("wrinkles", ["--res", "8"], "--res"),
    ("wrinkles", ["--spp", "0"], "--spp"),
    ("wrinkles", ["--steps", "0"], "--steps"),
    ("wrinkles", ["--budget", "0"], "--budget"),
    ("wrinkles", ["--fit-res", "x"], "--fit-res"),
    ("wrinkles", ["--methods", "pso,nope"], "nope"),
    ("wrinkles", ["--bogus", "3"], "--bogus"),
    ("wrinkles", ["nosuchkey=1"], "nosuchkey"),
]


@pytest.mark.parametrize(
    "name,args,needle", BAD_BENCH, ids=[" ".join([c[0], *c[1]]) for c in BAD_BENCH]
)
def test_bench_options_checked_before_work(tmp_path, capsys, name, args, needle):
    """Every option of every bench is checked up front (a range or an unknown option is one
    line, exit 2) and the --json file is never written."""
    before = _files(tmp_path)
    _refused(capsys, ["bench", name, "--json", tmp_path / "b.json", *args], needle)
    assert _files(tmp_path) == before


@pytest.mark.parametrize("name,option", [("render", "--sizes"), ("arap", "--iters")])
def test_bench_name_help_shows_its_options(capsys, name, option):
    assert _main(["bench", name, "--help"]) == 0
    out = capsys.readouterr().out
    assert f"drlab bench {name}" in out and option in out


# ------------------------------------------------------------------------------------ face
# 2^63 .. 2^64 - 1 are the negative seeds again (torch takes those modulo 2^64)
@pytest.mark.parametrize(
    "seed", [str(2**64), "99999999999999999999", str(-(2**63) - 1), str(2**63), str(2**64 - 1)]
)
def test_face_sample_refuses_a_seed_torch_cannot_take(tmp_path, capsys, seed):
    _refused(
        capsys, ["face", "sample", "--n", 1, "--seed", seed, "--out", tmp_path / "o"], "--seed"
    )
    assert not any(tmp_path.iterdir())


def test_face_sample_negative_seed_still_works(tmp_path, capsys):
    assert _main(["face", "sample", "--n", 1, "--seed", -5, "--out", tmp_path / "o"]) == 0
    assert json.loads((tmp_path / "o" / "codes.json").read_text())["seed"] == -5


def test_face_sample_scale_message_states_the_range(tmp_path, capsys):
    line = _refused(capsys, ["face", "sample", "--n", 1, "--scale", "1e6", "--out", tmp_path / "o"])
    assert "--scale" in line and "< 100" in line and "> 0" in line


# ------------------------------------------------------------------------------------ demo
def test_demo_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "dfile"
    f.write_bytes(b"mine")
    _refused(capsys, ["demo", "--out", f], "--out", "not a directory")
    assert _files(tmp_path) == {"dfile": b"mine"}


# --------------------------------------------------------------------------------- SIGTERM
def test_sigterm_removes_the_temporary_folder(tmp_path):
    """SIGTERM is raised in the main thread like SIGINT, so the command's cleanup removes its
    hidden folder beside --out; the exit code is 143."""
    cmd = [sys.executable, "-m", "drlab", "face", "sample", "--n", "2000", "--out", "big"]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        deadline = time.time() + 120
        while not list(tmp_path.glob(".big.*/face_*.obj")):  # mid-way through writing
            assert proc.poll() is None, proc.stdout.read()
            assert time.time() < deadline, "no temporary folder appeared"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 143, proc.stdout.read()
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------- sweeps
def _write_spec(path: Path, **kw) -> Path:
    spec = {"experiment": "toy", "overrides": {"steps": 3}, "grid": {"lr": [0.01, 0.03]}}
    spec["metric"] = {"name": "mse", "mode": "min"}
    spec.update(kw)
    path.write_text(yaml.safe_dump(spec))
    return path


@pytest.fixture(scope="module")
def cwd_sweep(tmp_path_factory):
    """A finished 2-trial toy sweep started from its parent folder with a relative --out."""
    base = tmp_path_factory.mktemp("cwdsweep")
    spec = _write_spec(base / "spec.yaml")
    cmd = [sys.executable, "-m", "drlab", "sweep", "spec.yaml", "--out", "o_good"]
    p = subprocess.run(cmd + ["--no-tensorboard"], cwd=base, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    assert spec.exists()
    return base / "o_good"


def _trial_dirs(db: Path) -> list:
    con = sqlite3.connect(db)
    try:
        return [r[0] for r in con.execute("SELECT run_dir FROM trials")]
    finally:
        con.close()


def _report_from(cwd: Path, sweep_dir: Path) -> str:
    p = subprocess.run(
        [sys.executable, "-m", "drlab", "report", str(sweep_dir)],
        cwd=cwd,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    return (sweep_dir / "report.html").read_text()


def test_sweep_index_paths_are_relative_to_the_sweep(cwd_sweep, tmp_path):
    """index.sqlite stores trials/ID, so a moved copy, reported from elsewhere, reads its own
    trials; an index written before (paths relative to the old cwd) reads them too."""
    assert all(rd.startswith("trials/") for rd in _trial_dirs(cwd_sweep / "index.sqlite"))
    moved = tmp_path / "far" / "moved"
    shutil.copytree(cwd_sweep, moved)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    html = _report_from(elsewhere, moved)
    assert "No metrics." not in html and "Best trial" in html
    assert str(cwd_sweep) not in html  # nothing read from the original

    con = sqlite3.connect(moved / "index.sqlite")  # the old form: relative to the old cwd
    con.execute("UPDATE trials SET run_dir = 'o_good/' || run_dir")
    con.commit()
    con.close()
    html = _report_from(elsewhere, moved)
    assert "No metrics." not in html and "Best trial" in html


def test_sweep_metric_no_trial_has_is_a_warning(cwd_sweep, tmp_path, capsys):
    """The done trials are reused; the warning names the metric and the ones they have; exit
    stays 0 (the trials succeeded; which keys a summary holds is known only after a run)."""
    sw = tmp_path / "sw"
    shutil.copytree(cwd_sweep, sw)
    spec = _write_spec(tmp_path / "s.yaml", metric={"name": "nosuchmetric", "mode": "min"})
    assert _main(["sweep", spec, "--out", sw, "--no-tensorboard"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    warn = [ln for ln in err if ln.startswith("drlab sweep: warning: ")]
    assert len(warn) == 1, err
    assert "'nosuchmetric'" in warn[0] and "mse" in warn[0]


def test_sweep_unknown_distribution_is_named(tmp_path, capsys):
    spec = _write_spec(
        tmp_path / "s.yaml", grid=None, random={"n": 2, "space": {"lr": {"gaussian": [0, 1]}}}
    )
    before = _files(tmp_path)
    line = _refused(capsys, ["sweep", spec, "--out", tmp_path / "o"], "unknown distribution")
    assert "'gaussian'" in line and "uniform" in line and "randint" in line
    assert "bad arguments" not in line
    assert _files(tmp_path) == before


def test_sigterm_ends_a_sweep_without_waiting_for_its_trials(tmp_path):
    """The sweep's workers are killed (as when the sweep is killed outright), not waited for."""
    spec = _write_spec(tmp_path / "s.yaml", overrides={"steps": 100000}, grid={"lr": [0.01]})
    cmd = [sys.executable, "-m", "drlab", "sweep", str(spec), "--out", "sw", "--no-tensorboard"]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        deadline = time.time() + 120
        while not list(tmp_path.glob("sw/trials/*/metrics.jsonl")):
            assert proc.poll() is None, proc.stdout.read()
            assert time.time() < deadline, "the trial did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 143, proc.stdout.read()
    assert os.path.exists(tmp_path / "sw" / "index.sqlite")


def test_an_out_path_through_a_missing_folder_and_dotdot_is_checked_where_it_lands(
    tmp_path, capsys
):
    """`--out new/../done` with `new` missing: the check looked at the path as written (nothing
    there), then making `new` made it name `done`, and a new run went into a finished one (its
    checkpoint loaded, its config and summary rewritten, exit 0); a sweep went into a non-empty
    folder. Refused now, nothing written, no stray `new`."""
    done = tmp_path / "done"
    assert _main(["run", "toy", "steps=2", "--no-tensorboard", "--out", done]) == 0
    capsys.readouterr()
    before = _files(tmp_path)
    _refused(capsys, ["run", "toy", "steps=3", "--out", tmp_path / "new" / ".." / "done"], "holds")
    assert _files(tmp_path) == before and not (tmp_path / "new").exists()
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    spec = _write_spec(tmp_path / "spec.yaml")
    before = _files(tmp_path)
    _refused(capsys, ["sweep", spec, "--out", tmp_path / "new" / ".." / "full"], "not empty")
    assert _files(tmp_path) == before and not (tmp_path / "new").exists()


def test_an_out_name_longer_than_the_file_system_takes_is_one_line(tmp_path, capsys):
    """A 300-character folder name had ended in a 19-line ENAMETOOLONG traceback, exit 1."""
    before = _files(tmp_path)
    _refused(capsys, ["run", "toy", "--out", tmp_path / ("a" * 300)], "longer than 255 bytes")
    assert _files(tmp_path) == before


def test_typed_options_take_their_bounds_and_refuse_just_past_them():
    """`int_range` / `int_list` / `float_range` accept exactly their documented range, ends
    included (lo excluded with lo_open), and refuse the next value out, non-numbers, nan and
    inf, each refusal naming the range."""
    import argparse

    from drlab.framework.cli.args import float_range, int_list, int_range

    ok = int_range(1, 8)
    assert [ok(s) for s in ("1", "8", " 5")] == [1, 8, 5]
    for bad in ("0", "9", "2.5", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="between 1 and 8"):
            ok(bad)
    assert int_range(0)("123456") == 123456
    with pytest.raises(argparse.ArgumentTypeError, match=">= 0"):
        int_range(0)("-1")
    assert int_list(2, 4)("2,4, 3") == [2, 4, 3]
    for bad in ("1,3", "3,5", "3,,4", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="each between 2 and 4"):
            int_list(2, 4)(bad)
    f = float_range(0.0, 1.0)
    assert [f(s) for s in ("0", "1", "0.25")] == [0.0, 1.0, 0.25]
    g = float_range(0.0, lo_open=True)
    assert g("1e-9") == 1e-9
    for parse, bad in ((f, "1.0001"), (f, "-1e-9"), (g, "0"), (f, "nan"), (g, "inf"), (f, "a")):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a finite number"):
            parse(bad)
