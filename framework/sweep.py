"""``drlab sweep SPEC.yaml --out DIR [--workers N] [--engine local|ray] [--address ADDR]``.

SPEC (YAML)::

    experiment: toy
    overrides: {steps: 40}             # applied to every trial (mapping or list of key=value)
    grid:                              # dotted key -> list of values (cartesian product)
      lr: [0.01, 0.03]
      losses.toy_l1: [0.0, 0.5]
    random:                            # optional: n samples per grid point
      n: 4
      seed: 0
      space: {hidden: {choice: [8, 16]}, noise: {uniform: [0.0, 0.1]},
              lr: {loguniform: [0.001, 0.1]}, steps: {randint: [10, 40]}}
    optuna:                            # optional instead of grid/random: a TPE search
      n_trials: 8
      seed: 0
      space: {lr: {loguniform: [0.001, 0.1]}}
    metric: {name: mse, mode: min}     # a (dotted) key of the trials' summary.json
    workers: 2                         # default for --workers

Each trial is its own run directory ``DIR/trials/ID`` (ID: a hash of its parameters) and its
output goes to ``DIR/logs/ID.log``. The index ``DIR/index.sqlite`` (WAL journal, busy
timeouts, one short transaction per update) has the table
``trials(id, idx, status, params, config, run_dir, metrics, metric, error, attempts, pid,
started, finished, updated)``; ``config``, ``params`` and ``metrics`` are JSON. Workers write
their own rows (running -> done/failed); the parent reconciles from the results. Re-running the
same command resumes: ``done`` trials are skipped, the others (killed, failed, pending) run
again and continue from their last checkpoint.

Engines: ``local`` (default) is a process pool (spawned worker processes that die with the sweep); ``ray`` submits Ray tasks to the cluster at ``--address`` (it must see DIR on a
shared filesystem and have drlab importable) or to a local Ray started on 127.0.0.1.
"""
from __future__ import annotations

import argparse

import contextlib
import hashlib
import itertools
import json
import math
import os
import random as _random
import shutil
import sqlite3
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import yaml

from . import config as cfgmod
from . import registry, tracking
from .errors import ConfigError, DrlabInputError

USAGE = ("usage: drlab sweep SPEC.yaml --out DIR [--workers N] [--engine local|ray] "
         "[--address ADDR] [--plugin MODULE_OR_FILE]")
SPEC_KEYS = ("experiment", "overrides", "grid", "random", "optuna", "metric", "workers", "name")
SCHEMA = """
CREATE TABLE IF NOT EXISTS trials(
    id TEXT PRIMARY KEY,
    idx INTEGER,
    status TEXT NOT NULL DEFAULT 'pending',
    params TEXT,
    config TEXT,
    run_dir TEXT,
    metrics TEXT,
    metric REAL,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    pid INTEGER,
    started REAL,
    finished REAL,
    updated REAL
);
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT);
"""


class SweepError(DrlabInputError):
    """A bad sweep spec or sweep directory."""


