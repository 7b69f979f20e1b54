"""Run directories and the logging back-ends behind `RunContext`.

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

Every write that a crash could tear is atomic (temp file + ``os.replace``); metrics lines are
flushed and fsync'ed at checkpoints, and a torn last line is dropped when resuming.
"""
from __future__ import annotations

import datetime as _dt
import fcntl
import importlib.metadata
import json
import math
import os
import platform
import random
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .errors import DrlabInputError

STATUS_RUNNING, STATUS_DONE, STATUS_FAILED = "running", "done", "failed"
ROOT = Path(__file__).resolve().parent.parent


class RunDirError(DrlabInputError):
    """A run directory that cannot be used (already holds a run, in use, not a run...)."""


# ----------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else str(x)
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu()
        return _jsonable(x.item() if x.numel() == 1 else x.tolist())
    if isinstance(x, np.ndarray):
        return _jsonable(x.item() if x.size == 1 else x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, Path):
        return str(x)
    return str(x)


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def read_json(path: Path, default: Any = None) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return default


# ------------------------------------------------------------------------------------ status
def write_status(run_dir: Path, state: str, error: Optional[str] = None) -> None:
    text = state + "\n" + (error.rstrip() + "\n" if error else "")
    atomic_write_text(Path(run_dir) / "status", text)


def read_status(run_dir: Path) -> tuple:
    """(state, error or None); state is None when there is no status file."""
    try:
        lines = (Path(run_dir) / "status").read_text().splitlines()
    except FileNotFoundError:
        return None, None
    if not lines:
        return None, None
    return lines[0].strip(), ("\n".join(lines[1:]).strip() or None)


def is_run_dir(path: Path) -> bool:
    p = Path(path)
    return (p / "config.yaml").exists() and (p / "run.json").exists()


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


# ----------------------------------------------------------------------------------- env.json
def _version(dist: str) -> Optional[str]:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_revision(root: Path = ROOT) -> Dict[str, Any]:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10)
        if rev.returncode != 0:
            return {"revision": None}
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
        return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None}


def environment() -> Dict[str, Any]:
    try:
        from . import backend
        info = backend._INFO
    except Exception:  # pragma: no cover
        info = None
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpus": os.cpu_count(),
        "versions": {d: _version(d) for d in
                     ("drlab", "torch", "mitsuba", "drjit", "numpy", "omegaconf", "trimesh",
                      "openexr", "colour-science", "tensorboard", "ray", "optuna")},
        "variant": info.variant if info else os.environ.get("DRLAB_VARIANT"),
        "backend_initialised": info is not None,
        "threads": info.threads if info else None,
        "git": git_revision(),
        "time": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


# ------------------------------------------------------------------------------------- images
def _to_numpy(a: Any) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"image must be HxW or HxWxC with C in 1..4, got shape {a.shape}")
    return a


def _fallback_write_exr(path: Path, img: np.ndarray, channels: Optional[Sequence[str]] = None) -> None:
    import OpenEXR
    c = img.shape[2]
    names = list(channels) if channels else {1: ["Y"], 2: ["Y", "A"], 3: ["R", "G", "B"],
                                             4: ["R", "G", "B", "A"]}[c]
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if names == ["R", "G", "B"]:
        chans = {"RGB": np.ascontiguousarray(img)}
    elif names == ["R", "G", "B", "A"]:
        chans = {"RGBA": np.ascontiguousarray(img)}
    else:
        chans = {n: np.ascontiguousarray(img[:, :, i]) for i, n in enumerate(names)}
    OpenEXR.File(hdr, chans).write(str(path))


