"""`drlab run lego`: smoke runs (one style, and a two-style zoo) through the CLI with their
summary shapes; config validation; --help; deterministic D_T fine-tuning."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("lego", "displacement_transfer", "modulation", "source")
METRICS = {"style_error", "expression_error", "flipped_faces", "self_intersections", "penetrations"}
LOSSES = {f"loss/lego_{k}" for k in ("vert", "geo", "in", "across", "style")} | {"loss/total"}


def _run(tmp_path, *args):
    env = dict(os.environ, DRLAB_CACHE_DIR=str(tmp_path / "cache"), DRLAB_TENSORBOARD="0")
    drlab = ROOT / ".venv" / "bin" / "drlab"
    cmd = [str(drlab)] if drlab.exists() else [sys.executable, "-m", "drlab"]
    return subprocess.run(
        cmd + ["run", "lego", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def _check_style_summary(s):
    assert set(s) == {"exemplar", "heldout"}
    assert set(s["exemplar"]) == {"vertex_error"}
    assert set(s["heldout"]) == {"cases", *METHODS}
    for m in METHODS:
        assert set(s["heldout"][m]) == METRICS, m
        assert all(v == v and v >= 0 for v in s["heldout"][m].values()), m


def test_lego_quick_run_one_style(tmp_path):
    """A quick run of 2 steps, resumed to 3 (a changed config: step 2 runs from the step-1
    checkpoint): the summary's shape, and the first step's gradient norms are step 0's, not
    the resumed step's (they were)."""
    out = tmp_path / "run"
    args = ["--style", "no_nose", "quick=true", "log_grads_every=1", "checkpoint_every=1"]
    r = _run(tmp_path, *args, "steps=2", "--out", str(out))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    r = _run(tmp_path, "--resume", str(out), "steps=3")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    recs = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    assert [q["step"] for q in recs] == [0, 1, 2]
    first = json.loads((out / "extra_metrics.json").read_text())["first_step_grad_norms"]
    assert first and all(first[k] == recs[0][f"grad/{k}"] for k in first), (first, recs[0])
    s = json.loads((out / "summary.json").read_text())
    _check_style_summary(s)
    assert s["heldout"]["cases"] == 2 * (1 + 3)
    # the unstylised source has the style signal as its error; transfer is exact on no style
    recs = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    keys = set().union(*[set(rr.get("values", rr)) for rr in recs])
    assert LOSSES <= keys, keys
    extra = json.loads((out / "extra_metrics.json").read_text())
    assert {"ds", "lego_network", "source_network", "ground_truth"} <= set(extra)
    assert extra["ds"]["steps"] == 3  # the quick D_S: a fixed number of steps
    assert (out / "dt.pt").exists()
    assert list((out / "images" / "renders").glob("*.png"))
    assert (out / "images" / "applications" / "retarget.gif").exists()


def test_lego_quick_zoo(tmp_path):
    out = tmp_path / "zoo"
    r = _run(
        tmp_path,
        "--style",
        "zoo",
        "quick=true",
        "zoo_styles=[no_nose,caricature]",
        "--out",
        str(out),
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"styles", "mean"}
    assert set(s["styles"]) == {"no_nose", "caricature"}
    for v in s["styles"].values():
        _check_style_summary(v)
    assert set(s["mean"]) == set(METHODS)
    for m in METHODS:
        want = sum(s["styles"][n]["heldout"][m]["style_error"] for n in s["styles"]) / 2
        assert abs(s["mean"][m]["style_error"] - want) < 1e-12
    assert "style 2/2: caricature" in r.stdout  # progress
    assert "| no_nose |" in (out / "zoo_table.md").read_text()
    assert (out / "dt" / "no_nose.pt").exists() and (out / "dt" / "caricature.pt").exists()


@pytest.mark.parametrize(
    "override, msg",
    [
        ("style=bad", "style=bad: unknown style"),
        ("style_variant=bad", "style_variant=bad: must be ours or direct"),
        ("lr=0", "lr=0.0: must be > 0"),
        ("steps=0", "steps=0: must be > 0"),
        ("losses.lego_vert=-1", "losses.lego_vert=-1.0: weights must be finite and >= 0"),
        ("losses.nope=1", "unknown loss 'nope'"),
        ("res_full=-4", "res_full=-4: must be > 0"),
        ("exemplar_frame=world", "exemplar_frame=world: must be ds or mesh"),
        ("support_mask=-1", "support_mask=-1.0: must be finite and >= 0"),
        ("finetune=hyper", "support_mask=0.05: confines the output head only"),
        ("shared_space=coeffs", "shared_space=coeffs: must be rbf or vertex"),
        ("shared_lr_scale=0", "shared_lr_scale=0.0: must be > 0"),
        ("finetune=output_weights", "shared_space=vertex: vertex trains the shared bias"),
        ("rbf_centres=0", "shared_space=vertex: vertex needs RBF centres"),
    ],
)
def test_bad_config_is_refused_before_anything_is_written(tmp_path, override, msg):
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.lab.runner import prepare

    out = tmp_path / "never"
    with pytest.raises(DrlabInputError) as e:
        prepare("lego", [override], out)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert not out.exists()


