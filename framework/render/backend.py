"""Mitsuba/Dr.Jit backend selection.

`init()` is idempotent and must run before `drjit` is imported anywhere: it points Dr.Jit at
the newest libLLVM >= 17 (15 aborts on `fminimum`, 14 is refused), picks the variant
(`cuda_ad_rgb` when a CUDA GPU works, else `llvm_ad_rgb`; `DRLAB_VARIANT` overrides) and sets
Dr.Jit's and torch's thread counts to the same number so the two pools do not oversubscribe.
The Mitsuba variant is the only global state drlab keeps.

Importing this module sets ``OMP_WAIT_POLICY=PASSIVE`` (unless set) for torch's OpenMP runtime:
its worker threads otherwise spin after every parallel region and starve Dr.Jit's thread pool
when the renderer alternates small torch ops with Dr.Jit kernels (measured on 2 cores under load:
a 10-view render + backward took 4.5 s/step with spinning workers, 0.35 s without). The policy is
read when torch loads its OpenMP library, so it only takes effect when drlab's render modules are
imported before torch; otherwise `torch_single_thread` keeps the renderer's own torch work off
the OpenMP pool.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass
from typing import Optional

from drlab.framework.errors import DrlabInputError

# torch loaded its OpenMP runtime before drlab could make its workers passive
_OMP_SPINS = "torch" in sys.modules and os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE"
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

MIN_LLVM = 17
_LLVM_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
)


class BackendError(DrlabInputError):
    """No usable rendering backend (missing libLLVM, unknown variant...)."""


@dataclass(frozen=True)
class BackendInfo:
    variant: str
    llvm_path: Optional[str]
    llvm_version: Optional[int]
    threads: int
    gpu: Optional[str]


_INFO: Optional[BackendInfo] = None


def _llvm_major(path: str) -> Optional[int]:
    # libLLVM-19.so, libLLVM-19.so.1, libLLVM.so.19.1 (Debian's real file name)
    m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(path))
    return int(m.group(1)) if m else None


def find_libllvm(min_version: int = MIN_LLVM) -> tuple[str, int]:
    """Newest libLLVM shared library with major version >= `min_version`.

    Honours an existing `DRJIT_LIBLLVM_PATH` when it exists. Raises `BackendError` naming the
    Debian package to install when none is found.
    """
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.exists(env):
        return env, _llvm_major(env) or 0
    found = []
    for pattern in _LLVM_GLOBS:
        for path in glob.glob(pattern):
            v = _llvm_major(path)
            if v is not None and v >= min_version and os.path.isfile(path):
                found.append((v, len(path), path))
    if not found:
        raise BackendError(
            f"no libLLVM >= {min_version} found (Mitsuba's CPU backend needs it): "
            "install it with `apt-get install -y libllvm19`"
        )
    v, _, path = max(found)
    return path, v


def cuda_gpu() -> Optional[str]:
    """Name of the first NVIDIA GPU reported by nvidia-smi, or None."""
    if not shutil.which("nvidia-smi"):
        return None
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    line = out.stdout.strip().splitlines()
    return line[0] if out.returncode == 0 and line else None


def default_threads() -> int:
    env = os.environ.get("DRLAB_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS
        return max(1, os.cpu_count() or 1)


def init(variant: Optional[str] = None, threads: Optional[int] = None) -> BackendInfo:
    """Select the Mitsuba variant once per process and return what was chosen."""
    global _INFO
    if _INFO is not None:
        return _INFO
    gpu = cuda_gpu()
    variant = (
        variant or os.environ.get("DRLAB_VARIANT") or ("cuda_ad_rgb" if gpu else "llvm_ad_rgb")
    )
    llvm_path = llvm_version = None
    if variant.startswith("llvm") or not gpu:
        llvm_path, llvm_version = find_libllvm()
        os.environ["DRJIT_LIBLLVM_PATH"] = llvm_path
    threads = threads or default_threads()
    import drjit as dr  # noqa: E402  (after DRJIT_LIBLLVM_PATH)
    import mitsuba as mi

    if variant not in mi.variants():
        raise BackendError(f"Mitsuba variant {variant!r} is not available; have {mi.variants()}")
    try:
        mi.set_variant(variant)
    except Exception as exc:  # e.g. a CUDA driver that does not work
        if os.environ.get("DRLAB_VARIANT"):
            raise BackendError(f"DRLAB_VARIANT={variant}: {exc}") from None
        llvm_path, llvm_version = find_libllvm()
        os.environ["DRJIT_LIBLLVM_PATH"] = llvm_path
        variant = "llvm_ad_rgb"
        mi.set_variant(variant)
    from drlab.framework.numerics import pin_torch

    if variant.startswith("llvm"):
        _pin_llvm_target()
    dr.set_thread_count(threads)
    pin_torch(cuda=variant.startswith("cuda"))  # threads, deterministic scatters (numerics.py)
    _INFO = BackendInfo(variant, llvm_path, llvm_version, threads, gpu)
    return _INFO


def _pin_llvm_target() -> None:
    """One kernel target for Dr.Jit's LLVM backend on every AVX2 machine (numerics.py); a
    warning when the library does not let it be set."""
    from drlab.framework.numerics import pin_drjit_llvm

    why = pin_drjit_llvm()
    if why:
        warnings.warn(f"drlab: Dr.Jit's LLVM target not pinned: {why}", stacklevel=3)


def drjit_only():
    """The `drjit` module for array kernels that need no Mitsuba (e.g. ARAP's rotation fit):
    libLLVM located first (when `init` has not run), Dr.Jit's thread count and LLVM kernel
    target as `init` sets them, no variant chosen (a later `init` still works). Raises
    `BackendError` without libLLVM."""
    if _INFO is None and "drjit" not in sys.modules:
        if not os.environ.get("DRJIT_LIBLLVM_PATH"):
            os.environ["DRJIT_LIBLLVM_PATH"] = find_libllvm()[0]
        import drjit as dr

        dr.set_thread_count(default_threads())
        if dr.has_backend(dr.JitBackend.LLVM):  # starts the LLVM backend, which the pin needs
            _pin_llvm_target()
    import drjit as dr

    return dr


@contextlib.contextmanager
def torch_single_thread():
    """Run the renderer's torch work on one thread when torch's OpenMP workers spin (torch was
    imported before drlab's render modules without ``OMP_WAIT_POLICY=PASSIVE``); a no-op
    otherwise and on the GPU."""
    import torch

    n = torch.get_num_threads()
    if not _OMP_SPINS or n == 1 or torch_device() != "cpu":
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@contextlib.contextmanager
def render_threads(n: Optional[int]):
    """Run Dr.Jit's CPU kernels on `n` threads inside the block (None: unchanged). With one
    thread its kernels are bit-reproducible: with several, the samples a pixel accumulates
    and the gradients scattered into a texture or vertex buffer are added in the order the
    threads happen to finish, so two runs differ in the 7th digit, which an optimiser can
    amplify. No effect on the GPU variant (its atomics are not ordered either)."""
    info = init()
    import drjit as dr

    if n is None or info.variant.startswith("cuda"):
        yield
        return
    old = dr.thread_count()
    dr.set_thread_count(int(n))
    try:
        yield
    finally:
        dr.set_thread_count(old)


def sync() -> None:
    """Wait until the queued Dr.Jit and torch work is done (on the CPU variants the work is done
    by the time a value is read; on CUDA a timer stopped without this charges the queued kernels
    to whatever is timed next). For benches: call before reading a clock."""
    import torch

    if init().variant.startswith("cuda"):
        import drjit as dr

        dr.sync_thread()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def torch_device() -> "str":
    """Device for torch tensors that go to the renderer ('cuda' with the CUDA variant)."""
    return "cuda" if init().variant.startswith("cuda") else "cpu"


def geometry_variant() -> Optional[str]:
    """The variant in which drlab's own ray casts build their Mitsuba scenes: the `*_ad_mono`
    sibling of the current variant (`llvm_ad_mono` beside `llvm_ad_rgb`), or None when the
    current variant is that one or it is not installed.

    Why: Mitsuba keeps one registry of shapes per variant, and every shape in the current
    variant's registry takes part in the virtual calls of its integrators. A scene of another
    variant stays out of them, whatever it holds (measured: five shapegroup casters in the
    current variant made a `prb_projective` render 2.5x slower; in the sibling, 0.72 s against
    the 0.79 s of five plain meshes in the current variant).
    Its Float, Point3f and the other Dr.Jit arrays are the current variant's own types; only
    Mitsuba's structs (`Ray3f`) are the sibling's."""
    current = init().variant
    import mitsuba as mi

    sibling = current.split("_")[0] + "_ad_mono"
    return sibling if sibling != current and sibling in mi.variants() else None


def mitsuba():
    """The `mitsuba` module with the variant set."""
    init()
    import mitsuba as mi

    return mi


def array_xf(like):
    """The dynamic-size array of Floats of `like`'s Dr.Jit variant (drjit.llvm.ad.ArrayXf or
    drjit.cuda.ad.ArrayXf): the type packet loads and stores go through."""
    import importlib

    return importlib.import_module(type(like).__module__).ArrayXf
