"""A table of bad inputs walked through the CLI: each must give exit code 2, ONE stderr line
``drlab COMMAND: ...`` naming the problem (file or key), no traceback, no new file and every
pre-existing file byte-identical (the case's tree is hashed before and after).

Most cases run in-process through `drlab.framework.cli.main.main(argv)` (they fail before any
render); `SUBPROCESS` runs a representative subset, and every read-only-output case, through
the real ``python -m drlab`` (as root, without CAP_DAC_OVERRIDE, so permissions apply)."""

import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
import yaml

from drlab.framework.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def tree(d: Path) -> dict:
    """{relative path: sha1 (files) or 'dir'} of everything under `d`."""
    out = {}
    for p in sorted(Path(d).rglob("*")):
        rel = str(p.relative_to(d))
        out[rel] = hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


# ------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """A finished 4-step toy run (copied into the cases that need one)."""
    out = tmp_path_factory.mktemp("bad") / "run"
    saved = signal.getsignal(signal.SIGPIPE)
    try:
        rc = main(
            ["run", "toy", "steps=4", "checkpoint_every=2", "--no-tensorboard", "--out", str(out)]
        )
    finally:
        signal.signal(signal.SIGPIPE, saved)
    assert rc == 0
    (out / "status").write_text("failed\nkilled\n")  # so --resume has something to do
    return out


@pytest.fixture(scope="module")
def toy_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("badsw")
    spec = d / "spec.yaml"
    spec.write_text(yaml.safe_dump({"experiment": "toy", "overrides": {"steps": 2}}))
    saved = signal.getsignal(signal.SIGPIPE)
    try:
        assert main(["sweep", str(spec), "--out", str(d / "sw")]) == 0
    finally:
        signal.signal(signal.SIGPIPE, saved)
    return d / "sw"


def run_copy(case: Path, toy_run: Path, name: str = "run") -> Path:
    dst = case / name
    shutil.copytree(toy_run, dst)
    return dst


def write(p: Path, data) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data)
    return p


class Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def payload_checkpoint(case, toy_run):
    run = run_copy(case, toy_run)
    path = sorted((run / "checkpoints").glob("*.pt"))[-1]
    ck = torch.load(path, weights_only=False)
    ck["state"]["x"] = Payload(case.parent / f"{case.name}.PWNED")
    torch.save(ck, path)
    return ["run", "toy", "--resume", run], path.name


def sweep_spec(case, spec, name="spec.yaml"):
    return write(case / name, yaml.safe_dump(spec) if isinstance(spec, dict) else spec)


