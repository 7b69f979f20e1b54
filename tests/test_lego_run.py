"""Smoke run of `drlab run lego quick=true` through the CLI: summary schema and logged keys."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("lego", "displacement_transfer", "source")
METRICS = {"style_error", "expression_error", "flipped_faces", "self_intersections"}
LOSSES = {"loss/vert", "loss/geo", "loss/in", "loss/across", "loss/style", "loss/total"}


def test_lego_quick_run(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, DRLAB_CACHE_DIR=str(tmp_path / "cache"), DRLAB_TENSORBOARD="0")
    drlab = ROOT / ".venv" / "bin" / "drlab"
    cmd = [str(drlab)] if drlab.exists() else [sys.executable, "-m", "drlab"]
    r = subprocess.run(
        cmd + ["run", "lego", "quick=true", "--out", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert set(s) == {"exemplar", "heldout"}
    assert set(s["exemplar"]) == {"vertex_error"}
    assert set(s["heldout"]) == {"cases", *METHODS}
    assert s["heldout"]["cases"] >= 30
    for m in METHODS:
        assert set(s["heldout"][m]) == METRICS, m
        assert all(v == v and v >= 0 for v in s["heldout"][m].values()), m
    # source is unstylised: its expression displacement is the face model's, up to D_S's error
    recs = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert recs and all(LOSSES <= set(r) or LOSSES <= set(r.get("values", r)) for r in recs)
    assert (out / "dt.pt").exists()
    assert list((out / "images" / "renders").glob("*.png"))
    assert (out / "images" / "applications" / "retarget.gif").exists()
    assert list((out / "images" / "applications").glob("interpolation_*.png"))
