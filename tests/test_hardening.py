"""Resume safety: data-only checkpoints (a payload never runs), every experiment's checkpoint
layout loads, corrupt metrics lines are kept, a failed resume leaves config.yaml alone, config
values are checked when the config is built (run, --resume with overrides, sweeps)."""

import hashlib
import json
import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from drlab.framework.errors import ConfigError, DrlabInputError
from drlab.framework.lab import runner
from drlab.framework.lab.checkpoints import (
    CheckpointError,
    list_checkpoints,
    load_latest_checkpoint,
    save_checkpoint,
    set_rng_states,
)
from drlab.framework.lab.metrics import read_metrics, scan_metrics, truncate_metrics
from drlab.framework.lab.runner import cli_run
from drlab.framework.testing import drlab_main, run_drlab

ROOT = Path(__file__).resolve().parent.parent


def tree_hashes(d: Path) -> dict:
    """{relative path: sha1} of every file under `d` (what "nothing touched" compares)."""
    return {
        str(p.relative_to(d)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(Path(d).rglob("*"))
        if p.is_file()
    }


def drlab(*args, timeout=120):
    return run_drlab(args, cwd=ROOT, timeout=timeout)


class Payload:
    """Unpickling this runs ``touch MARKER`` (what a hostile checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hard") / "toy"
    args = ["toy", "--out", str(out), "steps=6", "checkpoint_every=3", "--no-tensorboard"]
    assert cli_run(args) == 0
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_payload_checkpoint_refused_and_never_runs(toy_run, tmp_path):
    out = _copy(toy_run, tmp_path / "run")
    (out / "status").write_text("failed\nkilled\n")  # a run to continue
    marker = tmp_path / "PWNED"
    step, path = list_checkpoints(out)[-1]
    ck = torch.load(path, weights_only=False)  # drlab's own file, loaded by the test
    ck["state"]["extra"] = Payload(marker)
    torch.save(ck, path)
    # the payload really runs when loaded the old way (the test is not vacuous)
    torch.load(path, weights_only=False)
    assert marker.exists()
    marker.unlink()

    before = tree_hashes(out)
    r = drlab("run", "toy", "--resume", out, "steps=9")
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert path.name in lines[0] and "refused" in lines[0]
    assert not marker.exists(), "the checkpoint's payload ran"
    assert tree_hashes(out) == before
    # the path sweeps use (a trial directory resumed on its own) refuses it too
    with pytest.raises(CheckpointError, match="refused"):
        runner.prepare("toy", [], out, None, auto_resume=True)
    assert not marker.exists()


def _adam(module):
    opt = torch.optim.Adam([{"params": [module.weight]}, {"params": [module.bias], "lr": 0.1}])
    module(torch.ones(2, module.in_features)).pow(2).sum().backward()
    opt.step()
    return opt


def test_every_experiments_checkpoint_layout_loads(tmp_path):
    """The states toy, lego, neo3df and wrinkles pass to run.checkpoint() (same types; the quick
    runs' real files were checked too, see the hardening notes), and the RNG states come back."""
    lin = torch.nn.Linear(3, 2)
    states = {
        "toy": {"model": lin.state_dict(), "opt": _adam(lin).state_dict()},
        "lego": {"dt": torch.nn.Sequential(lin).state_dict(), "opt": _adam(lin).state_dict()},
        "neo3df": {
            "results": [{"case": 0, "miou_after": 0.8, "offsets_gt": None, "iou": {"nose": 0.9}}],
            "offsets": torch.zeros(4, 3),
            "opt": _adam(lin).state_dict(),
        },
        "wrinkles": {
            "results": {
                "light": {"estimated": [np.array([0.1, 0.2, 3.0])], "refined": True},
                "targets": [{"pso": {"params": {"depth": np.float64(0.3)}, "n": np.int64(5)}}],
                "image": np.zeros((2, 2, 3), np.float32),
            }
        },
    }
    for name, state in states.items():
        d = tmp_path / name
        torch.manual_seed(1)
        np.random.seed(2)
        random.seed(3)
        save_checkpoint(d, 7, state)
        want = (torch.rand(2), np.random.rand(2), random.random())
        torch.rand(5), np.random.rand(5), random.random()  # move every generator on
        ck = load_latest_checkpoint(d)
        assert ck["step"] == 7
        set_rng_states(ck["rng"])
        got = (torch.rand(2), np.random.rand(2), random.random())
        assert torch.equal(got[0], want[0]) and np.array_equal(got[1], want[1]), name
        assert got[2] == want[2], name
        s = ck["state"]
        if name == "wrinkles":
            r = s["results"]
            assert np.array_equal(r["light"]["estimated"][0], [0.1, 0.2, 3.0])
            assert r["targets"][0]["pso"]["params"]["depth"] == 0.3
        else:
            key = "model" if name == "toy" else "dt" if name == "lego" else "offsets"
            assert key in s
            assert s["opt"]["param_groups"][1]["lr"] == 0.1


def test_a_state_a_resume_could_not_load_is_refused_when_saved(tmp_path):
    """A state holding a Path or an object was written without a word, and every later --resume
    refused the checkpoint (only found after the crash): `save_checkpoint` reads it back as a
    resume does and raises a TypeError naming the step, writing nothing."""
    import fractions

    for bad in ({"p": Path("/tmp")}, {"f": fractions.Fraction(1, 3)}):
        d = tmp_path / "r"
        with pytest.raises(TypeError, match="checkpoint of step 4: its state holds objects"):
            save_checkpoint(d, 4, bad)
        assert not (d / "checkpoints" / "step_00000004.pt").exists()
    save_checkpoint(tmp_path / "ok", 4, {"t": torch.zeros(2), "a": np.zeros(2), "n": [1, "x"]})
    assert load_latest_checkpoint(tmp_path / "ok")["step"] == 4


def test_not_a_drlab_checkpoint_refused(tmp_path):
    d = tmp_path / "r"
    (d / "checkpoints").mkdir(parents=True)
    torch.save([1, 2, 3], d / "checkpoints" / "step_00000003.pt")
    with pytest.raises(CheckpointError, match="not a drlab checkpoint"):
        load_latest_checkpoint(d)
    (d / "checkpoints" / "step_00000003.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_latest_checkpoint(d)


def _metrics_file(d: Path, lines) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    p = d / "metrics.jsonl"
    p.write_bytes(b"".join(lines))
    return p


def test_truncate_keeps_a_corrupt_middle_line_drops_only_a_torn_tail(tmp_path):
    rec = lambda s: (json.dumps({"step": s, "loss": 1.0 / (s + 1)}) + "\n").encode()  # noqa: E731
    bad = b'\xff\xfe{"step": 99, garbage\n'
    lines = [rec(s) for s in range(4)] + [bad] + [rec(s) for s in range(4, 10)]
    p = _metrics_file(tmp_path / "a", lines + [b'{"step": 10, "lo'])
    scan = scan_metrics(tmp_path / "a")
    assert [r["step"] for r in scan.records] == list(range(10))
    assert scan.bad_lines == [(5, bad[:-1])] and scan.torn_tail == b'{"step": 10, "lo'
    warned = []
    assert truncate_metrics(tmp_path / "a", 6, warn=warned.append) == 7
    assert p.read_bytes() == b"".join(lines[:5] + lines[5:8])  # bad line kept where it was
    assert len(warned) == 1 and "line 5" in warned[0] and "metrics.jsonl" in warned[0]
    assert [r["step"] for r in read_metrics(tmp_path / "a")] == list(range(7))
    # a last line that is complete but lacks its newline is kept (and gets one)
    p = _metrics_file(tmp_path / "b", [rec(0), rec(1)[:-1]])
    assert truncate_metrics(tmp_path / "b", 5, warn=warned.append) == 2
    assert p.read_bytes() == rec(0) + rec(1)
    # a corrupt LAST line with its newline is not torn: it is kept too
    p = _metrics_file(tmp_path / "c", [rec(0), b"oops\n"])
    n_warned = len(warned)
    truncate_metrics(tmp_path / "c", 5, warn=warned.append)
    assert p.read_bytes() == rec(0) + b"oops\n"
    # ... and reported as a corrupt line (a warning names it), not taken for a torn tail
    scan = scan_metrics(tmp_path / "c")
    assert scan.bad_lines == [(2, b"oops")] and scan.torn_tail is None
    assert len(warned) == n_warned + 1 and "line 2" in warned[-1]


def test_resume_keeps_history_after_a_corrupt_line(toy_run, tmp_path):
    out = _copy(toy_run, tmp_path / "run")
    p = out / "metrics.jsonl"
    lines = p.read_bytes().splitlines(keepends=True)
    garbage = b"\x00\x9c not json at all\n"
    p.write_bytes(b"".join(lines[:2] + [garbage] + lines[2:]))
    r = drlab("run", "toy", "--resume", out, "steps=9", "--no-tensorboard")
    assert r.returncode == 0, r.stderr
    assert "metrics.jsonl" in r.stderr and "line 3" in r.stderr and "warning" in r.stderr
    assert [x["step"] for x in read_metrics(out)] == list(range(9))
    assert p.read_bytes().splitlines(keepends=True)[2] == garbage
    # the report shows it too
    r = drlab("report", out)
    assert r.returncode == 0, r.stderr
    assert "corrupt line" in (out / "report.html").read_text()
    assert "warning" in r.stderr and "line 3" in r.stderr  # and on stderr, as its docs promise


def test_failed_resume_keeps_config_yaml(toy_run, tmp_path, capsys):
    out = _copy(toy_run, tmp_path / "run")
    (out / "status").write_text("failed\nkilled\n")
    before = {f: (out / f).read_bytes() for f in ("config.yaml", "run.json")}
    # an override the checkpoint cannot take: the model's size (exit 2: the run is left as
    # it was, status included)
    assert cli_run(["toy", "--resume", str(out), "hidden=32", "steps=9"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "size mismatch" in err[0], err
    assert {f: (out / f).read_bytes() for f in before} == before
    # the saved config still resumes; config.yaml changes once the resumed run has started
    assert cli_run(["toy", "--resume", str(out), "steps=9", "--no-tensorboard"]) == 0
    assert yaml.safe_load((out / "config.yaml").read_text())["steps"] == 9
    info = json.loads((out / "run.json").read_text())
    assert info["resumes"] == 1 and info["resume_overrides"] == [["steps=9"]]
    assert [x["step"] for x in read_metrics(out)] == list(range(9))


def test_config_values_checked_when_built(toy_run, tmp_path):
    from drlab.framework.lab.config import build_config
    from drlab.runs.toy.experiment import ToyConfig

    for bad, key in (
        ("steps=0", "steps=0"),
        ("steps=-5", "steps=-5"),
        ("lr=-1", "lr=-1"),
        ("hidden=0", "hidden=0"),
        ("batch=0", "batch=0"),
        ("n_data=-1", "n_data=-1"),
        ("noise=-0.1", "noise=-0.1"),
        ("losses.toy_mse=-1", "losses.toy_mse=-1"),
        ("losses.toy_mse=0", "losses="),
    ):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            build_config(ToyConfig, [], [bad])
    # through --resume with an override: exit 2, nothing touched
    out = _copy(toy_run, tmp_path / "run")
    before = tree_hashes(out)
    with pytest.raises(DrlabInputError, match="steps=0"):
        runner.prepare("toy", ["steps=0"], None, out)
    assert cli_run(["toy", "--resume", str(out), "steps=0"]) == 2
    assert tree_hashes(out) == before
    # through a sweep: refused before DIR exists
    from drlab.framework.lab.sweep import cli_sweep

    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"experiment": "toy", "grid": {"steps": [5, 0]}}))
    assert cli_sweep([str(spec), "--out", str(tmp_path / "sw")]) == 2
    assert not (tmp_path / "sw").exists()


def test_user_files_of_a_config_checked_before_the_run_dir(tmp_path, capsys):
    """A user's exemplar meshes (lego) or label maps (neo3df) that do not load: exit 2, one
    line naming the file, and no run directory (they used to fail inside the run, leaving a
    half-written one with status failed)."""
    import trimesh

    ico = tmp_path / "ico.obj"
    trimesh.creation.icosphere(subdivisions=1).export(ico)
    bad_png, cam = tmp_path / "bad.png", tmp_path / "cam.json"
    bad_png.write_bytes(b"not a png")
    cam.write_text("{}")
    assert drlab("face", "sample", "--n", "1", "--out", tmp_path / "fs").returncode == 0
    face = tmp_path / "fs" / "face_000.obj"
    cases = [
        ("lego", [f"identity_mesh={tmp_path / 'none.obj'}", f"stylized_mesh={ico}"], "none.obj"),
        ("lego", [f"identity_mesh={ico}", f"stylized_mesh={ico}"], "topology"),
        ("lego", [f"identity_mesh={face}", f"stylized_mesh={face}"], "no style to learn"),
        ("neo3df", [f"target_png={bad_png}", f"target_camera={cam}"], "cam.json"),
    ]
    for k, (name, overrides, what) in enumerate(cases):
        out = tmp_path / f"run{k}"
        rc = drlab_main(["run", name, "quick=true", *overrides, "--out", out])
        err = capsys.readouterr().err  # in this process: a refusal needs no interpreter start
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and what in lines[0], err
        assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_quick_says_which_set_keys_it_caps(tmp_path):
    """quick=true keeps its caps, but a key the user set that it runs at another value is named
    in one warning (it used to be ignored silently); keys left at their defaults are not."""
    import warnings

    for name, given, key in (
        ("toy", "steps=50", "steps=50 -> 20"),
        ("lego", "steps=10", "steps=10 -> 3"),
        ("wrinkles", "n_targets=3", "n_targets=3 -> 1"),
    ):
        with pytest.warns(UserWarning, match=key):
            runner.prepare(name, ["quick=true", given], tmp_path / f"{name}_run")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # nothing set: nothing to say
            runner.prepare(name, ["quick=true"], tmp_path / f"{name}_run")
        assert not (tmp_path / f"{name}_run").exists()  # prepare writes nothing


def test_the_nan_message_says_whether_a_checkpoint_exists(tmp_path, capsys):
    """ "the last good checkpoint is kept" was printed also when none had been written."""
    from drlab.framework.lab.runner import cli_run

    out = tmp_path / "early"
    assert cli_run(["toy", "--out", str(out), "nan_at_step=2", "checkpoint_every=10"]) == 1
    assert "no checkpoint had been written yet" in capsys.readouterr().err
    out = tmp_path / "late"
    assert cli_run(["toy", "--out", str(out), "nan_at_step=12", "checkpoint_every=5"]) == 1
    assert "the last good checkpoint (step 9) is kept" in capsys.readouterr().err


def test_drlab_without_a_command_says_so_on_stderr(capsys):
    from drlab.framework.cli.main import main

    assert main([]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["drlab: missing COMMAND (drlab --help lists them)"]