# --------------------------------------------------------------------------------- the table
# name -> setup(case_dir, fixtures) -> (argv, text the one stderr line must contain)
def _cases():
    C = {}

    def case(name):
        def deco(fn):
            C[name] = fn
            return fn

        return deco

    # ---- render
    @case("render_missing_mesh")
    def _(c, f):
        return ["render", c / "nope.obj", "--out", c / "o"], "nope.obj"

    @case("render_obj_index_past_int64")
    def _(c, f):
        m = write(c / "big.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999999\n")
        return ["render", m, "--out", c / "o"], "big.obj: face index out of range"

    @case("render_obj_negative_past_int64")
    def _(c, f):
        m = write(c / "neg.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -99999999999999999999999\n")
        return ["render", m, "--out", c / "o"], "neg.obj: face index out of range"

    @case("render_out_is_a_file")
    def _(c, f):
        m, o = write(c / "m.obj", TRI), write(c / "o", "x")
        return ["render", m, "--out", o], "--out"

    @case("render_out_under_a_file")
    def _(c, f):
        m, o = write(c / "m.obj", TRI), write(c / "file", "x")
        return ["render", m, "--out", o / "sub"], "is not a directory"

    @case("render_over_a_render_without_overwrite")
    def _(c, f):
        m = write(c / "m.obj", TRI)
        write(c / "o" / "manifest.json", json.dumps({"views": []}))
        return ["render", m, "--out", c / "o"], "--overwrite"

    @case("render_overwrite_without_manifest")
    def _(c, f):
        m = write(c / "m.obj", TRI)
        write(c / "o" / "mine.txt", "keep")
        return ["render", m, "--out", c / "o", "--overwrite"], "manifest.json is missing"

    @case("render_overwrite_manifest_escapes")
    def _(c, f):
        m = write(c / "m.obj", TRI)
        write(c / "o" / "manifest.json", json.dumps({"views": [{"files": {"mask": "../m.obj"}}]}))
        return ["render", m, "--out", c / "o", "--overwrite"], "not a file name"

    @case("render_overwrite_manifest_wrong_type")
    def _(c, f):
        m = write(c / "m.obj", TRI)
        write(c / "o" / "manifest.json", "[1, 2]")
        return ["render", m, "--out", c / "o", "--overwrite"], "manifest.json: expected a JSON"

    @case("render_overwrite_manifest_not_utf8")
    def _(c, f):
        m = write(c / "m.obj", TRI)
        write(c / "o" / "manifest.json", b"\xff\xfe{")
        return ["render", m, "--out", c / "o", "--overwrite"], "manifest.json: not UTF-8"

    @case("render_sppp_zero")
    def _(c, f):
        return ["render", write(c / "m.obj", TRI), "--sppp", "0", "--out", c / "o"], "--sppp"

    @case("render_res_not_a_number")
    def _(c, f):
        return ["render", write(c / "m.obj", TRI), "--res", "abc", "--out", c / "o"], "--res"

    @case("render_mesh_past_float32")
    def _(c, f):
        m = write(c / "t.obj", "v 0 0 0\nv 1e31 0 0\nv 0 1e31 0\nf 1 2 3\n")
        return ["render", m, "--out", c / "o"], "t.obj: mesh radius"

    # ---- run
    @case("run_out_is_a_file")
    def _(c, f):
        return ["run", "toy", "--out", write(c / "o", "x")], "--out"

    @case("run_out_under_a_file")
    def _(c, f):
        return ["run", "toy", "--out", write(c / "file", "x") / "sub"], "is not a directory"

    @case("run_steps_zero")
    def _(c, f):
        return ["run", "toy", "steps=0", "--out", c / "o"], "steps=0"

    @case("run_lr_negative")
    def _(c, f):
        return ["run", "toy", "--lr", "-1", "--out", c / "o"], "lr=-1"

    @case("run_sizes_zero")
    def _(c, f):
        return ["run", "toy", "hidden=0", "--out", c / "o"], "hidden=0"

    @case("run_config_file_not_utf8")
    def _(c, f):
        y = write(c / "c.yaml", b"steps: \xff\n")
        return ["run", "toy", "--config", y, "--out", c / "o"], "c.yaml: not UTF-8"

    # ---- --resume
    @case("resume_empty_config")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "config.yaml", "")
        return ["run", "toy", "--resume", run], "config.yaml is empty"

    @case("resume_invalid_yaml_config")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "config.yaml", "steps: [1, \n")
        return ["run", "toy", "--resume", run], "config.yaml: invalid YAML"

    @case("resume_config_not_a_mapping")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "config.yaml", "- 1\n- 2\n")
        return ["run", "--resume", run], "top level must be a mapping"

    @case("resume_config_not_utf8")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "config.yaml", b"steps: 4\n\xff\xff\n")
        return ["run", "--resume", run], "config.yaml: not UTF-8"

    @case("resume_config_unknown_key")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "config.yaml", "steps: 4\nstepz: 3\n")
        return ["run", "--resume", run], "'stepz'"

    @case("resume_run_json_wrong_type")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "run.json", "[1, 2, 3]")
        return ["run", "--resume", run], "run.json: expected a JSON object"

    @case("resume_run_json_not_utf8")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        write(run / "run.json", b'{"experiment": "\xff"}')
        return ["run", "--resume", run], "run.json: not UTF-8"

    @case("resume_override_steps_zero")
    def _(c, f):
        return ["run", "toy", "--resume", run_copy(c, f["toy_run"]), "steps=0"], "steps=0"

    @case("resume_payload_checkpoint")
    def _(c, f):
        argv, name = payload_checkpoint(c, f["toy_run"])
        return argv, f"{name}: refused"

    @case("resume_garbage_checkpoint")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        path = sorted((run / "checkpoints").glob("*.pt"))[-1]
        path.write_bytes(b"not a checkpoint")
        return ["run", "--resume", run], f"{path.name}: unreadable"

    @case("resume_checkpoint_wrong_layout")
    def _(c, f):
        run = run_copy(c, f["toy_run"])
        path = sorted((run / "checkpoints").glob("*.pt"))[-1]
        torch.save({"step": "three"}, path)
        return ["run", "--resume", run], "not a drlab checkpoint"

    # ---- sweep
    @case("sweep_workers_not_a_number")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy", "workers": "abc"})
        return ["sweep", s, "--out", c / "sw"], "workers"

    @case("sweep_workers_negative")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy", "workers": -1})
        return ["sweep", s, "--out", c / "sw"], "workers must be a positive integer"

    @case("sweep_cli_workers_negative")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy"})
        return ["sweep", s, "--out", c / "sw", "--workers", "-1"], "--workers"

    @case("sweep_out_is_a_file")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy"})
        return ["sweep", s, "--out", write(c / "o", "x")], "--out"

    @case("sweep_out_under_a_file")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy"})
        return ["sweep", s, "--out", write(c / "file", "x") / "sw"], "is not a directory"

    @case("sweep_corrupt_index")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy"})
        write(c / "sw" / "index.sqlite", b"SQLite format 3\x00" + b"\x13" * 300)
        return ["sweep", s, "--out", c / "sw"], "index.sqlite"

    @case("sweep_grid_steps_zero")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy", "grid": {"steps": [3, 0]}})
        return ["sweep", s, "--out", c / "sw"], "steps=0"

    @case("sweep_spec_not_a_mapping")
    def _(c, f):
        return ["sweep", sweep_spec(c, "- a\n- b\n"), "--out", c / "sw"], "must be a mapping"

    @case("sweep_spec_not_utf8")
    def _(c, f):
        s = write(c / "spec.yaml", b"experiment: toy\n\xff\n")
        return ["sweep", s, "--out", c / "sw"], "spec.yaml: not UTF-8"

    @case("sweep_random_n_not_a_number")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy", "random": {"n": "abc", "space": {}}})
        return ["sweep", s, "--out", c / "sw"], "random.n"

    @case("sweep_unknown_loss")
    def _(c, f):
        s = sweep_spec(c, {"experiment": "toy", "grid": {"losses.nope": [1.0]}})
        return ["sweep", s, "--out", c / "sw"], "losses.nope"

    # ---- report
    for fname, data, want in (
        ("summary.json", b'{"mse": "\xff"}', "summary.json: not UTF-8"),
        ("summary.json", b"{oops", "summary.json: invalid JSON"),
        ("run.json", b"[1, 2]", "run.json: expected a JSON object"),
        ("env.json", b"42", "env.json: expected a JSON object"),
        ("config.yaml", b"steps: \xff\n", "config.yaml: not UTF-8"),
    ):

        def make(c, f, fname=fname, data=data, want=want):
            run = run_copy(c, f["toy_run"])
            write(run / fname, data)
            return ["report", run], want

        C[f"report_{fname.replace('.', '_')}_{want.split(': ')[1].split()[0]}"] = make

    @case("report_corrupt_index")
    def _(c, f):
        write(c / "sw" / "index.sqlite", b"this is not a database at all" * 20)
        return ["report", c / "sw"], "index.sqlite"

    @case("report_empty_index")
    def _(c, f):
        write(c / "sw" / "index.sqlite", b"")
        return ["report", c / "sw"], "index.sqlite"

    @case("report_index_of_a_sweep_with_a_bad_trial")
    def _(c, f):
        sw = c / "sw"
        shutil.copytree(f["toy_sweep"], sw)
        for rep in sw.rglob("report.html"):
            rep.unlink()
        trial = next((sw / "trials").iterdir())
        write(trial / "summary.json", b"[]")

        con = sqlite3.connect(sw / "index.sqlite")  # the index points at where the copy is
        con.execute("UPDATE trials SET run_dir=?", (str(trial),))
        con.commit()
        con.close()
        return ["report", sw], "summary.json: expected a JSON object"

    @case("report_not_a_directory")
    def _(c, f):
        return ["report", write(c / "f.txt", "x")], "is a file, not a run or sweep directory"

    return C


