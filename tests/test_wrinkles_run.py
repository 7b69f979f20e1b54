"""`drlab run wrinkles quick=true`: the summary schema of the issue (the three target families, the
seed's four methods, evaluations within the budget, build seconds apart, photometric stereo in
both modes), config validation (one line naming KEY=VALUE) and documented config fields."""

import json
from pathlib import Path

import pytest

from drlab.framework.cli.main import main
from drlab.framework.lab.runner import cli_run


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "wrinkles-cache"


def test_quick_wrinkles_run(tmp_path, cache, monkeypatch):
    monkeypatch.setenv("DRLAB_CACHE_DIR", str(cache))
    out = tmp_path / "wr"
    assert cli_run(["wrinkles", "quick=true", "--out", str(out), "--no-tensorboard"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) >= {"light", "build", "photometric_stereo", "fits", "comparison", "targets"}
    assert 0 <= s["light"]["relative_error"] < 0.02
    assert set(s["photometric_stereo"]) >= {"bump", "geometry"}
    for mode in ("bump", "geometry"):
        ps = s["photometric_stereo"][mode]
        for k in ("threshold_only", "cast_shadow_detection"):
            assert ps[k]["mean_angular_error_deg"] < 6.0
    assert s["photometric_stereo"]["bump"]["cast_shadow_detection"]["mean_angular_error_deg"] < 3.0
    for part in ("database", "regressor", "generator"):
        assert s["build"][part]["seconds"] >= 0 and "cached" in s["build"][part]
    assert "texture_test" in s["build"]["generator"]
    assert "val_param_error_nearest_neighbour" in s["build"]["regressor"]
    assert set(s["fits"]) == {"simulator", "other", "hatch"}
    budget = s["config"]["budget"]
    moved = 0
    for fam, fits in s["fits"].items():
        assert set(fits) >= {"pso", "regressor", "generator_fit", "regressor_generator_fit"}
        for m, r in fits.items():
            assert set(r) >= {
                "texture_loss",
                "texture_loss_heldout",
                "shading_mse",
                "param_error",
                "evaluations",
                "seconds",
            }
            assert 0 < r["evaluations"] <= budget
            assert 0 < r["texture_loss_heldout"] < float("inf")
            moved += r["texture_loss_heldout"] != r["texture_loss"]
        assert (fits["pso"]["param_error"] is None) == (fam != "simulator")
        # the bounds beside the methods: a constant guess everywhere, the truth where it exists
        refs = s["references"][fam]
        assert set(refs) == (
            {"constant_guess", "true_params"} if fam == "simulator" else {"constant_guess"}
        )
    # re-scored on other realisations: not the fits' own (in-sample) numbers again
    assert moved == sum(len(f) for f in s["fits"].values())
    assert s["references"]["simulator"]["true_params"]["param_error"] == 0.0
    assert set(s["comparison"]["simulator"]) >= {
        "beats_pso_texture_loss",
        "beats_pso_texture_loss_heldout",
        "beats_pso_param_error",
    }
    assert (out / "metrics.jsonl").stat().st_size > 0
    pngs = list((out / "images" / "fits").glob("*.png"))
    assert len(pngs) == 3, "side-by-side fit renders missing"
    # the same config gives the same numbers (renders on one Dr.Jit thread: `deterministic`)
    out2 = tmp_path / "wr2"
    assert cli_run(["wrinkles", "quick=true", "--out", str(out2), "--no-tensorboard"]) == 0
    s2 = json.loads((out2 / "summary.json").read_text())
    for fam, fits in s["fits"].items():
        for m, r in fits.items():
            assert s2["fits"][fam][m]["texture_loss"] == r["texture_loss"], (fam, m)
            assert s2["fits"][fam][m]["texture_loss_heldout"] == r["texture_loss_heldout"]
    assert s2["light"]["relative_error"] == s["light"]["relative_error"]
    # stopped after the checkpoint of step 4 (a fit) and resumed: the same records as the run
    # that was not stopped (the light, photometric-stereo and fit stages had logged at steps of
    # their own, 100+ and 1000+, and a resume truncated them away with the steps after step 4)
    import shutil

    from drlab.framework.lab.checkpoints import list_checkpoints

    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    steps = [st for st, _ in list_checkpoints(cut)]
    assert 4 in steps and max(steps) > 4
    for st, path in list_checkpoints(cut):
        if st > 4:
            Path(path).unlink()
    (cut / "summary.json").unlink()
    (cut / "status").write_text("failed\nterminated (SIGTERM)\n")
    assert cli_run(["wrinkles", "--resume", str(cut), "--no-tensorboard"]) == 0

    def records(d):
        rows = [json.loads(ln) for ln in (d / "metrics.jsonl").read_text().splitlines() if ln]
        return [{k: v for k, v in r.items() if k != "time"} for r in rows]

    assert records(cut) == records(out)
    s3 = json.loads((cut / "summary.json").read_text())
    for fam, fits in s["fits"].items():
        for m, r in fits.items():
            assert s3["fits"][fam][m]["texture_loss"] == r["texture_loss"], (fam, m)


@pytest.mark.parametrize(
    "override,words",
    [
        ("methods=[pso,magic]", "methods=['pso', 'magic']: unknown"),
        ("methods=[regressor]", "must include pso"),
        ("budget=3", "budget=3: must be >= popsize"),
        ("families=[simulator,real]", "families="),
        ("losses={texture: 1.0, nope: 2.0}", "losses.nope=2.0"),
        ("size=100", "size=100: must be a multiple of 32"),
        ("build.regressor.crop=48", "build.regressor.crop=48"),
        ("build.database.size=64", "build.database.size=64: must equal size"),
        ("target_mode=wood", "target_mode=wood"),
        ("ps_modes=[]", "ps_modes=[]: choose one or more"),
        ("ps_modes=[bump,clay]", "ps_modes=['bump', 'clay']: choose one or more"),
        ("adam_betas=[0.5,1.0]", "adam_betas=[0.5, 1.0]: need two values in [0, 1)"),
    ],
)
def test_bad_config_values_are_one_line_errors(override, words, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["run", "wrinkles", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not out.exists()


def test_every_config_field_is_documented(capsys):
    import dataclasses

    from drlab.framework.lab.config import field_docs
    from drlab.runs.wrinkles.experiment import WrinklesConfig

    docs = field_docs(WrinklesConfig)
    keys = [f.name for f in dataclasses.fields(WrinklesConfig)]
    import typing

    from drlab.runs.wrinkles.build import BuildConfig

    for sub, cls in typing.get_type_hints(BuildConfig).items():
        keys += [f"build.{sub}"] + [f"build.{sub}.{f.name}" for f in dataclasses.fields(cls)]
    missing = [k for k in keys if k != "build" and not docs.get(k)]
    assert not missing, f"undocumented config fields: {missing}"
    assert main(["run", "wrinkles", "--help"]) == 0
    text = capsys.readouterr().out
    assert "build.generator.steps" in text and "regressor prior" in text


def test_summary_of_records_without_heldout_scores():
    """A run started before the held-out scores existed (its fit records lack
    ``texture_loss_heldout``) and resumed now is summarised with the in-sample numbers and
    None for the held-out ones, instead of failing at the end."""
    from drlab.runs.wrinkles.experiment import WrinklesConfig, _summarise

    def rec(loss, held):
        r = {"texture_loss": loss, "shading_mse": 0.1, "evaluations": 100, "seconds": 1.0}
        r["param_error"] = 0.2
        if held is not None:
            r["texture_loss_heldout"] = held
        return r

    cfg = WrinklesConfig(families=["simulator"], reference_budgets=[])
    old = [
        {"family": "simulator", "index": i, "pso": rec(0.2, None)}
        | {"regressor_generator_fit": rec(0.1, None)}
        for i in range(2)
    ]
    fits, comparison, _ = _summarise(cfg, old)
    ours = fits["simulator"]["regressor_generator_fit"]
    assert ours["texture_loss"] == pytest.approx(0.1) and ours["texture_loss_heldout"] is None
    assert ours["targets_beating_pso"] == 2 and ours["targets_beating_pso_heldout"] is None
    c = comparison["simulator"]
    assert c["beats_pso_texture_loss"] is True and c["beats_pso_texture_loss_heldout"] is None
    new = [
        {"family": "simulator", "index": i, "pso": rec(0.2, 0.3 - 0.2 * i)}
        | {"regressor_generator_fit": rec(0.1, 0.25)}
        for i in range(2)
    ]
    fits, comparison, _ = _summarise(cfg, new)
    ours = fits["simulator"]["regressor_generator_fit"]
    assert ours["texture_loss_heldout"] == pytest.approx(0.25)
    assert ours["targets_beating_pso_heldout"] == 1
    assert comparison["simulator"]["texture_loss_heldout_ours_vs_pso"] == pytest.approx([0.25, 0.2])
    assert comparison["simulator"]["beats_pso_texture_loss_heldout"] is False
