"""`drlab run neo3df quick=true`: the smoke run end to end (schema, files, the fit helps)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DRLAB = ROOT / ".venv" / "bin" / "drlab"
SEGMENTS = ("skin", "eyebrows", "eyes", "nose", "upper_lip", "lower_lip")


def _drlab(*args, timeout=300):
    cmd = [str(DRLAB)] if DRLAB.exists() else [sys.executable, "-m", "drlab"]
    return subprocess.run(
        cmd + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("neo3df") / "run"
    r = _drlab("run", "neo3df", "quick=true", "--no-tensorboard", "--out", str(out))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def test_summary_schema_and_improvement(quick_run):
    s = json.loads((quick_run / "summary.json").read_text())
    for key in (
        "cases",
        "iou_before",
        "iou_after",
        "miou_before",
        "miou_after",
        "offset_error_before",
        "offset_error_after",
    ):
        assert key in s, key
    assert s["cases"] == 2
    for key in ("iou_before", "iou_after"):
        assert set(s[key]) == set(SEGMENTS)
        assert all(0.0 <= v <= 1.0 for v in s[key].values())
    # means over cases, consistent with the per-case numbers
    per = s["per_case"]
    assert len(per) == 2
    assert math.isclose(s["miou_after"], sum(c["miou_after"] for c in per) / 2, rel_tol=1e-6)
    assert abs(s["miou_before"] - sum(s["iou_before"].values()) / 6) < 1e-6
    # even the 8-step smoke run moves the parts toward the target
    assert s["miou_after"] > s["miou_before"] + 0.05
    assert s["offset_error_y_after"] < s["offset_error_y_before"]
    assert s["offset_error_before"] > 0


def test_per_case_files(quick_run):
    from drlab.scenes.face_segments import load_target

    for c in range(2):
        d = quick_run / "images" / f"case{c:02d}"
        umis = sorted(p.name for p in d.glob("*umi*.png"))
        assert umis == ["umi_after.png", "umi_before.png"]
        for name in (
            "render_before.png",
            "render_after.png",
            "render_gt.png",
            "render_target.png",
            "after_segments.exr",
            "result.json",
        ):
            assert (d / name).is_file(), name
        # the target is written in the external-target format and loads back
        t = load_target(d / "target_labels.png", d / "camera.json", label_names=SEGMENTS)
        assert t.masks.shape == (6, t.camera.height, t.camera.width)
        assert float(t.masks.sum()) > 0
    recs = [
        json.loads(line)
        for line in (quick_run / "metrics.jsonl").read_text().splitlines()
        if line.strip()
    ]
    assert len(recs) == 16
    assert all("loss/soft_iou" in r and math.isfinite(r["loss/soft_iou"]) for r in recs)
    assert sum("eval/miou_after" in r for r in recs) == 2
    assert (
        json.loads((quick_run / "images" / "case00" / "result.json").read_text())["kind"] == "clean"
    )


def test_bad_external_target_is_a_one_line_input_error(tmp_path):
    r = _drlab(
        "run",
        "neo3df",
        "quick=true",
        "--no-tensorboard",
        "target_png=/nonexistent/labels.png",
        "target_camera=/nonexistent/camera.json",
        "--out",
        str(tmp_path / "bad"),
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "camera JSON not found" in r.stdout + r.stderr