# ------------------------------------------------------------------------------------- index
class Index:
    """``DIR/index.sqlite``: every operation is one short IMMEDIATE transaction."""

    def __init__(self, path: Path, timeout_s: float = 60.0):
        self.path = Path(path)
        self.timeout_s = timeout_s

    @contextlib.contextmanager
    def _tx(self, write: bool = True):
        con = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            con.execute(f"PRAGMA busy_timeout={int(self.timeout_s * 1000)}")
            con.row_factory = sqlite3.Row
            for attempt in range(20):
                try:
                    con.execute("BEGIN IMMEDIATE" if write else "BEGIN")
                    break
                except sqlite3.OperationalError as exc:
                    if "locked" not in str(exc) and "busy" not in str(exc):
                        raise
                    time.sleep(0.05 * (attempt + 1))
            try:
                yield con
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
        finally:
            con.close()

    def create(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            con.execute(f"PRAGMA busy_timeout={int(self.timeout_s * 1000)}")
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=FULL")
            con.executescript(SCHEMA)
        finally:
            con.close()

    def set_meta(self, key: str, value: Any) -> None:
        with self._tx() as c:
            c.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, json.dumps(value)))

    def meta(self) -> Dict[str, Any]:
        with self._tx(write=False) as c:
            return {r["key"]: json.loads(r["value"]) for r in c.execute("SELECT key, value FROM meta")}

    def add(self, trial: Dict[str, Any]) -> None:
        with self._tx() as c:
            c.execute("INSERT OR IGNORE INTO trials(id, idx, status, params, config, run_dir, updated)"
                      " VALUES (?, ?, 'pending', ?, ?, ?, ?)",
                      (trial["id"], trial["idx"], json.dumps(trial["params"]),
                       json.dumps(trial["config"]), trial["run_dir"], time.time()))

    def mark_running(self, tid: str, pid: int) -> None:
        with self._tx() as c:
            c.execute("UPDATE trials SET status='running', pid=?, attempts=attempts+1, started=?,"
                      " error=NULL, updated=? WHERE id=?", (pid, time.time(), time.time(), tid))

    def mark_result(self, tid: str, res: Dict[str, Any], metric_name: Optional[str]) -> None:
        now = time.time()
        with self._tx() as c:
            row = c.execute("SELECT status, finished FROM trials WHERE id=?", (tid,)).fetchone()
            if res["status"] == tracking.STATUS_DONE:
                if row is not None and row["status"] == "done":
                    return  # already reconciled (worker and parent both report)
                summary = res.get("summary") or {}
                m = cfgmod.get_dotted(summary, metric_name) if metric_name else None
                try:
                    m = float(m) if m is not None else None
                    if m is not None and not math.isfinite(m):
                        m = None
                except (TypeError, ValueError):
                    m = None
                c.execute("UPDATE trials SET status='done', metrics=?, metric=?, error=NULL,"
                          " finished=?, updated=? WHERE id=?",
                          (json.dumps(summary), m, now, now, tid))
            else:
                if row is not None and row["status"] == "done":
                    return
                c.execute("UPDATE trials SET status='failed', error=?, finished=?, updated=?"
                          " WHERE id=?", (str(res.get("error")), now, now, tid))

    def trials(self) -> List[Dict[str, Any]]:
        with self._tx(write=False) as c:
            rows = c.execute("SELECT * FROM trials ORDER BY idx, id").fetchall()
        out = []
        for r in rows:
            d = dict(r)
            for k in ("params", "config", "metrics"):
                d[k] = json.loads(d[k]) if d[k] else None
            out.append(d)
        return out


# -------------------------------------------------------------------------------------- spec
def _overrides_list(ov: Any) -> List[tuple]:
    if ov is None:
        return []
    if isinstance(ov, dict):
        return [(str(k), v) for k, v in ov.items()]
    if isinstance(ov, list):
        out = []
        for item in ov:
            if not isinstance(item, str):
                raise SweepError(f"overrides: list items must be key=value strings, got {item!r}")
            out.append(cfgmod.parse_override(item))
        return out
    raise SweepError(f"overrides must be a mapping or a list of key=value, got {type(ov).__name__}")


def _sample(space: Dict[str, Any], rng: _random.Random, where: str) -> Dict[str, Any]:
    out = {}
    for key, dist in space.items():
        if isinstance(dist, list):
            dist = {"choice": dist}
        if not isinstance(dist, dict) or len(dist) != 1:
            raise SweepError(f"{where}.{key}: expected one of choice/uniform/loguniform/randint "
                             f"with its arguments, got {dist!r}")
        (kind, args), = dist.items()
        try:
            if kind == "choice":
                out[key] = rng.choice(list(args))
            elif kind == "uniform":
                out[key] = rng.uniform(float(args[0]), float(args[1]))
            elif kind == "loguniform":
                out[key] = math.exp(rng.uniform(math.log(float(args[0])), math.log(float(args[1]))))
            elif kind == "randint":
                out[key] = rng.randint(int(args[0]), int(args[1]))
            else:
                raise SweepError(f"{where}.{key}: unknown distribution {kind!r} "
                                 "(choice, uniform, loguniform, randint)")
        except (TypeError, ValueError, IndexError):
            raise SweepError(f"{where}.{key}: bad arguments {args!r} for {kind}") from None
    return out


