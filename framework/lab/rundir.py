"""Run directories: their status file, their lock, and env.json (what the run ran on).

Layout of a run directory::

    config.yaml      resolved config (what the run used)
    run.json         experiment name, argv, overrides, start time
    env.json         versions, Mitsuba variant, git revision, host
    status           first line running | done | failed; for failed the error follows
    metrics.jsonl    one JSON object per logged step (``{"step": 12, "loss/total": ...}``)
    summary.json     the dict the experiment returned
    images/NAME.exr  float32 linear, plus images/NAME.png sRGB preview
    meshes/NAME.ply  (or .obj)
    checkpoints/step_00000123.pt   atomic writes; the newest `keep` are kept
    tb/              TensorBoard event files (unless disabled)
    .lock            flock held while a process runs in the directory
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import importlib.metadata
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, Optional

from drlab.framework.atomic import atomic_write_text
from drlab.framework.errors import DrlabInputError

STATUS_RUNNING, STATUS_DONE, STATUS_FAILED = "running", "done", "failed"
#: how reports show a 'running' run that no process runs (never written to a status file)
STATUS_STOPPED = "stopped"
#: the source checkout (for env.json's git revision)
ROOT = Path(__file__).resolve().parents[2]


class RunDirError(DrlabInputError):
    """A run directory that cannot be used (already holds a run, in use, not a run...)."""


def write_status(run_dir: Path, state: str, error: Optional[str] = None) -> None:
    text = state + "\n" + (error.rstrip() + "\n" if error else "")
    atomic_write_text(Path(run_dir) / "status", text)


def read_status(run_dir: Path) -> tuple:
    """(state, error or None); state is None when there is no status file."""
    try:
        lines = (Path(run_dir) / "status").read_bytes().decode("utf-8", "replace").splitlines()
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
        return None, None
    if not lines:
        return None, None
    return lines[0].strip(), ("\n".join(lines[1:]).strip() or None)


def is_run_dir(path: Path) -> bool:
    p = Path(path)
    return (p / "config.yaml").is_file() and (p / "run.json").is_file()


class RunLock:
    """Exclusive flock on ``DIR/.lock`` while a process runs in DIR (released when it dies)."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / ".lock"
        self.fd = None

    def acquire(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                pid = os.read(fd, 32).decode().strip()
            finally:
                os.close(fd)
            raise RunDirError(f"run directory {self.path.parent} is in use by process {pid or '?'}")
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None


def lock_held(run_dir: Path) -> bool:
    """Whether a live process holds ``DIR/.lock`` (a run in progress), tested without creating
    or changing any file; False when there is no lock file (a killed run's flock is released
    with its process, so a 'running' status with an unheld lock is a run that died)."""
    try:
        fd = os.open(Path(run_dir) / ".lock", os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # (closing drops the shared lock it may have taken)
    return False


def live_status(run_dir: Path) -> tuple:
    """`read_status`, with a 'running' status whose lock no process holds read as
    ``("stopped", why)``: the run was killed (or its machine went down) mid-way."""
    state, err = read_status(run_dir)
    if state == STATUS_RUNNING and not lock_held(run_dir):
        why = (
            "the status file says running, but no process holds its lock: the run was "
            f"stopped mid-way; continue it with drlab run --resume {run_dir}"
        )
        return STATUS_STOPPED, why
    return state, err


def _version(dist: str) -> Optional[str]:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_revision(root: Path = ROOT) -> Dict[str, Any]:
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return {"revision": None}
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None}


def environment() -> Dict[str, Any]:
    try:
        from drlab.framework.render import backend

        info = backend._INFO
    except Exception:  # pragma: no cover
        info = None
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpus": os.cpu_count(),
        "versions": {
            d: _version(d)
            for d in (
                "drlab",
                "torch",
                "mitsuba",
                "drjit",
                "numpy",
                "omegaconf",
                "trimesh",
                "openexr",
                "colour-science",
                "tensorboard",
                "ray",
                "optuna",
            )
        },
        "variant": info.variant if info else os.environ.get("DRLAB_VARIANT"),
        "backend_initialised": info is not None,
        "threads": info.threads if info else None,
        "numerics": _numerics_signature(),
        "drjit_llvm_target": _drjit_target(info),
        "torch_deterministic": _torch_deterministic(),
        "git": git_revision(),
        "time": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def _drjit_target(info) -> Optional[list]:
    """[cpu, lanes] of Dr.Jit's LLVM kernels (None before the backend starts or on the GPU)."""
    if info is None or not info.variant.startswith("llvm"):
        return None
    from drlab.framework.numerics import drjit_llvm_target

    t = drjit_llvm_target()
    return list(t) if t else None


def _torch_deterministic() -> Optional[bool]:
    """Whether torch runs its deterministic algorithms (`numerics.pin_torch`); None when
    torch is not imported."""
    import sys

    torch = sys.modules.get("torch")
    return bool(torch.are_deterministic_algorithms_enabled()) if torch else None


def _numerics_signature() -> dict:
    """The pinned CPU code paths and torch's thread count (`framework.numerics`)."""
    from drlab.framework.numerics import signature

    return signature()
