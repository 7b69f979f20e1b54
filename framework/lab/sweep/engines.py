"""Where trials run: `LocalEngine` (a pool of spawned worker processes that die with the sweep)
or `RayEngine` (Ray tasks on a cluster, or a local Ray on 127.0.0.1). Each runs `run_trial`."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from drlab.framework.errors import DrlabInputError
from drlab.framework.lab.rundir import STATUS_DONE, STATUS_FAILED, is_run_dir
from drlab.framework.lab.sweep.index import Index
from drlab.framework.lab.sweep.spec import SweepError


def worker_init() -> None:
    """Die with the sweep process (Linux PR_SET_PDEATHSIG) so a killed sweep leaves no orphans."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def ray_worker_note() -> str:
    """`` ray worker ID`` when this process is a Ray worker (the trial logs say where each trial
    ran; the Ray engine's test checks it), else an empty string."""
    import sys

    ray = sys.modules.get("ray")
    try:
        if ray is not None and ray.is_initialized():
            return f" ray worker {ray.get_runtime_context().get_worker_id()}"
    except Exception:
        pass
    return ""


def run_trial(
    index_path: str,
    tid: str,
    experiment: str,
    overrides: List[Any],
    run_dir: str,
    log_path: str,
    plugins: Sequence[str] = (),
    metric: Optional[str] = None,
    tensorboard: bool = True,
) -> Dict[str, Any]:
    """Run one trial (in a worker process): `drlab run` logic with output to `log_path`."""
    from drlab.framework.lab import runner

    idx = Index(Path(index_path))
    idx.mark_running(tid, os.getpid())
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    rd = Path(run_dir)
    if rd.exists() and not is_run_dir(rd):  # killed before its run.json was written
        shutil.rmtree(rd, ignore_errors=True)
    with (
        open(log_path, "a") as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        print(
            f"=== trial {tid} pid {os.getpid()} {time.strftime('%Y-%m-%d %H:%M:%S')}"
            f"{ray_worker_note()}",
            flush=True,
        )
        try:
            p = runner.prepare(
                experiment,
                [tuple(o) for o in overrides],
                rd,
                None,
                plugins=plugins,
                tensorboard=tensorboard,
                argv=[experiment],
                auto_resume=True,
            )
            res = runner.execute(p, progress=False)
        except DrlabInputError as exc:
            res = {
                "status": STATUS_FAILED,
                "rc": 2,
                "summary": None,
                "error": f"{type(exc).__name__}: {exc}",
                "run_dir": run_dir,
            }
        print(f"=== trial {tid}: {res['status']} {res.get('error') or ''}", flush=True)
    idx.mark_result(tid, res, metric)
    res["id"] = tid
    return res


def _failed(job: Dict[str, Any], error: str) -> Dict[str, Any]:
    """The result of a job whose worker did not report one."""
    return {
        "id": job["tid"],
        "status": STATUS_FAILED,
        "rc": 1,
        "summary": None,
        "error": error,
        "run_dir": job["run_dir"],
    }


def _killed_pids(procs: Optional[Dict[int, Any]]) -> Optional[set]:
    """The pids of a broken pool's workers that a signal other than the pool's own SIGTERM
    ended (the one that broke it: SIGKILL, SIGSEGV...); None when the pool does not say."""
    import signal

    if not procs:
        return None
    return {
        pid
        for pid, proc in procs.items()
        if proc.exitcode is not None and proc.exitcode < 0 and proc.exitcode != -signal.SIGTERM
    }


def _died_in(row: Optional[Dict[str, Any]], killed: Optional[set]) -> bool:
    """Whether the trial of index `row` was running in a worker that was killed (when the
    pool does not say which worker, every trial still 'running' is taken for it)."""
    if row is None or row.get("status") != "running":
        return False
    return killed is None or row.get("pid") in killed


def _rows_of(jobs: List[Dict[str, Any]]) -> List[Optional[Dict[str, Any]]]:
    """The index rows of `jobs` (None for one the index does not hold)."""
    if not jobs:
        return []
    rows = {r["id"]: r for r in Index(Path(jobs[0]["index_path"])).trials()}
    return [rows.get(j["tid"]) for j in jobs]


# ----------------------------------------------------------------------------------- engines
class LocalEngine:
    def __init__(self, workers: int):
        self.workers = workers
        self.ex = self._pool()

    def _pool(self) -> ProcessPoolExecutor:
        """Spawned (not forked: torch/OpenMP state) workers, reused across trials, so torch is
        imported once per worker; every trial seeds itself."""
        import multiprocessing as mp

        return ProcessPoolExecutor(
            max_workers=self.workers, mp_context=mp.get_context("spawn"), initializer=worker_init
        )

    def run(self, jobs: List[Dict[str, Any]]):
        """Yield each job's result. A worker that dies (SIGKILL, the OOM killer, a segfault)
        breaks the whole pool: only the trial it was running fails ("worker died"); the
        others, never started or stopped by the pool's shutdown, run again in a new pool."""
        queue = list(jobs)
        for _ in range(len(jobs) + 1):  # each broken pool fails at least one trial
            if not queue:
                return
            futs = {self.ex.submit(run_trial, **j): j for j in queue}
            procs = getattr(self.ex, "_processes", None)  # pid -> Process, kept after a break
            queue = []
            broken = []
            for f in as_completed(futs):
                try:
                    yield f.result()
                except BrokenProcessPool:
                    broken.append(futs[f])
                except Exception as exc:  # (a result that could not be sent back)
                    yield _failed(futs[f], f"worker died: {type(exc).__name__}: {exc}")
            if not broken:
                return
            self.ex.shutdown(wait=True, cancel_futures=True)
            self.ex = self._pool()
            killed = _killed_pids(procs)
            for j, row in zip(broken, _rows_of(broken)):
                if _died_in(row, killed):
                    yield _failed(
                        j,
                        "worker died: its process was killed (SIGKILL, out of "
                        "memory or a crash) while running this trial",
                    )
                elif row is not None and row.get("status") == STATUS_DONE:  # result lost
                    yield dict(
                        _failed(j, ""),
                        status=STATUS_DONE,
                        rc=0,
                        error=None,
                        summary=row.get("metrics") or {},
                    )
                else:  # not started, or stopped when the pool shut down: run it again
                    queue.append(j)
        for j in queue:
            yield _failed(j, "worker died: the process pool kept breaking")

    def close(self) -> None:
        self.ex.shutdown(wait=True, cancel_futures=True)

    def abort(self) -> None:
        """The sweep was interrupted (SIGINT/SIGTERM): kill the workers rather than wait for
        their trials (`close` would), as their PR_SET_PDEATHSIG does when the sweep is killed;
        the trials stay 'running' in the index and the next run resumes them."""
        import signal

        # the pool's threads then write to the dead workers' pipes: with SIGPIPE at its
        # default (drlab's CLI sets it, for `| head`) that would kill the sweep with 141
        # instead of letting it end with its own exit code; ignored, it is an EPIPE error
        # the pool handles
        old = None
        with contextlib.suppress(ValueError, AttributeError):  # (not the main thread; Windows)
            old = signal.signal(signal.SIGPIPE, signal.SIG_IGN)
        try:
            for proc in list((getattr(self.ex, "_processes", None) or {}).values()):
                with contextlib.suppress(Exception):
                    proc.kill()
            self.ex.shutdown(wait=True, cancel_futures=True)
        finally:
            if old is not None:
                signal.signal(signal.SIGPIPE, old)


class RayEngine:
    def __init__(self, workers: int, address: Optional[str]):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise SweepError("--engine ray needs Ray: pip install 'drlab[ray]'") from None
        self.ray = ray
        env = {
            "env_vars": {
                "RAY_USAGE_STATS_ENABLED": "0",
                "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
            }
        }
        self.started = not ray.is_initialized()
        if self.started:
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(
                    include_dashboard=False,
                    num_cpus=max(1, workers),
                    runtime_env=env,
                    _node_ip_address="127.0.0.1",
                    log_to_driver=False,
                    configure_logging=False,
                )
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
                    yield {
                        "id": j["tid"],
                        "status": STATUS_FAILED,
                        "rc": 1,
                        "summary": None,
                        "error": f"ray task failed: {type(exc).__name__}: {str(exc)[:300]}",
                        "run_dir": j["run_dir"],
                    }

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()

    def abort(self) -> None:
        """Interrupted: as `close` (a local Ray takes its tasks down with it)."""
        self.close()
