"""The C allocator's policy for large blocks: kept in the process heap instead of mapped anew.

Why: glibc's malloc serves every block above its mmap threshold (at most 32 MB) with a fresh
``mmap`` and unmaps it on free. A LeGO step allocates and frees dozens of such blocks (the
embedding rows of three meshes are 41 MB, each difference of two embeddings 14 MB, their
gradients as much), so every step the kernel hands out and zeroes fresh pages and every first
write to them takes a page fault. Measured on the project's 2-core machine (`drlab bench lego
--steps 9`, three runs each, alternating, one session): 0.356-0.361 s a step with glibc's
policy, 0.276-0.319 s with large blocks kept in the heap (3.5-4.0x one render-bench step ->
3.1-3.2x; the render bench itself unchanged, its blocks belonging to Dr.Jit's own allocator).

`keep_large_blocks` (called by ``import drlab``) therefore tells glibc, through ``mallopt``:

- ``M_MMAP_MAX = 0``: no block is served by ``mmap``, all come from the heap and are reused
  there after ``free``;
- ``M_TRIM_THRESHOLD = TRIM_BYTES``: up to that much free memory at the top of the heap stays
  mapped instead of being returned to the kernel at every free (it still is beyond that).

Only where and how memory is obtained changes, never a value computed. The cost is that a
process keeps up to `TRIM_BYTES` of freed memory (and whatever fragmentation leaves below the
top of the heap); `drlab bench lego --memory-steps` measures the RSS over a run.
``DRLAB_MALLOC=system`` keeps glibc's own policy (set it before ``import drlab``). Other C
libraries (musl, macOS) are left as they are.
"""

from __future__ import annotations

import ctypes
import os

#: glibc's mallopt parameter numbers (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4

#: free memory at the top of the heap kept mapped (bytes; measured on a LeGO step at 128 px: 128 MB
#: keeps its page faults at ~4 a step and its RSS at 1.3 GB, glibc's peak for the same step)
TRIM_BYTES = 1 << 27


def glibc_version() -> str:
    """'glibc 2.36' where the process runs on glibc, else ''."""
    try:
        v = os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (ValueError, OSError, AttributeError):
        return ""
    return v if v.startswith("glibc") else ""


def wanted() -> bool:
    """Whether `keep_large_blocks` applies its policy here: glibc, and ``DRLAB_MALLOC`` is not
    ``system``."""
    return bool(glibc_version()) and os.environ.get("DRLAB_MALLOC", "").lower() != "system"


def describe() -> str:
    """One line for ``drlab doctor``: the policy in effect (as ``import drlab`` set it)."""
    if wanted():
        return (
            f"{glibc_version()}: large blocks kept in the heap (DRLAB_MALLOC=system: glibc's own)"
        )
    return f"{glibc_version() or 'not glibc'}: the C library's own policy"


def keep_large_blocks() -> bool:
    """Serve large blocks from glibc's heap (no ``mmap`` per block; see the module doc).

    Returns True when the policy was applied; False on a C library other than glibc, or when
    ``DRLAB_MALLOC=system`` asks for glibc's own."""
    if not wanted():
        return False
    try:
        # the process's own symbols (glibc's among them): no library search at import time
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # mallopt returns 1 on success, 0 on a value it refuses
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