def _optuna_dist(key: str, dist: Any):
    import optuna.distributions as od
    if isinstance(dist, list):
        dist = {"choice": dist}
    if not isinstance(dist, dict) or len(dist) != 1:
        raise SweepError(f"optuna.space.{key}: expected one of choice/uniform/loguniform/randint")
    (kind, a), = dist.items()
    if kind == "choice":
        return od.CategoricalDistribution(list(a))
    if kind == "uniform":
        return od.FloatDistribution(float(a[0]), float(a[1]))
    if kind == "loguniform":
        return od.FloatDistribution(float(a[0]), float(a[1]), log=True)
    if kind == "randint":
        return od.IntDistribution(int(a[0]), int(a[1]))
    raise SweepError(f"optuna.space.{key}: unknown distribution {kind!r}")


def trial_id(params: Dict[str, Any], tag: str = "") -> str:
    blob = json.dumps(params, sort_keys=True, default=str) + tag
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def load_spec(path: Path) -> Dict[str, Any]:
    from .config import load_yaml
    spec = load_yaml(path, "sweep spec", SweepError)
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"sweep spec {path}: unknown key(s) {unknown}; valid keys: {', '.join(SPEC_KEYS)}")
    if not spec.get("experiment"):
        raise SweepError(f"sweep spec {path}: missing 'experiment'")
    metric = spec.get("metric")
    if metric is not None:
        if isinstance(metric, str):
            metric = {"name": metric, "mode": "min"}
        if not isinstance(metric, dict) or "name" not in metric or \
                metric.setdefault("mode", "min") not in ("min", "max"):
            raise SweepError(f"sweep spec {path}: metric must be {{name: KEY, mode: min|max}}")
        spec["metric"] = metric
    for k in ("grid",):
        g = spec.get(k)
        if g is not None and (not isinstance(g, dict) or
                              not all(isinstance(v, list) and v for v in g.values())):
            raise SweepError(f"sweep spec {path}: grid must map dotted keys to non-empty lists")
    if spec.get("optuna") is not None and not spec.get("metric"):
        raise SweepError(f"sweep spec {path}: optuna needs a metric")
    return spec


def expand(spec: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The trials' parameter dicts (grid x random samples), in a deterministic order."""
    grid = spec.get("grid") or {}
    keys = list(grid)
    points = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))] or [{}]
    rnd = spec.get("random")
    if rnd:
        if not isinstance(rnd, dict) or not isinstance(rnd.get("space"), dict):
            raise SweepError("random: expected {n: N, seed: S, space: {key: {dist: args}}}")
        rng = _random.Random(int(rnd.get("seed", 0)))
        n = int(rnd.get("n", 1))
        points = [{**p, **_sample(rnd["space"], rng, "random.space")} for p in points for _ in range(n)]
    return points


