"""`drlab bench NAME --json F` runs end to end at toy sizes and writes its in-run baseline and
ratio (the numbers themselves are measured by the benches, never asserted here)."""

import json
import math

from drlab.framework.cli.main import main


def test_bench_lego_writes_ratio_and_memory(tmp_path):
    out = tmp_path / "lego.json"
    args = ["bench", "lego", "--json", str(out), "--res", "16", "--steps", "1", "--width", "16"]
    assert main(args + ["--memory-steps", "2", "--sections", "2"]) == 0
    b = json.loads(out.read_text())
    assert b["step_s"] > 0 and b["baseline"]["step_s"] > 0
    assert math.isclose(b["ratio"], b["step_s"] / b["baseline"]["step_s"])
    assert set(b["memory"]) >= {"steps", "growth_mb", "rss_mb_at_end"} and b["memory"]["steps"] == 2
    assert b["machine"]["cores"] >= 1 and b["machine"]["variant"] == b["variant"]
    floor = b["renders_only"]  # the step's renders alone, against the same baseline
    assert 0 < floor["step_s"] and math.isclose(
        floor["ratio"], floor["step_s"] / b["baseline"]["step_s"]
    )
    sec = b["sections"]  # every part timed once: none counted inside another
    parts = ("hidden", "dt", "ds", "renders", "embedding", "losses", "backward", "optimizer")
    assert sec["steps"] == 2 and all(sec[p] > 0 for p in parts)
    assert sec["make_terms_other"] > -1e-3 and sum(sec[p] for p in parts) < 1.05 * sec["total"]


def test_bench_render_runs(tmp_path):
    """(Its naive-loop baseline is timed at 128 px only: not at this size.)"""
    out = tmp_path / "render.json"
    args = ["bench", "render", "--json", str(out), "--res", "16", "--steps", "1"]
    assert main(args + ["--no-compile-count"]) == 0
    b = json.loads(out.read_text())
    assert b["cases"] and all(c["step_s"] > 0 for c in b["cases"])
    assert b["machine"]["cores"] >= 1


def test_bench_wrinkles_writes_its_patch_render_baseline_and_ratios(tmp_path):
    """Issue 13: every bench holds its in-run baseline (wrinkles: one skin-patch render), the
    ratios to it and the machine."""
    out = tmp_path / "wrinkles.json"
    args = ["bench", "wrinkles", "--json", str(out), "--res", "16", "--steps", "1", "--no-fits"]
    assert main(args + ["quick=true"]) == 0
    b = json.loads(out.read_text())
    (case,) = b["cases"]
    assert case["render_s"] > 0 and b["baseline"]["step_s"] == case["render_s"]
    for k, r in case["ratios"].items():
        assert math.isclose(r, case[k] / case["render_s"]), k
    assert math.isclose(b["ratio"], case["render_loss_s"] / case["render_s"])
    assert b["machine"]["cores"] >= 1 and b["machine"]["variant"] == b["backend"]