def test_code_anchor_with_the_whole_hypernetwork_is_refused(tmp_path):
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.lab.runner import prepare

    with pytest.raises(DrlabInputError, match="code_anchor=True: needs finetune output_head"):
        prepare("lego", ["finetune=hyper", "code_anchor=true"], tmp_path / "never")
    assert not (tmp_path / "never").exists()


def test_exemplar_projection_without_the_vertex_shared_part_is_refused(tmp_path):
    from drlab.framework.errors import DrlabInputError
    from drlab.framework.lab.runner import prepare

    with pytest.raises(DrlabInputError, match="exemplar_projection=True: projects onto the vertex"):
        prepare("lego", ["shared_space=rbf", "exemplar_projection=true"], tmp_path / "never")
    assert not (tmp_path / "never").exists()


def test_training_pair_keeps_the_style_and_drops_the_reconstruction_error():
    """exemplar_frame=ds: the pair D_T is fitted to is D_S's reconstruction of M_I and that plus
    the style's own displacement; mesh: the pair as given."""
    from drlab.runs.lego.experiment import training_pair

    g = torch.Generator().manual_seed(0)
    MI, d, rec = (torch.randn(30, 3, generator=g) for _ in range(3))
    MT = MI + d
    mi, mt = training_pair(MI, MT, rec, "ds")
    assert torch.equal(mi, rec) and torch.allclose(mt - mi, d, atol=1e-6)
    mi, mt = training_pair(MI, MT, rec, "mesh")
    assert mi is MI and mt is MT


def test_a_user_pair_run_names_its_outputs_user():
    """A user pair's outputs (dt.pt's log name, the interpolation strip) say "user", not the
    `style` key's default (the strip was "interpolation_caricature_to_no_nose")."""
    from drlab.runs.lego.experiment import LegoConfig, style_name

    assert style_name(LegoConfig(identity_mesh="a.obj", stylized_mesh="b.obj")) == "user"
    assert style_name(LegoConfig(style="flat_lips")) == "flat_lips"


def test_help_lists_documented_keys(capsys):
    from drlab.framework.lab.runner import cli_run

    assert cli_run(["lego", "--help"]) == 0
    text = capsys.readouterr().out
    for key, doc in [
        ("losses", "Eq. 9"),
        ("steps", "D_T Adam steps"),
        ("pretrain_steps", "fixed"),
        ("scene", "Registered scene"),
        ("heldout_identities", "random"),
    ]:
        line = next(x for x in text.splitlines() if x.strip().startswith(key + " "))
        assert doc in line, line
    assert "pretrain_seconds" not in text


@pytest.mark.parametrize("space", ["rbf", "vertex"])
def test_dt_fine_tuning_is_deterministic(tmp_path, space):
    """Two fine-tunings from one config give bitwise identical D_T (seeded code stream, fixed
    steps); the render-free terms keep this test fast. shared_space=vertex returns a plain
    HyperSiren too (the vertex-space bias baked into the head)."""
    from drlab.framework.lab.experiment import RunContext
    from drlab.runs.lego.deformation import parameter_digest
    from drlab.runs.lego.experiment import LegoConfig, _Ctx, _quick, finetune

    cfg = _quick(LegoConfig(quick=True, render_every=0, steps=3, shared_space=space))
    cfg.losses = {"lego_vert": 80.0, "lego_style": 4e-3}
    os.environ["DRLAB_CACHE_DIR"] = str(tmp_path / "cache")
    digests = []
    for i in range(2):
        run = RunContext(tmp_path / f"r{i}", cfg, "lego", tensorboard=False, progress=False)
        ctx = _Ctx(cfg, run, lambda s: None, with_scene=False)
        beta = torch.randn(ctx.fm.n_shape, generator=torch.Generator().manual_seed(5))
        MI = ctx.fm.vertices(beta)
        z = (beta, torch.zeros(ctx.fm.n_expr))
        dt, info = finetune(ctx, MI, MI + 0.01, z, 0, cfg.steps)
        digests.append(parameter_digest(dt))
        run.close()
        assert info["hyper_relative_change"] > 0
        assert dt.vertex_bias is None
    assert digests[0] == digests[1]
