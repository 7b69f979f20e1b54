"""Run directory contents, metrics, images (EXR + sRGB PNG), meshes, TensorBoard, NaN guard."""

import json

import numpy as np
import pytest
import torch

from drlab.framework.lab.checkpoints import list_checkpoints, load_latest_checkpoint
from drlab.framework.lab.experiment import NonFiniteError, RunContext
from drlab.framework.lab.metrics import read_metrics
from drlab.framework.lab.rundir import read_status
from drlab.framework.lab.runner import cli_run


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy") / "run"
    rc = cli_run(["toy", "--out", str(out), "steps=25", "checkpoint_every=10"])
    assert rc == 0
    return out


def test_run_directory_contents(toy_run):
    out = toy_run
    for f in ("config.yaml", "env.json", "metrics.jsonl", "summary.json", "status", "run.json"):
        assert (out / f).is_file(), f
    assert read_status(out) == ("done", None)
    env = json.loads((out / "env.json").read_text())
    assert {"python", "host", "versions", "variant", "git"} <= set(env)
    assert env["versions"]["torch"]
    assert "revision" in env["git"]
    import yaml

    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["steps"] == 25 and cfg["seed"] == 0 and cfg["quick"] is False
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 25 and np.isfinite(summary["mse"])
    # checkpoints: the newest two, named by step, no temp files left behind
    assert [s for s, _ in list_checkpoints(out)] == [19, 24]
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.tmp*"))


def test_metrics_one_record_per_step(toy_run):
    recs = [json.loads(l) for l in (toy_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(25))
    assert all(np.isfinite(r["loss/total"]) for r in recs)
    assert recs[-1]["loss/total"] < recs[0]["loss/total"]


def test_images_exr_and_srgb_png(toy_run):
    import OpenEXR
    from PIL import Image

    for name in ("before/field", "after/field", "target/field"):
        exr = toy_run / "images" / f"{name}.exr"
        png = toy_run / "images" / f"{name}.png"
        assert exr.is_file() and png.is_file()
        f = OpenEXR.File(str(exr))
        ch = f.channels()
        lin = ch["RGB"].pixels if "RGB" in ch else np.stack([ch[c].pixels for c in "RGB"], -1)
        assert lin.dtype == np.float32 and lin.shape == (24, 24, 3)
        srgb = np.asarray(Image.open(png).convert("RGB")).astype(np.float64) / 255
        # independent sRGB transfer function (IEC 61966-2-1)
        l = np.clip(lin.astype(np.float64), 0, 1)
        ref = np.where(l <= 0.0031308, 12.92 * l, 1.055 * l ** (1 / 2.4) - 0.055)
        # rounded to the nearest 8-bit level (a truncation is up to a whole level dark)
        assert np.abs(srgb - ref).max() <= 0.5 / 255 + 1e-6
        assert abs((srgb - ref).mean()) < 0.1 / 255


def test_mesh_written(toy_run):
    import trimesh

    m = trimesh.load(toy_run / "meshes" / "after" / "surface.ply", process=False)
    assert len(m.vertices) == 24 * 24 and len(m.faces) == 2 * 23 * 23


def test_tensorboard_events(toy_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(toy_run / "tb"))
    ea.Reload()
    ev = ea.Scalars("loss/total")
    assert [e.step for e in ev] == list(range(25))
    recs = [json.loads(l) for l in (toy_run / "metrics.jsonl").read_text().splitlines()]
    assert np.allclose([e.value for e in ev], [r["loss/total"] for r in recs], rtol=1e-6)


def test_nan_guard_marks_failed_and_keeps_checkpoint(tmp_path, capsys):
    out = tmp_path / "nan"
    rc = cli_run(
        [
            "toy",
            "--out",
            str(out),
            "steps=30",
            "nan_at_step=15",
            "checkpoint_every=5",
            "--no-tensorboard",
        ]
    )
    assert rc == 1
    state, err = read_status(out)
    assert state == "failed"
    assert "step 15" in err and "'total'" in err and "NonFiniteError" in err
    assert "step 15" in capsys.readouterr().err
    # the last good checkpoint (step 14) is kept and loadable; nothing after it
    steps = [s for s, _ in list_checkpoints(out)]
    assert steps[-1] == 14
    ck = load_latest_checkpoint(out)
    assert all(torch.isfinite(v).all() for v in ck["state"]["model"].values())
    assert not (out / "summary.json").exists()


def test_check_finite_grads_and_floats(tmp_path):
    run = RunContext(tmp_path / "r", cfg=None, experiment_name="x", tensorboard=False)
    lin = torch.nn.Linear(2, 2)
    lin(torch.ones(1, 2)).sum().backward()
    run.check_finite_grads(3, lin)  # finite: no error
    run.check_finite(3, {"a": 1.0, "b": torch.tensor([1.0, 2.0])})
    lin.bias.grad[0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"gradient of 'bias' at step 7"):
        run.check_finite_grads(7, lin)
    with pytest.raises(NonFiniteError, match=r"'vert' at step 2"):
        run.check_finite(2, {"ok": 0.0, "vert": float("nan")})
    # Inf stops a run as NaN does (an overflowing term), in tensors, floats and lists, and the
    # message gives the bad value itself
    for bad in (float("inf"), -float("inf"), float("nan")):
        for term in (torch.tensor([1.0, bad]), [2.0, bad], bad):
            with pytest.raises(NonFiniteError, match=rf"'t' at step 4 \({bad}\)"):
                run.check_finite(4, {"fine": torch.tensor(1.0), "t": term})
    run.close()


def test_plain_progress_lines_when_not_a_tty(tmp_path, capsys):
    run = RunContext(
        tmp_path / "p", cfg=None, experiment_name="x", tensorboard=False, progress=False
    )
    for s in run.steps(0, 50, desc="fit"):
        run.log_scalars(s, {"loss": 1.0 / (s + 1)})
    run.close()
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("[x] fit")]
    assert 5 <= len(lines) <= 12 and lines[-1].startswith("[x] fit 50/50") and "loss=" in lines[-1]