# ------------------------------------------------------------------------------------ worker
def _worker_init() -> None:
    """Die with the sweep process (Linux PR_SET_PDEATHSIG) so a killed sweep leaves no orphans."""
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def run_trial(index_path: str, tid: str, experiment: str, overrides: List[Any], run_dir: str,
              log_path: str, plugins: Sequence[str] = (), metric: Optional[str] = None,
              tensorboard: bool = True) -> Dict[str, Any]:
    """Run one trial (in a worker process): `drlab run` logic with output to `log_path`."""
    from . import runner
    idx = Index(Path(index_path))
    idx.mark_running(tid, os.getpid())
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    rd = Path(run_dir)
    if rd.exists() and not tracking.is_run_dir(rd):  # killed before its run.json was written
        shutil.rmtree(rd, ignore_errors=True)
    with open(log_path, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"=== trial {tid} pid {os.getpid()} {time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
        try:
            p = runner.prepare(experiment, [tuple(o) for o in overrides], rd, None, plugins=plugins,
                               tensorboard=tensorboard, argv=[experiment], auto_resume=True)
            res = runner.execute(p, progress=False)
        except DrlabInputError as exc:
            res = {"status": tracking.STATUS_FAILED, "rc": 2, "summary": None,
                   "error": f"{type(exc).__name__}: {exc}", "run_dir": run_dir}
        print(f"=== trial {tid}: {res['status']} {res.get('error') or ''}", flush=True)
    idx.mark_result(tid, res, metric)
    res["id"] = tid
    return res


# ----------------------------------------------------------------------------------- engines
class _LocalEngine:
    def __init__(self, workers: int):
        import multiprocessing as mp
        # spawned (not forked: torch/OpenMP state) and reused across trials, so torch is
        # imported once per worker; every trial seeds itself
        self.ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                      initializer=_worker_init)

    def run(self, jobs: List[Dict[str, Any]]):
        futs = {self.ex.submit(run_trial, **j): j for j in jobs}
        for f in as_completed(futs):
            j = futs[f]
            try:
                yield f.result()
            except Exception as exc:  # the worker process died (killed, segfault...)
                yield {"id": j["tid"], "status": tracking.STATUS_FAILED, "rc": 1, "summary": None,
                       "error": f"worker died: {type(exc).__name__}: {exc}", "run_dir": j["run_dir"]}

    def close(self) -> None:
        self.ex.shutdown(wait=True, cancel_futures=True)


class _RayEngine:
    def __init__(self, workers: int, address: Optional[str]):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise SweepError("--engine ray needs Ray: pip install 'ray[default]'") from None
        self.ray = ray
        root = str(tracking.ROOT)
        pp = os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
        env = {"env_vars": {"PYTHONPATH": pp, "RAY_USAGE_STATS_ENABLED": "0",
                            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}}
        self.started = not ray.is_initialized()
        if self.started:
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(include_dashboard=False, num_cpus=max(1, workers), runtime_env=env,
                         _node_ip_address="127.0.0.1", log_to_driver=False,
                         configure_logging=False)
        self.workers = workers
        self.remote = ray.remote(num_cpus=1, max_retries=0)(run_trial)

    def run(self, jobs: List[Dict[str, Any]]):
        ray = self.ray
        pending: Dict[Any, Dict[str, Any]] = {}
        queue = list(jobs)
        while queue or pending:
            while queue and len(pending) < self.workers:
                j = queue.pop(0)
                pending[self.remote.remote(**j)] = j
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                j = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as exc:
                    yield {"id": j["tid"], "status": tracking.STATUS_FAILED, "rc": 1, "summary": None,
                           "error": f"ray task failed: {type(exc).__name__}: {str(exc)[:300]}",
                           "run_dir": j["run_dir"]}

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


# --------------------------------------------------------------------------------------- CLI
def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


def _parse(argv: Sequence[str]) -> Dict[str, Any]:
    from .cli import ArgumentParser
    p = ArgumentParser(prog="drlab sweep", error_class=SweepError, prefix_errors=False, add_help=False)
    p.add_argument("-h", "--help", action="store_true")
    p.add_argument("spec", nargs="?")
    p.add_argument("--out")
    p.add_argument("--workers", type=_positive_int)
    p.add_argument("--engine", choices=("local", "ray"), default="local")
    p.add_argument("--address")
    p.add_argument("--plugin", dest="plugins", action="append", default=[])
    p.add_argument("--no-tensorboard", dest="tensorboard", action="store_false")
    a = vars(p.parse_args(list(argv)))
    if not a["help"]:
        if a["spec"] is None:
            raise SweepError(f"missing SPEC.yaml; {USAGE}")
        if a["out"] is None:
            raise SweepError(f"missing --out DIR; {USAGE}")
    return a


