"""``drlab report DIR`` -> ``DIR/report.html``.

For a run directory: status, summary, loss curves (inline SVG, no plotting library needed),
before/after renders (the PNG previews under ``images/``, by relative path), meshes and the
resolved config. For a sweep directory (``index.sqlite``): the trials table sorted by the
sweep's metric, the trials' curves overlaid, the best trial's renders; every trial gets its own
``report.html`` linked from the table. Image paths are relative to the report and exist.
"""

from __future__ import annotations

import html
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from drlab.framework.atomic import atomic_write_text
from drlab.framework.errors import DrlabInputError
from drlab.framework.lab.files import read_json_strict, read_text_strict
from drlab.framework.lab.metrics import read_metrics, scan_metrics
from drlab.framework.lab.rundir import STATUS_RUNNING, is_run_dir, live_status, lock_held
from drlab.framework.lab.sweep.index import trial_metric

COLORS = [
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
]
CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:13px}
td,th{border:1px solid #ddd;padding:3px 8px;text-align:left}
th{background:#f4f4f4}tr.best{background:#eaffea}.fig{display:inline-block;margin:6px;vertical-align:top;text-align:center;font-size:12px}
.fig img{image-rendering:pixelated;width:192px;border:1px solid #ccc}
.status-done{color:#080}.status-failed{color:#b00}
.status-running{color:#a60}.status-stopped{color:#b60}pre{background:#f7f7f7;padding:8px;font-size:12px;overflow:auto}svg{margin:4px}
"""
ORDER = ("before", "init", "initial", "start", "target", "reference", "gt", "after", "final", "fit")


class ReportError(DrlabInputError):
    """DIR is neither a run nor a sweep directory."""


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any) -> Optional[float]:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)) and math.isfinite(float(v)):
        return float(v)
    return None


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.5g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


# --------------------------------------------------------------------------------- SVG plots
def svg_plot(
    series: Sequence[Tuple[str, Sequence[float], Sequence[float]]],
    title: str,
    width: int = 420,
    height: int = 250,
) -> str:
    """Line plot of [(label, xs, ys)] as an inline <svg>; log y when positive and wide-ranging."""
    series = [
        (
            l,
            [float(x) for x, y in zip(xs, ys) if _num(y) is not None],
            [float(y) for y in ys if _num(y) is not None],
        )
        for l, xs, ys in series
    ]
    series = [s for s in series if s[1]]
    if not series:
        return ""
    ally = [y for _, _, ys in series for y in ys]
    allx = [x for _, xs, _ in series for x in xs]
    logy = min(ally) > 0 and max(ally) / min(ally) > 30
    tf = (lambda y: math.log10(y)) if logy else (lambda y: y)
    y0, y1 = tf(min(ally)), tf(max(ally))
    x0, x1 = min(allx), max(allx)
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    if x1 - x0 < 1e-12:
        x0, x1 = x0 - 0.5, x1 + 0.5
    ml, mr, mt, mb = 58, 10, 22, 30
    pw, ph = width - ml - mr, height - mt - mb

    def px(x):
        return ml + (x - x0) / (x1 - x0) * pw

    def py(y):
        return mt + (1 - (tf(y) - y0) / (y1 - y0)) * ph

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img"><title>{esc(title)}</title>',
        f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="#fff" stroke="#999"/>',
        f'<text x="{width / 2}" y="14" font-size="12" text-anchor="middle">{esc(title)}'
        f"{' (log)' if logy else ''}</text>",
    ]
    for frac in (0.0, 0.5, 1.0):
        yv = y0 + frac * (y1 - y0)
        lab = 10**yv if logy else yv
        yy = mt + (1 - frac) * ph
        parts.append(
            f'<text x="{ml - 4}" y="{yy + 4:.1f}" font-size="10" text-anchor="end">{lab:.3g}</text>'
        )
        parts.append(f'<line x1="{ml}" x2="{ml + pw}" y1="{yy:.1f}" y2="{yy:.1f}" stroke="#eee"/>')
    for frac in (0.0, 0.5, 1.0):
        xv = x0 + frac * (x1 - x0)
        parts.append(
            f'<text x="{ml + frac * pw:.1f}" y="{height - 12}" font-size="10" '
            f'text-anchor="middle">{xv:.4g}</text>'
        )
    parts.append(
        f'<text x="{ml + pw / 2}" y="{height - 1}" font-size="10" text-anchor="middle">step</text>'
    )
    for i, (label, xs, ys) in enumerate(series):
        c = COLORS[i % len(COLORS)]
        pts = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in zip(xs, ys))
        parts.append(
            f'<polyline fill="none" stroke="{c}" stroke-width="1.4" points="{pts}">'
            f"<title>{esc(label)}</title></polyline>"
        )
        if len(series) > 1 and i < 10:
            parts.append(
                f'<text x="{ml + pw - 4}" y="{mt + 12 + 11 * i}" font-size="10" '
                f'text-anchor="end" fill="{c}">{esc(label)}</text>'
            )
    parts.append("</svg>")
    return "".join(parts)


def metric_series(records: List[dict]) -> Dict[str, Tuple[List[float], List[float]]]:
    out: Dict[str, Tuple[List[float], List[float]]] = {}
    for r in records:
        step = r.get("step")
        for k, v in r.items():
            if k in ("step", "time"):
                continue
            if _num(v) is not None:
                xs, ys = out.setdefault(k, ([], []))
                xs.append(float(step))
                ys.append(float(v))
    return out


# --------------------------------------------------------------------------------- pieces
def _image_sort_key(rel: Path) -> tuple:
    s = str(rel).lower()
    rank = next((i for i, w in enumerate(ORDER) if w in s), len(ORDER))
    return rank, s


def find_images(run_dir: Path) -> List[Path]:
    d = Path(run_dir) / "images"
    if not d.exists():
        return []
    pngs = [p.relative_to(run_dir) for p in d.rglob("*.png") if not p.name.startswith(".")]
    return sorted(pngs, key=_image_sort_key)


def images_html(run_dir: Path, report_dir: Path, limit: int = 24) -> str:
    imgs = find_images(run_dir)
    if not imgs:
        return "<p>No images in this run.</p>"
    parts = []
    for rel in imgs[:limit]:
        src = os.path.relpath(Path(run_dir) / rel, report_dir)
        exr = (Path(run_dir) / rel).with_suffix(".exr")
        cap = esc(str(rel.with_suffix("")).replace("images/", "", 1))
        link = f' <a href="{esc(os.path.relpath(exr, report_dir))}">exr</a>' if exr.exists() else ""
        parts.append(f'<div class="fig"><img src="{esc(src)}" alt="{cap}"><br>{cap}{link}</div>')
    if len(imgs) > limit:
        parts.append(f"<p>... and {len(imgs) - limit} more under images/</p>")
    return "".join(parts)


def _kv_table(d: Dict[str, Any]) -> str:
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{esc(_fmt(v))}</td></tr>" for k, v in d.items())
    return f"<table>{rows}</table>"


def _page(title: str, body: str) -> str:
    return (
        f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{esc(title)}</title>'
        f"<style>{CSS}</style></head><body>{body}</body></html>\n"
    )


def run_curves_html(run_dir: Path, records: Optional[List[dict]] = None, limit: int = 12) -> str:
    series = metric_series(read_metrics(run_dir) if records is None else records)
    if not series:
        return "<p>No metrics logged.</p>"
    keys = sorted(series, key=lambda k: (0 if k.startswith("loss") else 1, k))[:limit]
    return "".join(svg_plot([(k, *series[k])], k) for k in keys)


# ----------------------------------------------------------------------------------- reports
def write_run_report(run_dir: Path, out_html: Optional[Path] = None) -> Path:
    """``RUN/report.html`` (or `out_html`); `ReportError` naming the file for a run file that
    is not UTF-8 or not JSON of the right type, before anything is written."""
    run_dir = Path(run_dir)
    out_html = Path(out_html or run_dir / "report.html")
    atomic_write_text(out_html, run_report_html(run_dir, out_html))
    return out_html


def run_report_html(run_dir: Path, out_html: Path) -> str:
    """The page `write_run_report` writes (links relative to `out_html`)."""
    run_dir = Path(run_dir)
    rdir = Path(out_html).parent
    info = read_json_strict(run_dir / "run.json", dict, ReportError) or {}
    state, err = live_status(run_dir)
    summary = read_json_strict(run_dir / "summary.json", dict, ReportError)
    env = read_json_strict(run_dir / "env.json", dict, ReportError) or {}
    cfg = read_text_strict(run_dir / "config.yaml", ReportError) or ""
    scan = scan_metrics(run_dir)
    problem = scan.problem(run_dir / "metrics.jsonl")
    if problem:  # on stderr too, as every reader of the file says it (docs/PROMISES.md)
        print(f"drlab: warning: {problem}", file=sys.stderr)
    name = info.get("experiment", "?")
    body = [
        f"<h1>Run {esc(name)}: <span class='status-{esc(state)}'>{esc(state)}</span></h1>",
        f"<p>{esc(run_dir.resolve())}</p>",
    ]
    if err:
        body.append(f"<pre>{esc(err)}</pre>")
    body.append(
        "<h2>Summary</h2>"
        + (
            _kv_table(summary)
            if isinstance(summary, dict)
            else "<p>No summary.json (run not finished).</p>"
        )
    )
    problem = scan.problem(run_dir / "metrics.jsonl")
    body.append(
        "<h2>Curves</h2>"
        + (f"<p class='status-failed'>warning: {esc(problem)}</p>" if problem else "")
        + run_curves_html(run_dir, scan.records)
    )
    body.append("<h2>Renders</h2>" + images_html(run_dir, rdir))
    meshes = sorted((run_dir / "meshes").rglob("*.*")) if (run_dir / "meshes").exists() else []
    if meshes:
        body.append(
            "<h2>Meshes</h2><ul>"
            + "".join(
                f'<li><a href="{esc(os.path.relpath(m, rdir))}">'
                f"{esc(m.relative_to(run_dir))}</a></li>"
                for m in meshes
            )
            + "</ul>"
        )
    body.append(f"<h2>Config</h2><pre>{esc(cfg)}</pre>")
    git = env.get("git") if isinstance(env.get("git"), dict) else {}
    versions = env.get("versions") if isinstance(env.get("versions"), dict) else {}
    body.append(
        "<h2>Environment</h2>"
        + _kv_table(
            {
                "host": env.get("host"),
                "python": env.get("python"),
                "variant": env.get("variant"),
                "git": f"{git.get('revision')}{' (dirty)' if git.get('dirty') else ''}",
                **{k: v for k, v in versions.items() if v},
            }
        )
    )
    return _page(f"drlab run {name}", "".join(body))


def follow_summary(row: Dict[str, Any]) -> None:
    """A done trial's `row` (from the sweep's index) takes its run directory's summary.json
    when that changed since the sweep recorded it (the trial extended with ``--resume``): the
    report shows the numbers the trial's files hold, as the next ``drlab sweep`` would (it
    showed the index's old ones), with a note in its error column."""
    if row.get("status") != "done" or not row.get("run_dir"):
        return
    try:
        summary = json.loads((Path(str(row["run_dir"])) / "summary.json").read_text())
    except (OSError, ValueError):
        return
    if isinstance(summary, dict) and summary != row.get("metrics"):
        row["metrics"] = summary
        row["error"] = "summary.json changed since the sweep ran: its numbers are shown"


def _no_metric(row: Dict[str, Any], mname: Optional[str]) -> str:
    """The metric cell of a trial without a finite metric: what its summary holds instead
    ("nan", "inf", "missing"; empty while it has no summary), not a blank for all three."""
    if not mname or row.get("status") != "done":
        return ""
    from drlab.framework.lab import config as cfgmod

    v = cfgmod.get_dotted(row.get("metrics") or {}, mname)
    return "missing" if v is None else esc(str(v))


def write_sweep_report(sweep_dir: Path, trial_reports: bool = True) -> Path:
    from drlab.framework.lab.sweep import best_trial

    sweep_dir = Path(sweep_dir)
    meta, rows, n_all = read_sweep(sweep_dir)
    metric = meta.get("metric") if isinstance(meta.get("metric"), dict) else {}
    mname, mode = metric.get("name"), metric.get("mode", "min")
    mname = mname if isinstance(mname, str) else None
    mode = mode if mode in ("min", "max") else "min"
    sign = 1 if mode == "min" else -1
    for r in rows:  # the sweep's metric, from each trial's own summary.json
        follow_summary(r)
        r["metric"] = trial_metric(r, mname)
        mark_stopped(r)
    rows.sort(key=lambda r: (r["metric"] is None, sign * (r["metric"] or 0.0), r["idx"] or 0))
    best = best_trial(rows, mname, mode) if mname else None
    pkeys: List[str] = []
    for r in rows:
        for k in r["params"] or {}:
            if k not in pkeys:
                pkeys.append(k)
    skeys: List[str] = []
    for r in rows:
        for k, v in (r["metrics"] or {}).items():
            if k != mname and _num(v) is not None and k not in skeys and len(skeys) < 6:
                skeys.append(k)
    head = [
        "#",
        "trial",
        "status",
        *pkeys,
        f"{mname} ({mode})" if mname else "metric",
        *skeys,
        "error",
    ]
    trs = []
    pages: List[Tuple[Path, str]] = []  # written at the end, once every page has been built
    for i, r in enumerate(rows):
        rd = Path(str(r["run_dir"]))
        link = esc(r["id"])
        if trial_reports and is_run_dir(rd):
            rep = rd / "report.html"
            pages.append((rep, run_report_html(rd, rep)))
            link = f'<a href="{esc(os.path.relpath(rep, sweep_dir))}">{esc(r["id"])}</a>'
        cells = [
            str(i + 1),
            link,
            f"<span class='status-{esc(r['status'])}'>{esc(r['status'])}</span>",
            *[esc(_fmt((r["params"] or {}).get(k, ""))) for k in pkeys],
            esc(_fmt(r["metric"])) if r["metric"] is not None else _no_metric(r, mname),
            *[esc(_fmt((r["metrics"] or {}).get(k, ""))) for k in skeys],
            esc(str(r["error"] or "")[:200]),
        ]
        cls = ' class="best"' if best and r["id"] == best["id"] else ""
        trs.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    table = (
        "<table><tr>"
        + "".join(f"<th>{esc(h)}</th>" for h in head)
        + "</tr>"
        + "".join(trs)
        + "</table>"
    )
    n_done = sum(r["status"] == "done" for r in rows)
    body = [
        f"<h1>Sweep {esc(meta.get('experiment', '?'))}: {n_done}/{len(rows)} trials done</h1>",
        f"<p>{esc(sweep_dir.resolve())}</p>",
        "<h2>Trials</h2>",
        table,
    ]
    if n_all > len(rows):
        body.append(
            f"<p>{n_all - len(rows)} trial(s) of an earlier spec are kept in the index and on "
            "disk but left out of this report.</p>"
        )
    # overlaid curves: the keys most trials logged, losses first
    per = {r["id"]: metric_series(read_metrics(str(r["run_dir"]))) for r in rows[:20]}
    counts: Dict[str, int] = {}
    for s in per.values():
        for k in s:
            counts[k] = counts.get(k, 0) + 1
    keys = sorted(
        counts,
        key=lambda k: (0 if k == "loss/total" else 1 if k.startswith("loss") else 2, -counts[k], k),
    )[:4]
    curves = "".join(
        svg_plot([(tid, *s[k]) for tid, s in per.items() if k in s], k, 560, 300) for k in keys
    )
    body.append("<h2>Curves (overlaid)</h2>" + (curves or "<p>No metrics.</p>"))
    if best:
        body.append(f"<h2>Best trial {esc(best['id'])}: {esc(mname)} = {best['metric']:.6g}</h2>")
        body.append(_kv_table(best["params"] or {}))
        body.append(images_html(Path(str(best["run_dir"])), sweep_dir))
    body.append(f"<h2>Spec</h2><pre>{esc(json.dumps(meta.get('spec'), indent=2))}</pre>")
    out = sweep_dir / "report.html"
    for path, page in pages:
        atomic_write_text(path, page)
    atomic_write_text(out, _page(f"drlab sweep {meta.get('experiment', '')}", "".join(body)))
    return out


def mark_stopped(row: Dict[str, Any]) -> None:
    """A trial the index calls 'running' that no process runs (its run directory's lock is not
    held: the sweep was killed) is shown as 'stopped', with what to do, not as running."""
    if row.get("status") == STATUS_RUNNING and not lock_held(Path(str(row.get("run_dir")))):
        row["status"] = "stopped"
        row["error"] = "stopped mid-way (no process runs it); rerun the sweep to resume it"


def write_index_report(
    root: Path, entries: Sequence[Tuple[str, Path, str]], title: str = "drlab demo"
) -> Path:
    """A page linking reports [(label, report_path, note)], with each one's first renders."""
    root = Path(root)
    body = [f"<h1>{esc(title)}</h1>", "<table><tr><th>part</th><th>report</th><th>status</th></tr>"]
    for label, rep, note in entries:
        link = (
            f'<a href="{esc(os.path.relpath(rep, root))}">{esc(os.path.relpath(rep, root))}</a>'
            if rep and Path(rep).exists()
            else ""
        )
        body.append(f"<tr><td>{esc(label)}</td><td>{link}</td><td>{esc(note)}</td></tr>")
    body.append("</table>")
    for label, rep, note in entries:
        if rep and Path(rep).exists():
            d = Path(rep).parent
            if (d / "index.sqlite").exists():
                from drlab.framework.lab.sweep import best_trial

                meta, rows, _ = read_sweep(d)
                metric = meta.get("metric") if isinstance(meta.get("metric"), dict) else {}
                b = best_trial(rows, metric.get("name"), metric.get("mode", "min"))
                d = Path(str(b["run_dir"])) if b else None
            if d is not None and find_images(d):
                body.append(f"<h2>{esc(label)}</h2>" + images_html(d, root, limit=6))
    out = root / "report.html"
    atomic_write_text(out, _page(title, "".join(body)))
    return out


def read_sweep(sweep_dir: Path) -> Tuple[Dict[str, Any], List[Dict[str, Any]], int]:
    """(meta, the trials of the current spec, how many trials the index holds), read-only;
    `ReportError` naming the file when index.sqlite is not a readable sweep index."""
    import sqlite3

    from drlab.framework.lab.sweep.index import Index
    from drlab.framework.lab.sweep.run import current_trials

    db = Path(sweep_dir) / "index.sqlite"
    try:
        index = Index(db, readonly=True)
        meta = index.meta()
        n_all = len(index.trials())
        rows = current_trials(index, meta)
    except sqlite3.Error as exc:
        raise ReportError(f"{db}: not a readable sweep index ({exc})") from None
    return meta, rows, n_all


def write_report(path: Path) -> Path:
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ReportError(f"{path}: is a file, not a run or sweep directory")
    if not path.is_dir():
        raise ReportError(f"{path}: no such directory")
    if (path / "index.sqlite").exists():
        return write_sweep_report(path)
    if is_run_dir(path) or (path / "metrics.jsonl").exists():
        return write_run_report(path)
    raise ReportError(
        f"{path}: neither a run directory (config.yaml, run.json) nor a sweep "
        "directory (index.sqlite)"
    )


def cli_report(argv: Sequence[str]) -> int:
    argv = list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print("usage: drlab report DIR   (a run or sweep directory; writes DIR/report.html)")
        return 0
    if len(argv) != 1 or argv[0].startswith("-"):
        print("drlab report: expected exactly one DIR (usage: drlab report DIR)", file=sys.stderr)
        return 2
    try:
        out = write_report(Path(argv[0]))
    except DrlabInputError as exc:
        print(f"drlab report: {exc}", file=sys.stderr)
        return 2
    print(f"report: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli_report(sys.argv[1:]))
