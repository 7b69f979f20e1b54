"""Running (and resuming) a sweep, and the ``drlab sweep`` command."""

from __future__ import annotations

import argparse
import contextlib
import random as _random
import sqlite3
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import yaml

from drlab.framework.atomic import atomic_write_text, check_writable_dir, out_path
from drlab.framework.errors import DrlabInputError
from drlab.framework.lab import config as cfgmod
from drlab.framework.lab import registry
from drlab.framework.lab.rundir import (
    STATUS_FAILED,
    STATUS_RUNNING,
    RunDirError,
    RunLock,
    lock_held,
    read_status,
    write_status,
)
from drlab.framework.lab.runner import check_loss_calls, check_loss_names, tensorboard_from_env
from drlab.framework.lab.sweep.engines import LocalEngine, RayEngine
from drlab.framework.lab.sweep.index import Index, trial_metric
from drlab.framework.lab.sweep.spec import (
    SweepError,
    expand,
    load_spec,
    optuna_distribution,
    overrides_list,
    sample_space,
    spec_changes,
    trial_id,
)

USAGE = (
    "usage: drlab sweep SPEC.yaml --out DIR [--workers N] [--engine local|ray] "
    "[--address ADDR] [--plugin MODULE_OR_FILE]"
)


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


def _parse(argv: Sequence[str]) -> Dict[str, Any]:
    from drlab.framework.cli.args import ArgumentParser

    p = ArgumentParser(prog="drlab sweep", error_class=SweepError, add_help=False)
    p.add_argument("-h", "--help", action="store_true")
    p.add_argument("spec", nargs="?")
    p.add_argument("--out")
    p.add_argument("--workers", type=positive_int)
    p.add_argument("--engine", choices=("local", "ray"), default="local")
    p.add_argument("--address")
    p.add_argument("--plugin", dest="plugins", action="append", default=[])
    p.add_argument("--no-tensorboard", dest="tensorboard", action="store_false")
    a = vars(p.parse_args(list(argv)))
    a["tensorboard"] = a["tensorboard"] and tensorboard_from_env()  # DRLAB_TENSORBOARD=0
    if not a["help"]:
        if a["spec"] is None:
            raise SweepError(f"missing SPEC.yaml; {USAGE}")
        if a["out"] is None:
            raise SweepError(f"missing --out DIR; {USAGE}")
    return a


