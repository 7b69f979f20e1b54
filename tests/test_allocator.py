"""`framework.allocator`: large blocks come back from glibc's heap without new page faults."""

import json
import os
import subprocess
import sys

import pytest

from drlab.framework import allocator

# a child process: import drlab (which sets the policy), then run five rounds of the kind of
# work a LeGO step does (32 MB tensors combined into new 32-64 MB ones, then freed) and count
# the minor page faults of each round after the first
CHILD = """
import drlab, json, resource, torch
x = torch.ones(8 * 1024 * 1024)
def round_faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    y = x * 2.0
    z = y - x
    w = torch.cat([y, z])
    assert float(w.sum()) == 3.0 * x.numel()
    del y, z, w
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
round_faults()
print(json.dumps({"faults": [round_faults() for _ in range(5)]}))
"""

PAGES = 128 * 1024 * 1024 // 4096  # pages written in one round (y, z: 32 MB; w: 64 MB)


def _faults(policy: str) -> list:
    env = dict(os.environ, DRLAB_MALLOC=policy)
    out = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])["faults"]


@pytest.mark.skipif(not allocator.glibc_version(), reason="the policy is glibc's mallopt")
def test_large_blocks_are_reused_without_page_faults():
    kept, system = _faults("heap"), _faults("system")
    # glibc's own policy maps every block anew: a fault per page written, every round
    assert min(system) > 0.9 * PAGES, system
    # kept in the heap, freed blocks are handed out again with their pages mapped (glibc's
    # aligned allocations leave some rounds a block short: measured 0-50 % of the pages)
    assert sum(kept) < 0.5 * sum(system), (kept, system)


def test_system_policy_is_left_alone(monkeypatch):
    monkeypatch.setenv("DRLAB_MALLOC", "system")
    assert allocator.keep_large_blocks() is False
