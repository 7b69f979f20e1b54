"""Reports for a run and a sweep, loaded in a real headless Chromium: no broken image."""

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from drlab.framework.lab.report import cli_report, svg_plot
from drlab.framework.lab.runner import cli_run
from drlab.framework.lab.sweep import cli_sweep

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHECK_JS = """<script>window.addEventListener('load', function () {
  var broken = [], n = 0;
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i]; n++;
    if (!im.complete || im.naturalWidth === 0) broken.push(im.getAttribute('src'));
  }
  var d = document.createElement('pre'); d.id = 'drlab-check';
  d.textContent = JSON.stringify({n: n, svg: document.querySelectorAll('svg polyline').length,
                                  broken: broken});
  document.body.appendChild(d);
});</script>"""


def chromium_check(html: Path, tmp_path: Path) -> dict:
    """Load `html` (with a checking script added, next to it) in headless Chromium."""
    if not Path(CHROMIUM).exists():
        pytest.fail("chromium not installed (scripts/setup.sh installs it)")
    probe = html.with_name(f".check-{html.name}")
    probe.write_text(html.read_text().replace("</body>", CHECK_JS + "</body>"))
    ud = tmp_path / f"chromium-profile-{html.parent.name}"
    r = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={ud}",
            "--virtual-time-budget=5000",
            "--dump-dom",
            probe.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    probe.unlink()
    m = re.search(r'<pre id="drlab-check">(.*?)</pre>', r.stdout, re.S)
    assert m, r.stderr[-2000:]
    return json.loads(m.group(1).replace("&quot;", '"'))


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rep")
    spec = tmp / "spec.yaml"
    spec.write_text(
        yaml.safe_dump(
            {
                "experiment": "toy",
                "overrides": {"steps": 12},
                "grid": {"lr": [0.01, 0.05]},
                "metric": {"name": "mse", "mode": "min"},
            }
        )
    )
    assert cli_sweep([str(spec), "--out", str(tmp / "sw"), "--workers", "2"]) == 0
    return tmp / "sw"


def test_run_report_in_chromium(tmp_path, capsys):
    run = tmp_path / "run"
    assert cli_run(["toy", "--out", str(run), "steps=15", "--no-tensorboard"]) == 0
    assert cli_report([str(run)]) == 0
    html = run / "report.html"
    assert str(html) in capsys.readouterr().out
    text = html.read_text()
    assert "final_loss" in text and "loss/total" in text
    # before comes before after; paths are relative and exist
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert srcs.index("images/before/field.png") < srcs.index("images/after/field.png")
    assert all(not s.startswith("/") and (run / s).exists() for s in srcs)
    res = chromium_check(html, tmp_path)
    assert res["n"] >= 3 and res["broken"] == [] and res["svg"] >= 2


def test_sweep_report_in_chromium(sweep_dir, tmp_path):
    assert cli_report([str(sweep_dir)]) == 0
    html = sweep_dir / "report.html"
    text = html.read_text()
    # the table is sorted by the metric and links each trial's own report
    from drlab.framework.lab.sweep import Index

    rows = sorted(Index(sweep_dir / "index.sqlite").trials(), key=lambda r: r["metric"])
    pos = [text.index(r["id"]) for r in rows]
    assert pos == sorted(pos)
    assert f"trials/{rows[0]['id']}/report.html" in text
    assert "Best trial " + rows[0]["id"] in text
    res = chromium_check(html, tmp_path)
    assert res["n"] >= 3 and res["broken"] == []
    assert res["svg"] >= 2  # overlaid curves: one polyline per trial
    res = chromium_check(sweep_dir / "trials" / rows[1]["id"] / "report.html", tmp_path)
    assert res["n"] >= 3 and res["broken"] == []


def test_checker_detects_a_broken_image(sweep_dir, tmp_path):
    page = sweep_dir / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><img src="nope/missing.png"></body></html>')
    res = chromium_check(page, tmp_path)
    assert res["broken"] == ["nope/missing.png"]


def test_report_bad_dir(tmp_path, capsys):
    assert cli_report([str(tmp_path / "nope")]) == 2
    assert cli_report([str(tmp_path)]) == 2
    assert cli_report([]) == 2
    assert len([l for l in capsys.readouterr().err.splitlines() if l]) == 3
    assert not (tmp_path / "report.html").exists()


def test_report_over_a_directory_named_report_html_is_refused(tmp_path, capsys):
    """A folder where report.html goes: one line naming it, exit 2, the folder untouched."""
    run = tmp_path / "run"
    assert cli_run(["toy", "--out", str(run), "steps=2", "--no-tensorboard", "quick=true"]) == 0
    capsys.readouterr()
    (run / "report.html").mkdir()
    assert cli_report([str(run)]) == 2
    err = [l for l in capsys.readouterr().err.splitlines() if l]
    assert len(err) == 1 and "report.html: is a directory" in err[0], err
    assert list((run / "report.html").iterdir()) == []
    assert not [p for p in run.iterdir() if p.name.startswith(".report")]


