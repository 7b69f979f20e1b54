"""Resume after a real SIGKILL: no repeated or missing steps, bit-identical final numbers."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from drlab.framework.lab.checkpoints import list_checkpoints
from drlab.framework.lab.rundir import read_status
from drlab.framework.lab.runner import cli_run

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["steps=40", "checkpoint_every=7", "--no-tensorboard"]


def _records(d):
    return [
        json.loads(l) for l in (Path(d) / "metrics.jsonl").read_text().splitlines() if l.strip()
    ]


def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    ref = tmp_path / "ref"
    assert cli_run(["toy", "--out", str(ref), *ARGS]) == 0

    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "drlab", "run", "toy", "--out", str(out), *ARGS, "delay=0.05"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 90
        while time.time() < deadline:  # wait for the second checkpoint (step 13), then kill
            if len(list_checkpoints(out)) >= 2 or proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.12)  # land between checkpoints
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert read_status(out)[0] == "running"
    ck_step = list_checkpoints(out)[-1][0]
    assert ck_step < 39
    logged = [r["step"] for r in _records(out)]
    assert logged and max(logged) >= ck_step  # steps after the checkpoint had been logged

    # resume (in a fresh process, as a user would), without the delay
    r = subprocess.run(
        [sys.executable, "-m", "drlab", "run", "toy", "--resume", str(out), "delay=0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stdout
    assert read_status(out) == ("done", None)
    got, want = _records(out), _records(ref)
    assert [x["step"] for x in got] == list(range(40))
    strip = lambda rs: [{k: v for k, v in x.items() if k != "time"} for x in rs]  # noqa: E731
    assert strip(got) == strip(want)  # every logged value bit-identical
    s_got = json.loads((out / "summary.json").read_text())
    s_want = json.loads((ref / "summary.json").read_text())
    assert s_got == s_want
    info = json.loads((out / "run.json").read_text())
    assert info["resumes"] == 1


def test_resume_refuses_bad_dirs(tmp_path, capsys):
    assert cli_run(["toy", "--resume", str(tmp_path / "nope")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=3", "--no-tensorboard"]) == 0
    # --out on an existing run: refused with a hint, nothing changed
    before = (out / "metrics.jsonl").read_text()
    assert cli_run(["toy", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert (out / "metrics.jsonl").read_text() == before
    # resuming a finished run is a no-op
    assert cli_run(["toy", "--resume", str(out)]) == 0
    assert (out / "metrics.jsonl").read_text() == before


def _tree(d):
    return {
        p.relative_to(d): p.read_bytes()
        for p in Path(d).rglob("*")
        if p.is_file() and p.name != ".lock"
    }


def test_resume_of_a_done_run_with_overrides_that_run_no_step(tmp_path, capsys):
    """A finished run resumed with overrides under which no step runs (a new lr, fewer steps)
    is refused with exit 2 and every file kept: before, its summary.json was rewritten from a
    run that never happened (``final_loss: "nan"``, ``steps`` of the override) and config.yaml
    claimed the new value. Overrides equal to the saved config are a no-op; more steps extend."""
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=6", "checkpoint_every=3"]) == 0
    before = _tree(out)
    capsys.readouterr()
    for ovr in (["lr=0.5"], ["steps=4"]):
        assert cli_run(["toy", "--resume", str(out), *ovr]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and "ran no further step" in err[0] and ovr[0] in err[0], err
        assert _tree(out) == before
    assert cli_run(["toy", "--resume", str(out), "steps=6", "lr=0.02"]) == 0  # the saved values
    assert "nothing to do" in capsys.readouterr().out and _tree(out) == before
    assert cli_run(["toy", "--resume", str(out), "steps=8", "--no-tensorboard"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 8 and isinstance(summary["final_loss"], float)
    assert [r["step"] for r in _records(out)] == list(range(8))


def test_an_unfinished_run_resumed_with_fewer_steps_than_its_checkpoint_is_refused(
    tmp_path, capsys
):
    """A run stopped at step 25 (checkpoints at 9 and 19) resumed with steps=15 finished with
    status done and a summary saying 15 steps that held the 20 steps of its checkpoint (a fresh
    steps=15 run gives other numbers). Refused with exit 2, one line, every file kept, as is
    any new config under which the resumed run runs no step (steps=20, lr=...); steps=25
    continues and gives the numbers of a fresh 25-step run."""
    out = tmp_path / "r"
    base = ["steps=30", "checkpoint_every=10", "--no-tensorboard"]
    assert cli_run(["toy", "--out", str(out), *base, "nan_at_step=25"]) == 1
    assert [s for s, _ in list_checkpoints(out)] == [9, 19]
    before = _tree(out)
    capsys.readouterr()
    for ovr in ("steps=15", "steps=20"):
        assert cli_run(["toy", "--resume", str(out), ovr, "nan_at_step=-1"]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and "from its checkpoint at step 19" in err[0], err
        assert "ran no further step" in err[0] and _tree(out) == before
        assert read_status(out)[0] == "failed"
    assert cli_run(["toy", "--resume", str(out), "steps=25", "nan_at_step=-1"]) == 0
    fresh = tmp_path / "fresh"
    assert cli_run(["toy", "--out", str(fresh), "steps=25", "--no-tensorboard"]) == 0
    got, want = (json.loads((d / "summary.json").read_text()) for d in (out, fresh))
    assert got == want


def test_a_run_stopped_after_its_last_checkpoint_resumed_with_a_new_config_is_refused(
    tmp_path, capsys
):
    """Stopped between its last checkpoint and its summary, then resumed with lr=0.5: no step
    ran, yet it was marked done under lr=0.5 with the old lr's numbers (neo3df: 75 summary keys
    off). Refused, files kept; a plain --resume finishes it."""
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=6", "checkpoint_every=3"]) == 0
    want = json.loads((out / "summary.json").read_text())
    (out / "summary.json").unlink()
    (out / "status").write_text("failed\nterminated (SIGTERM)\n")
    before = _tree(out)
    capsys.readouterr()
    assert cli_run(["toy", "--resume", str(out), "lr=0.5"]) == 2
    assert "ran no further step" in capsys.readouterr().err and _tree(out) == before
    assert cli_run(["toy", "--resume", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text()) == want


def test_a_resume_that_cannot_start_leaves_a_done_run_done(tmp_path, capsys):
    """A finished run resumed with an override its checkpoint cannot take (hidden=32: the
    weights do not fit) became a failed run (status, error.txt, env.json rewritten); it stays
    as it was, exit 2 with one line. A --config file on a done run counts as overrides (it was
    ignored: "already done; nothing to do")."""
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=6", "checkpoint_every=3"]) == 0
    before = _tree(out)
    capsys.readouterr()
    assert cli_run(["toy", "--resume", str(out), "hidden=32"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "size mismatch" in err[0] and "left as it was" in err[0], err
    assert _tree(out) == before and read_status(out)[0] == "done"
    cfg = tmp_path / "more.yaml"
    cfg.write_text("steps: 8\n")
    assert cli_run(["toy", "--resume", str(out), "--config", str(cfg), "--no-tensorboard"]) == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 8
    cfg.write_text("lr: 0.5\n")
    assert cli_run(["toy", "--resume", str(out), "--config", str(cfg)]) == 2


def test_a_failed_resume_with_a_new_config_moves_the_old_summary_aside(tmp_path):
    """A finished run extended (steps=6 -> 10) that then fails kept the 6-step summary.json
    beside the new config.yaml and the failed status, so the report (and anyone reading the
    summary) showed numbers of another config: the old summary moves to
    summary.before_resume.json when the new config is written."""
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=6", "checkpoint_every=3"]) == 0
    old = (out / "summary.json").read_bytes()
    assert cli_run(["toy", "--resume", str(out), "steps=10", "nan_at_step=8"]) == 1
    assert read_status(out)[0] == "failed" and not (out / "summary.json").exists()
    assert (out / "summary.before_resume.json").read_bytes() == old


def test_resume_with_overrides_says_what_they_change(tmp_path, capsys):
    """``--resume DIR key=value`` names each key it changes in the saved config (before, the
    run continued with the new value without a word)."""
    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=4", "--no-tensorboard"]) == 0
    (out / "status").write_text("failed\nkilled\n")
    capsys.readouterr()
    # (steps=6: it runs two more steps; under a new config that runs none it is refused)
    args = ["lr=0.05", "steps=6", "hidden=16", "--no-tensorboard"]
    assert cli_run(["toy", "--resume", str(out), *args]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "changed from its config.yaml: lr 0.02 -> 0.05, steps 4 -> 6" in first
    assert "hidden" not in first  # the saved value: no change


def test_a_run_killed_after_its_last_checkpoint_resumes_to_the_same_summary(tmp_path):
    """Killed after its final checkpoint but before summary.json (no step left to run), the
    resumed toy run reports the last step's loss from the checkpoint (it reported nan)."""
    from drlab.framework.lab.rundir import write_status

    out = tmp_path / "r"
    assert cli_run(["toy", "--out", str(out), "steps=6", "checkpoint_every=3"]) == 0
    want = json.loads((out / "summary.json").read_text())
    (out / "summary.json").unlink()
    write_status(out, "running")  # as a SIGKILL right after the last checkpoint leaves it
    assert cli_run(["toy", "--resume", str(out), "--no-tensorboard"]) == 0
    got = json.loads((out / "summary.json").read_text())
    assert got["final_loss"] == want["final_loss"] and got == want


def test_checkpoint_rotation_keeps_the_newest_keep(tmp_path):
    """`save_checkpoint(..., keep=K)` leaves exactly the newest K checkpoints (0: all of them),
    and the newest holds its own step's state."""
    import torch

    from drlab.framework.lab.checkpoints import load_checkpoint, save_checkpoint

    for keep, want in ((2, [3, 4]), (1, [4]), (3, [2, 3, 4]), (0, [0, 1, 2, 3, 4])):
        d = tmp_path / f"keep{keep}"
        d.mkdir()
        for step in range(5):
            save_checkpoint(d, step, {"x": torch.tensor([float(step)])}, keep=keep)
        assert [s for s, _ in list_checkpoints(d)] == want, keep
        newest = load_checkpoint(list_checkpoints(d)[-1][1])
        assert newest["step"] == 4 and float(newest["state"]["x"][0]) == 4.0