def _fmt_params(p: Dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def best_trial(trials: List[Dict[str, Any]], mode: str = "min") -> Optional[Dict[str, Any]]:
    done = [t for t in trials if t["status"] == "done" and t["metric"] is not None]
    if not done:
        return None
    return (min if mode == "min" else max)(done, key=lambda t: t["metric"])


def run_sweep(spec_path: Path, out: Path, workers: Optional[int] = None, engine: str = "local",
              address: Optional[str] = None, plugins: Sequence[str] = (),
              tensorboard: bool = True, log=print) -> int:
    """Validate (nothing written on bad input), then run/resume the sweep; returns exit code."""
    spec = load_spec(spec_path)
    registry.load_plugins(plugins)
    exp = registry.get_experiment(spec["experiment"])
    base = _overrides_list(spec.get("overrides"))
    metric = spec.get("metric") or {}
    metric_name, mode = metric.get("name"), metric.get("mode", "min")
    workers = int(workers or spec.get("workers") or 1)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: not a directory")
    if out.exists() and any(out.iterdir()) and not (out / "index.sqlite").exists():
        raise SweepError(f"--out {out}: exists, is not empty and holds no sweep (index.sqlite)")

    def make_trial(i: int, params: Dict[str, Any], tag: str = "") -> Dict[str, Any]:
        ovr = base + list(params.items())
        try:
            _, cfg_dict = cfgmod.load_experiment_config(exp, ovr)
        except ConfigError as e:
            raise SweepError(f"sweep spec {spec_path}: trial {_fmt_params(params) or '(base)'}: {e}") from None
        tid = trial_id({"experiment": exp.name, "config": cfg_dict}, tag)
        return {"id": tid, "idx": i, "params": params, "config": cfg_dict, "overrides": ovr,
                "run_dir": str(out / "trials" / tid)}

    use_optuna = spec.get("optuna") is not None
    trials = [] if use_optuna else [make_trial(i, p) for i, p in enumerate(expand(spec))]
    if use_optuna:
        opt = spec["optuna"]
        if not isinstance(opt, dict) or not isinstance(opt.get("space"), dict):
            raise SweepError("optuna: expected {n_trials: N, seed: S, space: {key: {dist: args}}}")
        dists = {k: _optuna_dist(k, v) for k, v in opt["space"].items()}
        make_trial(0, _sample(opt["space"], _random.Random(0), "optuna.space"))  # keys/types
        try:
            import optuna  # noqa: F401
        except ImportError:
            raise SweepError("optuna search needs optuna: pip install optuna") from None

    # ---- from here on we write into DIR
    out.mkdir(parents=True, exist_ok=True)
    lock = tracking.RunLock(out)
    lock.path = out / ".sweep.lock"
    try:
        lock.acquire()
    except tracking.RunDirError:
        raise SweepError(f"--out {out}: another sweep is running in this directory") from None
    try:
        index = Index(out / "index.sqlite")
        index.create()
        index.set_meta("spec", spec)
        index.set_meta("experiment", exp.name)
        index.set_meta("metric", metric)
        tracking.atomic_write_text(out / "sweep.yaml", yaml.safe_dump(spec, sort_keys=False))
        for t in trials:
            index.add(t)
        eng = _RayEngine(workers, address) if engine == "ray" else _LocalEngine(workers)
        t0 = time.time()

        def job(t: Dict[str, Any]) -> Dict[str, Any]:
            return {"index_path": str(index.path), "tid": t["id"], "experiment": exp.name,
                    "overrides": [list(o) for o in t["overrides"]], "run_dir": t["run_dir"],
                    "log_path": str(out / "logs" / f"{t['id']}.log"), "plugins": list(plugins),
                    "metric": metric_name, "tensorboard": tensorboard}

        def run_batch(batch: List[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
            results = {}
            for res in eng.run([job(t) for t in batch]):
                index.mark_result(res["id"], res, metric_name)
                results[res["id"]] = res
                row = next(r for r in index.trials() if r["id"] == res["id"])
                mv = f" {metric_name}={row['metric']:.5g}" if row.get("metric") is not None else ""
                log(f"sweep: trial {res['id']} {res['status']}{mv} "
                    f"{_fmt_params(row['params'] or {})}"
                    + (f" ({res['error']})" if res.get("error") else ""), flush=True)
            return results

        try:
            if use_optuna:
                _run_optuna(spec, exp, index, make_trial, run_batch, workers, metric_name, mode, log)
            else:
                rows = {r["id"]: r for r in index.trials()}
                todo = [t for t in trials if rows.get(t["id"], {}).get("status") != "done"]
                skipped = len(trials) - len(todo)
                log(f"sweep: {exp.name}: {len(trials)} trials, {skipped} done, {len(todo)} to run "
                    f"on {engine} with {workers} worker(s) -> {out}", flush=True)
                if todo:
                    run_batch(todo)
        finally:
            eng.close()
        rows = index.trials()
        n_done = sum(r["status"] == "done" for r in rows)
        log(f"sweep: {n_done}/{len(rows)} trials done in {time.time() - t0:.1f}s; index {out / 'index.sqlite'}")
        best = best_trial(rows, mode) if metric_name else None
        if best:
            log(f"sweep: best {best['id']} {metric_name}={best['metric']:.6g} "
                f"{_fmt_params(best['params'] or {})} ({best['run_dir']})")
        return 0 if n_done == len(rows) else 1
    finally:
        lock.release()


def _run_optuna(spec, exp, index, make_trial, run_batch, workers, metric_name, mode, log) -> None:
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    opt = spec["optuna"]
    dists = {k: _optuna_dist(k, v) for k, v in opt["space"].items()}
    n_trials = int(opt.get("n_trials", 8))
    study = optuna.create_study(direction="minimize" if mode == "min" else "maximize",
                                sampler=optuna.samplers.TPESampler(seed=int(opt.get("seed", 0))))
    rows = index.trials()
    for r in rows:  # replay finished trials into the study
        if r["status"] == "done" and r["metric"] is not None:
            study.add_trial(optuna.trial.create_trial(params=r["params"], distributions=dists,
                                                      value=r["metric"]))
    redo = [r for r in rows if r["status"] != "done"]
    log(f"sweep: {exp.name}: optuna {n_trials} trials, {len(rows) - len(redo)} done, "
        f"{len(redo)} to rerun", flush=True)
    if redo:
        trials = [make_trial(r["idx"], r["params"], tag=f"optuna{r['idx']}") for r in redo]
        res = run_batch(trials)
        for t in trials:
            r = res.get(t["id"])
            row = next(x for x in index.trials() if x["id"] == t["id"])
            if r and r["status"] == "done" and row["metric"] is not None:
                study.add_trial(optuna.trial.create_trial(params=t["params"], distributions=dists,
                                                          value=row["metric"]))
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
            row = next(x for x in index.trials() if x["id"] == t["id"])
            if row["status"] == "done" and row["metric"] is not None:
                study.tell(tr, row["metric"])
            else:
                study.tell(tr, state=optuna.trial.TrialState.FAIL)


def cli_sweep(argv: Sequence[str]) -> int:
    try:
        a = _parse(argv)
        if a.get("help"):
            print(USAGE)
            print(__doc__)
            return 0
        return run_sweep(Path(a["spec"]), Path(a["out"]), a["workers"], a["engine"], a["address"],
                         a["plugins"], a["tensorboard"])
    except DrlabInputError as exc:
        print(f"drlab sweep: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli_sweep(sys.argv[1:]))