CASES = _cases()
# through the real entry point as well (one or more per command)
SUBPROCESS = {
    "render_obj_index_past_int64",
    "render_over_a_render_without_overwrite",
    "run_steps_zero",
    "resume_empty_config",
    "resume_payload_checkpoint",
    "sweep_workers_negative",
    "report_corrupt_index",
}


def _check(case_dir: Path, name: str, rc: int, err: str, want: str, before: dict):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (name, rc, err[-2000:])
    assert "Traceback" not in err, (name, err[-2000:])
    assert len(lines) == 1, (name, lines)
    cmd = name.split("_")[0]
    cmd = "run" if cmd == "resume" else cmd
    assert lines[0].startswith(f"drlab {cmd}: "), (name, lines[0])
    assert want in lines[0], (name, want, lines[0])
    assert tree(case_dir) == before, (name, "files changed")
    assert not list(case_dir.parent.glob(f"{case_dir.name}.PWNED")), (name, "payload ran")


def _setup(tmp_path, name, fixtures):
    case_dir = tmp_path / name
    case_dir.mkdir()
    argv, want = CASES[name](case_dir, fixtures)
    return case_dir, [str(a) for a in argv], want


def test_bad_inputs_in_process(tmp_path, capsys, toy_run, toy_sweep):
    fixtures = {"toy_run": toy_run, "toy_sweep": toy_sweep}
    saved = signal.getsignal(signal.SIGPIPE)
    try:
        for name in CASES:
            case_dir, argv, want = _setup(tmp_path, name, fixtures)
            before = tree(case_dir)
            capsys.readouterr()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                rc = main(argv)  # (main prints warnings to stderr as one line each)
            err = capsys.readouterr().err + "".join(f"warning: {w.message}\n" for w in caught)
            _check(case_dir, name, rc, err, want, before)
    finally:
        signal.signal(signal.SIGPIPE, saved)


