"""``drlab demo [--out DIR]`` (what ``make demo`` runs).

Runs the reference experiments (lego, neo3df, wrinkles) with their quick configs, a 4-trial
local sweep of the toy experiment, writes every report plus ``DIR/report.html`` linking them,
and ends by printing that path. An experiment that is not registered is skipped with a line
saying so. Exit code 0 when everything that ran finished, 1 otherwise.
"""

from __future__ import annotations

import datetime as _dt
import sys
import time
from pathlib import Path
from typing import List, Sequence, Tuple

import yaml

from drlab.framework.atomic import atomic_write_text, check_writable_dir
from drlab.framework.errors import DrlabInputError
from drlab.framework.lab import registry

EXPERIMENTS = ("lego", "neo3df", "wrinkles")
SWEEP_SPEC = {
    "experiment": "toy",
    "overrides": {"steps": 40},
    "grid": {"lr": [0.01, 0.03], "losses.toy_l1": [0.0, 0.5]},
    "metric": {"name": "mse", "mode": "min"},
    "workers": 2,
}


def _parse(argv: Sequence[str]) -> dict:
    from drlab.framework.cli.args import ArgumentParser
    from drlab.framework.lab.sweep.run import positive_int

    p = ArgumentParser(prog="drlab demo", add_help=False)
    p.add_argument("-h", "--help", action="store_true")
    p.add_argument("--out", type=Path)
    p.add_argument(
        "--only",
        type=lambda v: [x for x in v.split(",") if x],
        dest="experiments",
        default=list(EXPERIMENTS),
    )
    p.add_argument("--workers", type=positive_int, default=2)
    return vars(p.parse_args(list(argv)))


def _check_out(out: Path) -> None:
    """--out must be new, empty or an earlier demo's folder, and writable (a one-line
    `DrlabInputError` before anything is written; a file there is refused, not listed)."""
    if out.exists() and not out.is_dir():
        raise DrlabInputError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / "demo.json").exists():
        raise DrlabInputError(f"--out {out}: exists and is not a demo directory")
    check_writable_dir(out, "--out")


def cli_demo(argv: Sequence[str]) -> int:
    from drlab.framework.lab import report, runner, sweep

    try:
        a = _parse(argv)
    except DrlabInputError as exc:
        print(f"drlab demo: {exc}", file=sys.stderr)
        return 2
    if a.get("help"):
        print(__doc__)
        return 0
    out = a["out"] or Path.cwd() / "runs" / "out" / f"demo-{_dt.datetime.now():%Y%m%d-%H%M%S}"
    try:
        _check_out(out)
    except DrlabInputError as exc:
        print(f"drlab demo: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "demo.json", '{"demo": true}\n')
    t0 = time.time()
    entries: List[Tuple[str, Path, str]] = []
    ok = True
    for name in a["experiments"]:
        if not registry.is_experiment_registered(name):
            why = next(
                (e for m, e in registry.IMPORT_ERRORS.items() if m.endswith(f".{name}")), None
            )
            print(
                f"demo: skipping {name}: experiment not registered"
                + (
                    f" (runs/{name}.py failed to import: {why})"
                    if why
                    else f" (no runs/{name}.py yet)"
                ),
                flush=True,
            )
            entries.append((name, None, "skipped (not registered)"))
            continue
        t = time.time()
        print(f"demo: running {name} --quick -> {out / name}", flush=True)
        try:
            res = runner.run_experiment(name, ["quick=true"], out / name, progress=False)
        except DrlabInputError as exc:
            res = {"status": "failed", "error": str(exc)}
        note = f"{res['status']} in {time.time() - t:.0f}s" + (
            f": {res['error']}" if res.get("error") else ""
        )
        print(f"demo: {name} {note}", flush=True)
        if res.get("rc") in (130, 143):  # the run caught SIGINT/SIGTERM itself: stop the demo too
            return int(res["rc"])
        ok &= res["status"] == "done"
        rep = report.write_run_report(out / name) if (out / name / "run.json").exists() else None
        entries.append((name, rep, note))
    spec_path = out / "sweep_spec.yaml"
    spec = dict(SWEEP_SPEC, workers=a["workers"])
    atomic_write_text(spec_path, yaml.safe_dump(spec, sort_keys=False))
    t = time.time()
    print(f"demo: 4-trial sweep of toy -> {out / 'sweep'}", flush=True)
    try:
        rc = sweep.run_sweep(spec_path, out / "sweep", workers=a["workers"])
    except DrlabInputError as exc:
        print(f"demo: sweep failed: {exc}", flush=True)
        rc = 2
    ok &= rc == 0
    rep = (
        report.write_sweep_report(out / "sweep")
        if (out / "sweep" / "index.sqlite").exists()
        else None
    )
    entries.append(
        (
            "sweep (toy, 4 trials)",
            rep,
            f"{'done' if rc == 0 else 'failed'} in {time.time() - t:.0f}s",
        )
    )
    index = report.write_index_report(out, entries, title="drlab demo")
    print(f"demo: finished in {time.time() - t0:.0f}s")
    print(f"demo: open {index}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(cli_demo(sys.argv[1:]))
