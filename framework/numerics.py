"""CPU numerics pinned to one code path, so the same config gives the same numbers on any x86-64
machine with AVX2.

Why: torch's CPU kernels (MKL's GEMMs, oneDNN's convolutions, ATen's vectorised loops) and
numpy's OpenBLAS each pick their code path from the CPU they find. The sums inside a matmul or a
convolution then run in another order on another CPU type, the last bit of a result changes, and
a trained network (the wrinkles regressor and generator, LeGO's D_S) or a fit started from one
ends up elsewhere. Measured on the project's AMD EPYC machine: the generator's output and the
regressor's predictions change bit-wise with MKL's code path, and the same wrinkles run gave a
texture loss of 0.0467 there against 0.042 on an earlier machine with identical code.

Pinned (each only when not set by the user, so an explicit setting wins):

- ``MKL_CBWR=COMPATIBLE``: MKL's conditional numerical reproducibility on the branch Intel
  documents to give the same results on Intel and compatible (AMD) CPUs.
- ``ATEN_CPU_CAPABILITY=avx2``: ATen's vectorised loops at AVX2 even where AVX-512 exists.
- ``ONEDNN_MAX_CPU_ISA=AVX2``: oneDNN's convolution kernels no wider than AVX2.
- ``OPENBLAS_CORETYPE=Haswell``: numpy's OpenBLAS on its AVX2 (Haswell) kernels, the ones it
  already picks on AMD Zen.

All of them are read once, when each library starts, so `pin` must run before torch and numpy
are imported: ``import drlab`` does it (drlab/__init__.py). Dr.Jit's own kernels are not
affected (they are compiled for the host CPU; drlab's fits run them on one thread, see
`render.backend.render_threads`). Machines without AVX2 (and non-x86 ones) are left as they are.

The thread count matters too: MKL's reproducibility holds for a fixed number of threads, and
ATen splits a reduction between its threads. So torch runs on `torch_threads()` threads (2, or
``DRLAB_TORCH_THREADS``) whatever the core count, while Dr.Jit's renders use every core; more
torch threads are faster on a big machine but give other last bits.

Measured on the AMD machine: MKL's default path gives other bits than any reproducibility
branch; its AVX2 branch is not taken on AMD (MKL_VERBOSE reports ``CNR:AUTO``), so only
``COMPATIBLE`` (SSE2 without the approximate rcpps/rsqrtps, whose results differ between
vendors) is documented to agree between Intel and AMD; it cost LeGO's step nothing measurable
(0.73 s against 0.71-0.77 s with MKL's default path). oneDNN (torch's CPU convolutions) has no
such mode: capping its ISA at AVX2 gives both vendors the same kernels. Not verified across
vendors here (one machine type).
"""

from __future__ import annotations

import os
import platform

#: environment variable -> value, applied by `pin` on x86-64 CPUs with AVX2 and FMA
PINS = {
    "MKL_CBWR": "COMPATIBLE",
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "OPENBLAS_CORETYPE": "Haswell",
}


def cpu_has_avx2() -> bool:
    """True on an x86-64 Linux CPU that lists avx2 and fma in /proc/cpuinfo."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        pass
    return False


def pin() -> None:
    """Set `PINS` in the environment (user settings kept) when the CPU has AVX2."""
    if cpu_has_avx2():
        for key, value in PINS.items():
            os.environ.setdefault(key, value)


TORCH_THREADS = 2  # torch's intra-op threads unless DRLAB_TORCH_THREADS says otherwise


def torch_threads() -> int:
    """torch's intra-op thread count for drlab's work: ``DRLAB_TORCH_THREADS`` or 2, never
    the machine's core count (see the module docstring)."""
    env = os.environ.get("DRLAB_TORCH_THREADS")
    return max(1, int(env)) if env else TORCH_THREADS


def signature(threads: bool = True) -> dict:
    """The numerics settings in effect ({variable: value or None}, and torch's thread count
    unless `threads` is False: for work that sets its own), for cache keys of trained networks
    and for `drlab doctor` / a run's env.json."""
    out = {key: os.environ.get(key) for key in PINS}
    return {**out, "torch_threads": torch_threads()} if threads else out