def srgb_preview(img: np.ndarray) -> np.ndarray:
    """Linear float HxWxC -> uint8 sRGB (colour-science's sRGB encoding; alpha kept linear)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    img = np.nan_to_num(img, nan=0.0, posinf=1.0, neginf=0.0)
    rgb = img[:, :, :3] if img.shape[2] >= 3 else np.repeat(img[:, :, :1], 3, axis=2)
    enc = colour.cctf_encoding(np.clip(rgb, 0.0, 1.0), function="sRGB")
    if img.shape[2] in (2, 4):
        enc = np.concatenate([enc, np.clip(img[:, :, -1:], 0, 1)], axis=2)
    return (np.clip(enc, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def _fallback_write_png(path: Path, img: np.ndarray) -> None:
    from PIL import Image
    arr = srgb_preview(img)
    Image.fromarray(arr, "RGBA" if arr.shape[2] == 4 else "RGB").save(path)


def write_image(stem: Path, image: Any) -> tuple:
    """Write ``stem.exr`` (float32 linear) and ``stem.png`` (sRGB preview); returns both paths."""
    img = _to_numpy(image)
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    exr, png = stem.with_suffix(".exr"), stem.with_suffix(".png")
    try:
        from . import imageio as _io  # the lead's module, when present
        write_exr, write_png = _io.write_exr, _io.write_png_preview
    except (ImportError, AttributeError):
        write_exr, write_png = _fallback_write_exr, _fallback_write_png
    tmp_exr = exr.with_name(f".{exr.stem}.tmp.exr")
    tmp_png = png.with_name(f".{png.stem}.tmp.png")
    write_exr(tmp_exr, img)
    write_png(tmp_png, img)
    os.replace(tmp_exr, exr)
    os.replace(tmp_png, png)
    return exr, png


def write_mesh(path: Path, vertices: Any, faces: Any) -> Path:
    import trimesh
    v = vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else np.asarray(vertices)
    f = faces.detach().cpu().numpy() if hasattr(faces, "detach") else np.asarray(faces)
    mesh = trimesh.Trimesh(vertices=np.asarray(v, dtype=np.float64), faces=np.asarray(f, dtype=np.int64),
                           process=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = mesh.export(file_type=path.suffix.lstrip(".") or "ply")
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
    return path


# ------------------------------------------------------------------------------------ metrics
def read_metrics(run_dir: Path) -> List[dict]:
    """All complete records of ``metrics.jsonl`` (a torn last line is skipped)."""
    out = []
    try:
        with open(Path(run_dir) / "metrics.jsonl") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    break
    except FileNotFoundError:
        pass
    return out


def truncate_metrics(run_dir: Path, last_step: int) -> int:
    """Keep only records with ``step <= last_step`` (atomically); returns how many were kept."""
    keep = [r for r in read_metrics(run_dir) if int(r.get("step", -1)) <= last_step]
    atomic_write_text(Path(run_dir) / "metrics.jsonl",
                      "".join(json.dumps(r) + "\n" for r in keep))
    return len(keep)


class MetricsLog:
    """Appends one JSON object per step; calls for the same step are merged into one record."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.f = open(self.path, "a")
        self.pending: Optional[dict] = None

    def log(self, step: int, values: Dict[str, Any]) -> None:
        if self.pending is not None and self.pending["step"] != step:
            self.flush()
        if self.pending is None:
            self.pending = {"step": int(step), "time": round(time.time(), 3)}
        self.pending.update({str(k): _jsonable(v) for k, v in values.items()})

    def flush(self, sync: bool = False) -> None:
        if self.pending is not None:
            self.f.write(json.dumps(self.pending) + "\n")
            self.pending = None
        self.f.flush()
        if sync:
            os.fsync(self.f.fileno())

    def close(self) -> None:
        if not self.f.closed:
            self.flush(sync=True)
            self.f.close()


class TensorBoardLog:
    def __init__(self, log_dir: Path, purge_step: Optional[int] = None):
        from torch.utils.tensorboard import SummaryWriter
        self.w = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step, flush_secs=10)

    def scalars(self, step: int, values: Dict[str, float]) -> None:
        for k, v in values.items():
            try:
                self.w.add_scalar(k, float(v), step)
            except (TypeError, ValueError):
                pass

    def image(self, name: str, png: np.ndarray, step: int) -> None:
        self.w.add_image(name, png, step, dataformats="HWC")

    def flush(self) -> None:
        self.w.flush()

    def close(self) -> None:
        self.w.close()


# -------------------------------------------------------------------------------- checkpoints
def rng_states() -> Dict[str, Any]:
    import torch
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "random": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_states(st: Dict[str, Any]) -> None:
    import torch
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["random"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def checkpoint_path(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{int(step):08d}.pt"


def list_checkpoints(run_dir: Path) -> List[tuple]:
    """[(step, path)] sorted by step."""
    d = Path(run_dir) / "checkpoints"
    out = []
    for p in d.glob("step_*.pt") if d.exists() else []:
        try:
            out.append((int(p.stem.split("_")[1]), p))
        except (IndexError, ValueError):
            continue
    return sorted(out)


def save_checkpoint(run_dir: Path, step: int, state: Dict[str, Any], keep: int = 2) -> Path:
    import io
    import torch
    buf = io.BytesIO()
    torch.save({"step": int(step), "state": state, "rng": rng_states(),
                "time": time.time()}, buf)
    path = checkpoint_path(run_dir, step)
    atomic_write_bytes(path, buf.getvalue())
    if keep > 0:
        for _, old in list_checkpoints(run_dir)[:-keep]:
            try:
                old.unlink()
            except FileNotFoundError:
                pass
    return path


def load_latest_checkpoint(run_dir: Path) -> Optional[dict]:
    """The newest readable checkpoint ``{"step", "state", "rng"}``, or None."""
    import torch
    for step, path in reversed(list_checkpoints(run_dir)):
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception:  # a torn file cannot exist (atomic writes) but be tolerant anyway
            continue
    return None