def test_svg_plot_scales():
    svg = svg_plot([("a", [0, 1, 2], [1.0, 0.1, 0.001])], "loss")
    assert svg.startswith("<svg") and "(log)" in svg and svg.count("<polyline") == 1
    assert svg_plot([("a", [], [])], "empty") == ""


def test_a_killed_run_is_shown_stopped_not_running(sweep_dir, tmp_path, capsys):
    """A 'running' status that no process holds the lock of (SIGKILL, a crashed machine) is
    reported as stopped with how to resume; one whose lock is held is still running. Before,
    both read 'running', in a run's report and in a killed sweep's trials table."""
    import sqlite3

    from drlab.framework.lab.rundir import RunLock

    sw = tmp_path / "sw"
    shutil.copytree(sweep_dir, sw)
    trial = sorted((sw / "trials").iterdir())[0]
    (trial / "status").write_text("running\npid 999999\n")
    con = sqlite3.connect(sw / "index.sqlite")
    con.execute("UPDATE trials SET status='running' WHERE run_dir=?", (f"trials/{trial.name}",))
    con.commit()
    con.close()
    assert cli_report([str(trial)]) == 0
    page = (trial / "report.html").read_text()
    assert "status-stopped'>stopped<" in page and f"--resume {trial}" in page
    assert cli_report([str(sw)]) == 0
    row = [
        t for t in re.findall(r"<tr.*?</tr>", (sw / "report.html").read_text()) if trial.name in t
    ]
    assert len(row) == 1 and "status-stopped" in row[0] and "rerun the sweep" in row[0]
    lock = RunLock(trial).acquire()  # a live process runs it
    try:
        assert cli_report([str(trial)]) == 0
        assert "status-running'>running<" in (trial / "report.html").read_text()
        assert cli_report([str(sw)]) == 0
        assert "status-running" in (sw / "report.html").read_text()
    finally:
        lock.release()


def test_sweep_report_follows_each_trials_summary(sweep_dir, tmp_path):
    """A trial extended with --resume (its summary.json rewritten) after the sweep: the report
    shows the file's numbers, with a note, not the index's old ones; a trial whose metric is
    NaN or missing says so instead of a blank cell like both."""
    sw = tmp_path / "sw"
    shutil.copytree(sweep_dir, sw)
    a, b = sorted((sw / "trials").iterdir())
    s = json.loads((a / "summary.json").read_text())
    old = s["mse"]
    (a / "summary.json").write_text(json.dumps({**s, "mse": 1.25e-7}))
    (b / "summary.json").write_text(json.dumps({**s, "mse": "nan"}))
    assert cli_report([str(sw)]) == 0
    rows = re.findall(r"<tr.*?</tr>", (sw / "report.html").read_text())
    ra = [t for t in rows if a.name in t][0]
    rb = [t for t in rows if b.name in t][0]
    assert "1.25e-07" in ra and "summary.json changed since the sweep ran" in ra
    assert f"{old:.4g}" not in ra
    assert "<td>nan</td>" in rb, rb
    (b / "summary.json").write_text(json.dumps({k: v for k, v in s.items() if k != "mse"}))
    assert cli_report([str(sw)]) == 0
    rows = re.findall(r"<tr.*?</tr>", (sw / "report.html").read_text())
    assert "<td>missing</td>" in [t for t in rows if b.name in t][0]


def test_sweep_report_ranks_trials_by_the_metrics_mode(sweep_dir, tmp_path):
    """The sweep table lists the best trial first: the lowest metric for mode min, the highest
    for mode max (an accuracy, an IoU), with the best line naming the same trial."""
    from drlab.framework.lab import sweep

    sw = tmp_path / "sw"
    shutil.copytree(sweep_dir, sw)
    a, b = sorted((sw / "trials").iterdir())
    for d, v in ((a, 0.5), (b, 2.0)):
        s = json.loads((d / "summary.json").read_text())
        (d / "summary.json").write_text(json.dumps({**s, "mse": v}))
    for mode, first in (("min", a), ("max", b)):
        sweep.Index(sw / "index.sqlite").set_meta("metric", {"name": "mse", "mode": mode})
        assert cli_report([str(sw)]) == 0
        html = (sw / "report.html").read_text()
        rows = [t for t in re.findall(r"<tr.*?</tr>", html, re.S) if a.name in t or b.name in t]
        assert first.name in rows[0] and len(rows) >= 2, (mode, rows[0][:300])
        assert 'class="best"' in rows[0] and f"Best trial {first.name}" in html, mode
