"""`drlab run wrinkles quick=true`: the summary schema of the issue and the artefacts."""

import json

from drlab.framework.lab.runner import cli_run


def test_quick_wrinkles_run(tmp_path):
    out = tmp_path / "wr"
    assert cli_run(["wrinkles", "quick=true", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s) >= {"light", "photometric_stereo", "fits"}
    assert 0 <= s["light"]["relative_error"] < 0.02
    assert s["photometric_stereo"]["mean_angular_error_deg"] < 3.0
    assert "pso" in s["fits"]
    methods = list(s["fits"])
    assert len(methods) >= 2
    for m in methods:
        assert set(s["fits"][m]) >= {
            "texture_loss",
            "shading_mse",
            "param_error",
            "evaluations",
            "seconds",
        }
        assert s["fits"][m]["evaluations"] <= s["fits"]["pso"]["evaluations"]
    assert (out / "metrics.jsonl").stat().st_size > 0
    pngs = list((out / "images" / "fits").glob("*.png"))
    assert pngs, "side-by-side fit renders missing"