def test_progress_lines_show_the_latest_steps_terms_not_stale_ones(tmp_path, capsys):
    """A term logged only in a first stage leaves the progress line when it stops (it showed
    a frozen `loss/soft_iou` for the whole of neo3df's second stage, in place of the term that
    was being optimised)."""
    run = RunContext(
        tmp_path / "p", cfg=None, experiment_name="x", tensorboard=False, progress=False
    )
    for s in run.steps(0, 20, desc="fit"):
        run.log_scalars(s, {"stage1": 0.5} if s < 10 else {"stage2": 0.25})
        run.log_scalars(s, {"lr": 0.1})  # a second record of the same step keeps the first's
    run.close()
    last = [l for l in capsys.readouterr().out.splitlines() if l.startswith("[x] fit")][-1]
    assert "stage2=" in last and "lr=" in last and "stage1" not in last, last


def test_same_step_merged_into_one_record(tmp_path):
    run = RunContext(tmp_path / "m", cfg=None, experiment_name="x", tensorboard=False)
    run.log_scalars(0, {"a": 1})
    run.log_scalars(0, {"b": 2})
    run.log_scalars(1, {"a": 3})
    run.close()
    recs = read_metrics(tmp_path / "m")
    assert [(r["step"], r.get("a"), r.get("b")) for r in recs] == [(0, 1, 2), (1, 3, None)]


def test_tensorboard_restart_from_step_0_drops_the_old_events(tmp_path):
    """A run killed before its first checkpoint restarts at step 0 on --resume; metrics.jsonl
    drops the old records, and TensorBoard readers must drop the old events too (before:
    every redone step was in the event files twice, 50 scalars for 30 steps)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from drlab.framework.lab.metrics import TensorBoardLog

    first = TensorBoardLog(tmp_path / "tb")  # the killed attempt: steps 0..4
    for step in range(5):
        first.scalars(step, {"loss": 10.0 + step})
    first.close()
    again = TensorBoardLog(tmp_path / "tb")  # the restart: steps 0..2
    for step in range(3):
        again.scalars(step, {"loss": float(step)})
    again.close()
    ea = EventAccumulator(str(tmp_path / "tb"))
    ea.Reload()
    assert [(e.step, e.value) for e in ea.Scalars("loss")] == [(0, 0.0), (1, 1.0), (2, 2.0)]


def test_a_new_event_file_sorts_after_the_old_ones(tmp_path):
    """Event files are ordered by name (seconds, host, pid, a per-process counter): two opened
    in one second sorted by the counter, "10" before "9", so a restart in one process (many
    runs before it) purged the wrong file and the test above failed in a long session. The new
    file waits for the next second; a file from a clock ahead makes it wait at most 1.5 s."""
    import time

    from drlab.framework.lab.metrics import _wait_past_the_newest_second

    now = int(time.time())
    f = tmp_path / f"events.out.tfevents.{now}.host.1.9"
    f.write_bytes(b"")
    _wait_past_the_newest_second([f])
    assert int(time.time()) > now
    ahead = tmp_path / f"events.out.tfevents.{now + 3600}.host.1.9"
    t0 = time.time()
    _wait_past_the_newest_second([ahead])
    assert time.time() - t0 < 2.0


def test_a_render_free_run_has_torch_deterministic(tmp_path):
    """A run that never renders (toy) runs torch's deterministic algorithms too, as the README
    says (only `render.backend.init` turned them on: env.json said false); in a fresh process,
    where no other test turned them on."""
    from drlab.framework.testing import run_drlab

    out = tmp_path / "r"
    r = run_drlab(["run", "toy", "steps=1", "--out", out], env={"DRLAB_TENSORBOARD": "0"})
    assert r.returncode == 0, r.stderr
    env = json.loads((out / "env.json").read_text())
    assert env["torch_deterministic"] is True and env["numerics"]["torch_threads"] == 2, env
