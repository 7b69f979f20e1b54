"""Extension API: a loss (and an experiment) from outside the package, used through `drlab run`."""

import json
import os
import textwrap
from functools import partial
from pathlib import Path

from drlab.framework.lab.metrics import read_metrics
from drlab.framework.testing import run_drlab

ROOT = Path(__file__).resolve().parent.parent

PLUGIN = '''
import torch
from drlab.framework.lab.registry import register_loss

@register_loss("my_cubic")
def my_cubic(pred, target):
    """Mean |pred - target|^3 over (B, C) -> scalar."""
    return (pred - target).abs().pow(3).mean()
'''


_drlab = partial(run_drlab, cwd=ROOT)


def _check_loss_used(out: Path, name: str, weight: float, n_steps: int = 8) -> float:
    """The plugin's term is logged and is part of the total; returns its step-0 value divided
    by `weight`. Step 0 sees the same model and batch whatever the weights (same seed), so two
    runs that differ only in `weight` must return the same number: an experiment that ignores
    its loss weights cannot pass `_same_unweighted`."""
    summary = json.loads((out / "summary.json").read_text())
    assert name in summary["losses"]
    recs = read_metrics(out)
    assert len(recs) == n_steps
    for r in recs:
        assert r[f"loss/{name}"] > 0
        parts = sum(v for k, v in r.items() if k.startswith("loss/") and k != "loss/total")
        assert abs(r["loss/total"] - parts) < 0.02 * parts  # total = weighted sum (x jitter)
    return recs[0][f"loss/{name}"] / weight


def _same_unweighted(a: float, b: float) -> None:
    assert abs(a - b) <= 1e-5 * abs(a), f"term / weight differs: {a} vs {b} (weights ignored?)"


def test_plugin_file_loss_via_cli_and_env(tmp_path):
    plug = tmp_path / "elsewhere" / "my_losses.py"
    plug.parent.mkdir()
    plug.write_text(PLUGIN)
    cfg = tmp_path / "my.yaml"
    cfg.write_text("losses: {toy_mse: 1.0, my_cubic: 0.5}\nsteps: 8\n")
    out = tmp_path / "a"
    r = _drlab(
        [
            "run",
            "toy",
            "--plugin",
            str(plug),
            "--config",
            str(cfg),
            "--out",
            str(out),
            "--no-tensorboard",
        ],
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    unit_a = _check_loss_used(out, "my_cubic", 0.5)
    # the same through DRLAB_PLUGINS and a dotted override
    out = tmp_path / "b"
    r = _drlab(
        ["run", "toy", "losses.my_cubic=2", "steps=8", "--out", str(out), "--no-tensorboard"],
        env={"DRLAB_PLUGINS": str(plug)},
    )
    assert r.returncode == 0, r.stderr
    _same_unweighted(unit_a, _check_loss_used(out, "my_cubic", 2.0))
    # without the plugin the name is unknown: one line, exit 2, nothing written
    out = tmp_path / "c"
    r = _drlab(["run", "toy", "losses.my_cubic=2", "--out", str(out)])
    assert r.returncode == 2 and "my_cubic" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_entry_points_of_an_installed_dist(tmp_path):
    """A tiny distribution (dist-info with entry_points.txt) on sys.path, as pip installs it."""
    site = tmp_path / "site"
    pkg = site / "drlab_ext_demo"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(
        textwrap.dedent('''
        def ext_huber(pred, target):
            """Huber loss (delta 0.1) over (B, C) -> scalar."""
            import torch
            return torch.nn.functional.huber_loss(pred, target, delta=0.1)
    ''')
    )
    (pkg / "exp.py").write_text(
        textwrap.dedent("""
        from dataclasses import dataclass
        from drlab.framework.lab.experiment import experiment

        @dataclass
        class ExtCfg:
            seed: int = 0
            quick: bool = False
            n: int = 5

        @experiment("ext_count", config=ExtCfg, flags={"--n": "n"})
        def ext_count(cfg, run):
            for step in run.steps(run.start_step, cfg.n, desc="count"):
                run.log_scalars(step, {"value": step * 2})
            return {"total": sum(2 * s for s in range(cfg.n))}
    """)
    )
    di = site / "drlab_ext_demo-0.1.dist-info"
    di.mkdir()
    (di / "METADATA").write_text("Metadata-Version: 2.1\nName: drlab-ext-demo\nVersion: 0.1\n")
    (di / "entry_points.txt").write_text(
        "[drlab.losses]\next_huber = drlab_ext_demo:ext_huber\n\n"
        "[drlab.experiments]\next_count = drlab_ext_demo.exp\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    out = tmp_path / "l"
    r = _drlab(
        ["run", "toy", "losses.ext_huber=1", "steps=8", "--out", str(out), "--no-tensorboard"],
        env=env,
    )
    assert r.returncode == 0, r.stderr
    unit = _check_loss_used(out, "ext_huber", 1.0)
    out = tmp_path / "l3"
    r = _drlab(
        ["run", "toy", "losses.ext_huber=3", "steps=1", "--out", str(out), "--no-tensorboard"],
        env=env,
    )
    assert r.returncode == 0, r.stderr
    _same_unweighted(unit, _check_loss_used(out, "ext_huber", 3.0, n_steps=1))
    out = tmp_path / "e"
    r = _drlab(["run", "ext_count", "--n", "4", "--out", str(out), "--no-tensorboard"], env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text()) == {"total": 12}
    assert [x["step"] for x in read_metrics(out)] == [0, 1, 2, 3]


def test_registry_api_in_process(tmp_path):
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.lab import registry

    @registry.register_loss("unit_test_loss")
    def f(a, b):
        return 0

    assert registry.get_loss("unit_test_loss") is f
    import runs.toy  # noqa: F401  (registers toy_mse, toy_l1)

    assert {"toy_mse", "toy_l1", "unit_test_loss"} <= set(registry.list_losses())
    assert registry.resolve_losses({"unit_test_loss": 2, "toy_mse": 0}) == {
        "unit_test_loss": (f, 2.0)
    }
    try:
        registry.get_loss("no_such_loss")
    except DrlabInputError as exc:
        assert "toy_mse" in str(exc)
    else:
        raise AssertionError("unknown loss accepted")

    @registry.register_scene("unit_scene")
    def s():
        return "scene"

    assert registry.get_scene("unit_scene")() == "scene"


def test_resolve_losses_checks_every_name_even_at_weight_zero():
    """`resolve_losses` drops zero weights but still refuses an unknown name (a misspelt loss
    switched off now, to be swept on later, fails at once, not at its first non-zero point)."""
    import pytest

    from drlab.framework.lab.registry import RegistryError, resolve_losses

    out = resolve_losses({"toy_mse": 1.0, "vertex_mse": 0.0})
    assert list(out) == ["toy_mse"] and out["toy_mse"][1] == 1.0
    for weights in ({"no_such_loss": 0.0}, {"toy_mse": 1.0, "no_such_loss": 2.0}):
        with pytest.raises(RegistryError, match="no_such_loss"):
            resolve_losses(weights)