def _fmt_params(p: Dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def best_trial(
    trials: List[Dict[str, Any]], metric_name: Optional[str], mode: str = "min"
) -> Optional[Dict[str, Any]]:
    """The done trial with the best `metric_name` (read from each trial's stored summary, so a
    value stored under another spec's metric never counts); None when no trial has it."""
    scored = [(trial_metric(t, metric_name), t) for t in trials if t["status"] == "done"]
    scored = [(m, t) for m, t in scored if m is not None]
    if not scored:
        return None
    m, t = (min if mode == "min" else max)(scored, key=lambda mt: mt[0])
    return dict(t, metric=m)


def _metric_keys(rows: List[Dict[str, Any]]) -> List[str]:
    """The dotted keys with a finite number in the done trials' summaries (what a spec's
    metric could name), sorted."""
    from drlab.framework.lab.config import flatten_dotted

    keys = set()
    for r in rows:
        if r["status"] == "done":
            for k in flatten_dotted(r.get("metrics") or {}):
                if trial_metric(r, k) is not None:
                    keys.add(k)
    return sorted(keys)


def missing_metric_warning(rows: List[Dict[str, Any]], metric_name: Optional[str]) -> Optional[str]:
    """A one-line warning when trials finished but none has the spec's metric (a typo in
    ``metric.name``, or a key the experiment does not log), naming the metrics they do have;
    when only some lack a finite one (NaN, inf, missing: they cannot be ranked), naming those
    and what they hold; None otherwise (no metric, or no trial done: the failures say why)."""
    done = [r for r in rows if r["status"] == "done"]
    if not metric_name or not done:
        return None
    lacking = [r for r in done if trial_metric(r, metric_name) is None]
    if lacking and len(lacking) < len(done):  # some trials have it: name those that do not
        from drlab.framework.lab.config import get_dotted

        said = [f"{r['id']} ({get_dotted(r.get('metrics') or {}, metric_name)!s})" for r in lacking]
        return (
            f"warning: metric {metric_name!r} is no finite number in {len(lacking)} of the "
            f"{len(done)} finished trial(s), which are left out of the ranking: "
            + ", ".join(said[:8])
            + (", ..." if len(said) > 8 else "")
        )
    if not lacking:
        return None
    from drlab.framework.lab.config import flatten_dotted

    keys = _metric_keys(done)
    have = ", ".join(keys[:20]) + (", ..." if len(keys) > 20 else "") if keys else "none"
    # a key that is there but holds no finite number (a dict, a list, a string, null)
    prefix = metric_name + "."
    there = any(
        k == metric_name or k.startswith(prefix)
        for r in done
        for k in flatten_dotted(r.get("metrics") or {})
    )
    what = "is no finite number in any" if there else "is in none"
    return (
        f"warning: metric {metric_name!r} {what} of the {len(done)} finished trial(s), "
        f"so there is no best trial (their numeric metrics: {have})"
    )


def read_existing(out: Path) -> Optional[Dict[str, Any]]:
    """The meta of the sweep already in `out` (read-only), or None when there is none; a
    `SweepError` naming the file when index.sqlite is not a readable sweep index."""
    db = out / "index.sqlite"
    if not db.exists():
        return None
    try:
        idx = Index(db, readonly=True)
        meta = idx.meta()
        idx.trials()
    except sqlite3.Error as exc:
        raise SweepError(f"{db}: not a readable sweep index ({exc})") from None
    if not isinstance(meta.get("spec"), dict):
        raise SweepError(f"{db}: sweep index without a stored spec")
    return meta


def run_sweep(
    spec_path: Path,
    out: Path,
    workers: Optional[int] = None,
    engine: str = "local",
    address: Optional[str] = None,
    plugins: Sequence[str] = (),
    tensorboard: bool = True,
    log=print,
) -> int:
    """Validate (nothing written on bad input), then run/resume the sweep; returns exit code.

    Rerunning an edited spec into the same DIR: a grid/random sweep runs the trials of the new
    spec (done trials with the same resolved config, i.e. the same id, are reused) and leaves
    the trials of the old spec out of its results (they stay in the index and on disk); the
    changed keys are printed. An optuna sweep's study depends on its spec, so an edited optuna
    spec (or a switch between optuna and grid/random) is refused.

    A metric that no finished trial has (``metric: {name: typo}``) is a one-line warning on
    stderr naming the metrics they have, and the exit code stays what the trials make it (0
    when all are done): which keys a trial's summary holds is known only once it ran, the
    trials themselves succeeded, and fixing the spec's metric and rerunning reuses them."""
    spec = load_spec(spec_path)
    out = out_path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: not a directory")
    old = read_existing(out) if out.is_dir() else None
    registry.load_plugins(plugins)
    # a rerun runs with the plugins the sweep was started with (its trials, resumed or new,
    # would otherwise swap a plugin's loss or experiment for drlab's own)
    saved = (old or {}).get("plugins")
    registry.load_recorded_plugins(saved, str(out / "index.sqlite"))
    records = registry.plugin_records(saved, plugins)
    added = [r["plugin"] for r in records[len(saved or []) :]]
    if old is not None and added:
        print(
            f"drlab sweep: warning: plugin(s) {', '.join(added)} not used by the earlier runs in "
            f"{out}: its finished trials are kept as they ran",
            file=sys.stderr,
            flush=True,
        )
    exp = registry.get_experiment(spec["experiment"])
    base = overrides_list(spec.get("overrides"))
    metric = spec.get("metric") or {}
    metric_name, mode = metric.get("name"), metric.get("mode", "min")
    workers = workers if workers is not None else spec.get("workers") or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"--workers {workers!r}: must be a positive integer")
    if engine not in ("local", "ray"):
        raise SweepError(f"--engine {engine!r}: must be local or ray")
    if out.exists() and any(out.iterdir()) and not (out / "index.sqlite").exists():
        raise SweepError(f"--out {out}: exists, is not empty and holds no sweep (index.sqlite)")
    check_writable_dir(out, "--out")

    def make_trial(i: int, params: Dict[str, Any], tag: str = "") -> Dict[str, Any]:
        ovr = base + list(params.items())
        try:
            _, cfg_dict = cfgmod.load_experiment_config(exp, ovr)
            check_loss_names(cfg_dict)
            check_loss_calls(cfg_dict, exp.loss_args)
        except DrlabInputError as e:
            raise SweepError(
                f"sweep spec {spec_path}: trial {_fmt_params(params) or '(base)'}: {e}"
            ) from None
        tid = trial_id({"experiment": exp.name, "config": cfg_dict}, tag)
        return {
            "id": tid,
            "idx": i,
            "params": params,
            "config": cfg_dict,
            "overrides": ovr,
            "run_dir": str(out / "trials" / tid),
        }

    use_optuna = spec.get("optuna") is not None
    trials: List[Dict[str, Any]] = []
    n_dupes = 0
    if not use_optuna:
        seen = set()
        for p in expand(spec):  # duplicate points (same resolved config) run once
            t = make_trial(len(trials), p)
            if t["id"] in seen:
                n_dupes += 1
                continue
            seen.add(t["id"])
            trials.append(t)
    if use_optuna:
        opt = spec["optuna"]
        if not isinstance(opt, dict) or not isinstance(opt.get("space"), dict):
            raise SweepError("optuna: expected {n_trials: N, seed: S, space: {key: {dist: args}}}")
        try:
            import optuna  # noqa: F401
        except ImportError:
            raise SweepError("optuna search needs optuna: pip install 'drlab[optuna]'") from None
        for k, v in opt["space"].items():  # each distribution is valid
            optuna_distribution(k, v)
        make_trial(0, sample_space(opt["space"], _random.Random(0), "optuna.space"))  # keys/types
    if old is not None and old.get("experiment") not in (None, exp.name):
        raise SweepError(
            f"--out {out}: holds a sweep of {old.get('experiment')!r}, not {exp.name!r}"
        )
    changed = spec_changes(old["spec"], spec) if old is not None else []
    if changed and (use_optuna or old["spec"].get("optuna") is not None):
        held = "an optuna sweep" if old["spec"].get("optuna") is not None else "a grid/random sweep"
        raise SweepError(
            f"--out {out}: holds {held} of another spec (changed: {', '.join(changed[:8])}); "
            "an optuna study cannot change its spec or start in another sweep's folder, use a "
            "new --out"
        )

    # ---- from here on we write into DIR
    out.mkdir(parents=True, exist_ok=True)
    lock = RunLock(out)
    lock.path = out / ".sweep.lock"
    try:
        lock.acquire()
    except RunDirError:
        raise SweepError(f"--out {out}: another sweep is running in this directory") from None
    try:
        index = Index(out / "index.sqlite")
        index.create()
        index.set_meta("spec", spec)
        index.set_meta("experiment", exp.name)
        index.set_meta("metric", metric)
        index.set_meta("plugins", records)
        if (old or {}).get("metric") != metric:
            index.set_metric_column(metric_name)
        if not use_optuna:
            index.set_meta("current", [t["id"] for t in trials])
        atomic_write_text(out / "sweep.yaml", yaml.safe_dump(spec, sort_keys=False))
        for t in trials:
            index.add(t)
        if changed:
            n_old = len(index.trials()) - len(trials)
            log(
                f"sweep: the spec changed since the last run in {out} "
                f"({', '.join(changed[:8])}{', ...' if len(changed) > 8 else ''}): "
                + (
                    f"{n_old} trial(s) of the old spec stay in the index and on disk but are "
                    "left out of the results"
                    if n_old
                    else "every trial of the old spec is still part of this one"
                ),
                flush=True,
            )
        # no more worker processes than trials (each spawned worker imports torch)
        n_jobs = int((spec.get("optuna") or {}).get("n_trials", 8)) if use_optuna else len(trials)
        workers = max(1, min(workers, n_jobs))
        eng = RayEngine(workers, address) if engine == "ray" else LocalEngine(workers)
        t0 = time.time()

        def job(t: Dict[str, Any]) -> Dict[str, Any]:
            return {
                "index_path": str(index.path),
                "tid": t["id"],
                "experiment": exp.name,
                "overrides": [list(o) for o in t["overrides"]],
                "run_dir": t["run_dir"],
                "log_path": str(out / "logs" / f"{t['id']}.log"),
                "plugins": [r["plugin"] for r in records],
                "metric": metric_name,
                "tensorboard": tensorboard,
            }

        def run_batch(batch: List[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
            results = {}
            for res in eng.run([job(t) for t in batch]):
                index.mark_result(res["id"], res, metric_name)
                results[res["id"]] = res
                row = index.trial(res["id"])
                mv = f" {metric_name}={row['metric']:.5g}" if row.get("metric") is not None else ""
                log(
                    f"sweep: trial {res['id']} {res['status']}{mv} "
                    f"{_fmt_params(row['params'] or {})}"
                    + (f" ({str(res['error']).splitlines()[0]})" if res.get("error") else ""),
                    flush=True,
                )
            return results

        try:
            if use_optuna:
                _run_optuna(
                    spec, exp, index, make_trial, run_batch, workers, metric_name, mode, log
                )
            else:
                for line in index.reconcile_with_disk([t["id"] for t in trials], metric_name):
                    log(f"sweep: {line}", flush=True)
                rows = {r["id"]: r for r in index.trials()}
                todo = [t for t in trials if rows.get(t["id"], {}).get("status") != "done"]
                skipped = len(trials) - len(todo)
                dup = f" ({n_dupes} duplicate point(s) merged)" if n_dupes else ""
                log(
                    f"sweep: {exp.name}: {len(trials)} trials{dup}, {skipped} done, "
                    f"{len(todo)} to run on {engine} with {workers} worker(s) -> {out}",
                    flush=True,
                )
                if todo:
                    run_batch(todo)
        except Exception:
            eng.close()
            raise
        except BaseException as exc:  # SIGINT / SIGTERM: don't wait for the trials
            eng.abort()
            n = mark_interrupted(index, exc)
            print(
                f"drlab sweep: interrupted: {n} trial(s) stopped and marked failed in "
                f"{index.path}; rerun the same command to resume them",
                file=sys.stderr,
                flush=True,
            )
            raise
        eng.close()
        rows = current_trials(index)
        n_done = sum(r["status"] == "done" for r in rows)
        log(
            f"sweep: {n_done}/{len(rows)} trials done in {time.time() - t0:.1f}s; "
            f"index {out / 'index.sqlite'}"
        )
        best = best_trial(rows, metric_name, mode) if metric_name else None
        warn = missing_metric_warning(rows, metric_name)
        if warn:  # (stderr: the log may go to a file)
            print(f"drlab sweep: {warn}", file=sys.stderr, flush=True)
        if best:
            log(
                f"sweep: best {best['id']} {metric_name}={best['metric']:.6g} "
                f"{_fmt_params(best['params'] or {})} ({best['run_dir']})"
            )
        return 0 if n_done == len(rows) else 1
    finally:
        lock.release()


def mark_interrupted(index: Index, exc: BaseException) -> int:
    """After the sweep killed its workers (SIGINT/SIGTERM), the trials they were running are
    recorded as failed, with why, instead of staying 'running' with the pid of a dead process;
    the next run of the sweep resumes them from their last checkpoint. Returns how many."""
    why = "SIGINT" if isinstance(exc, KeyboardInterrupt) else type(exc).__name__
    if type(exc).__name__ == "Terminated":
        why = "SIGTERM"
    res = {
        "status": "failed",
        "error": f"interrupted ({why}): the sweep was stopped; rerun it to resume this trial",
    }
    n = 0
    with contextlib.suppress(sqlite3.Error):
        for r in index.trials():
            if r["status"] == "running":
                index.mark_result(r["id"], res, None)
                n += 1
                # the trial's own folder too: its killed worker left "running pid N" there
                d = r.get("run_dir")
                if d and read_status(Path(d))[0] == STATUS_RUNNING and not lock_held(Path(d)):
                    with contextlib.suppress(OSError):
                        write_status(Path(d), STATUS_FAILED, res["error"])
    return n


def current_trials(index: Index, meta: Optional[Dict[str, Any]] = None) -> List[Dict[str, Any]]:
    """The index's rows of the sweep's current spec (all rows for optuna sweeps and for
    indexes written before drlab recorded the current trials)."""
    meta = index.meta() if meta is None else meta
    rows = index.trials()
    cur = meta.get("current")
    if isinstance(cur, list):
        keep = set(map(str, cur))
        rows = [r for r in rows if r["id"] in keep]
    return rows


def _run_optuna(spec, exp, index, make_trial, run_batch, workers, metric_name, mode, log) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    opt = spec["optuna"]
    dists = {k: optuna_distribution(k, v) for k, v in opt["space"].items()}
    n_trials = int(opt.get("n_trials", 8))
    study = optuna.create_study(
        direction="minimize" if mode == "min" else "maximize",
        sampler=optuna.samplers.TPESampler(seed=int(opt.get("seed", 0))),
    )
    rows = index.trials()
    for r in rows:  # replay finished trials into the study
        if r["status"] == "done" and r["metric"] is not None:
            study.add_trial(
                optuna.trial.create_trial(
                    params=r["params"], distributions=dists, value=r["metric"]
                )
            )
    redo = [r for r in rows if r["status"] != "done"]
    log(
        f"sweep: {exp.name}: optuna {n_trials} trials, {len(rows) - len(redo)} done, "
        f"{len(redo)} to rerun",
        flush=True,
    )
    if redo:
        trials = [make_trial(r["idx"], r["params"], tag=f"optuna{r['idx']}") for r in redo]
        res = run_batch(trials)
        for t in trials:
            r = res.get(t["id"])
            row = index.trial(t["id"])
            if r and r["status"] == "done" and row["metric"] is not None:
                study.add_trial(
                    optuna.trial.create_trial(
                        params=t["params"], distributions=dists, value=row["metric"]
                    )
                )
    while len(index.trials()) < n_trials:
        k = min(workers, n_trials - len(index.trials()))
        asked = [study.ask(dists) for _ in range(k)]
        start = len(index.trials())
        batch = []
        for j, tr in enumerate(asked):
            t = make_trial(start + j, dict(tr.params), tag=f"optuna{start + j}")
            index.add(t)
            batch.append(t)
        res = run_batch(batch)
        for tr, t in zip(asked, batch):
            row = index.trial(t["id"])
            if row["status"] == "done" and row["metric"] is not None:
                study.tell(tr, row["metric"])
            else:
                study.tell(tr, state=optuna.trial.TrialState.FAIL)


def cli_sweep(argv: Sequence[str]) -> int:
    try:
        a = _parse(argv)
        if a.get("help"):
            from drlab.framework.lab import sweep

            print(USAGE)
            print(sweep.__doc__)
            return 0
        return run_sweep(
            Path(a["spec"]),
            Path(a["out"]),
            a["workers"],
            a["engine"],
            a["address"],
            a["plugins"],
            a["tensorboard"],
        )
    except DrlabInputError as exc:
        print(f"drlab sweep: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli_sweep(sys.argv[1:]))