def _drlab(argv, unprivileged=False):
    cmd = [sys.executable, "-m", "drlab", *argv]
    if unprivileged and os.geteuid() == 0:  # root ignores permission bits: drop the override
        if not shutil.which("setpriv"):
            pytest.skip("running as root without setpriv: cannot test read-only outputs")
        cmd = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", *cmd]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)


def test_bad_inputs_through_the_entry_point(tmp_path, toy_run, toy_sweep):
    fixtures = {"toy_run": toy_run, "toy_sweep": toy_sweep}
    for name in sorted(SUBPROCESS):
        case_dir, argv, want = _setup(tmp_path, name, fixtures)
        before = tree(case_dir)
        r = _drlab(argv)
        _check(case_dir, name, r.returncode, r.stderr, want, before)


def test_read_only_outputs(tmp_path, toy_run):
    """--out in a read-only folder (render, run, sweep) and --resume of a read-only run."""
    ro = tmp_path / "ro"
    ro.mkdir()
    mesh = write(tmp_path / "m.obj", TRI)
    spec = write(tmp_path / "s.yaml", yaml.safe_dump({"experiment": "toy"}))
    run = shutil.copytree(toy_run, ro / "run")
    cases = {
        "render": (["render", mesh, "--out", ro / "r"], "not writable"),
        "run": (["run", "toy", "--out", ro / "o"], "not writable"),
        "sweep": (["sweep", spec, "--out", ro / "sw"], "not writable"),
        "resume": (["run", "toy", "--resume", run], "not writable"),
    }
    for p in [ro, run, *run.rglob("*")]:
        if p.is_dir():
            p.chmod(0o555)
    try:
        for name, (argv, want) in cases.items():
            before = tree(tmp_path)
            r = _drlab([str(a) for a in argv], unprivileged=True)
            _check(tmp_path, name, r.returncode, r.stderr, want, before)
    finally:
        for p in [ro, run, *run.rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)
