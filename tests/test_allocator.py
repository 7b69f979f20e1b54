"""`framework.allocator`: large blocks come back from glibc's heap without new page faults."""

import json
import os
import subprocess
import sys

import pytest

from drlab.framework import allocator

# a child process: import drlab (which sets the policy), then run rounds of the kind of work a
# LeGO step does (33 MB tensors combined into new ones, then freed) and count the minor page
# faults of each round once the heap has settled (after five rounds). 33 MB is above glibc's
# largest mmap threshold (32 MB), so glibc's own policy maps every such block anew; the two
# blocks of a round (66 MB) stay well below `allocator.TRIM_BYTES` (128 MB), so freeing them
# cannot return the heap's top to the kernel whatever else lies in the heap. (A round of 128 MB,
# exactly the trim threshold, was trimmed every round on a CI machine and mapped anew.)
CHILD = """
import drlab, json, resource, torch
x = torch.ones(BLOCK // 4)
def round_faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    y = x * 2.0
    z = y - x
    assert float(z.sum()) == x.numel()
    del y, z
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
for _ in range(5):
    round_faults()
print(json.dumps({"faults": [round_faults() for _ in range(5)]}))
"""

BLOCK = 33 << 20  # bytes of one tensor
PAGES = 2 * BLOCK // 4096  # pages written in one round (y, z)
assert 2 * BLOCK < allocator.TRIM_BYTES // 1.5


def _faults(policy: str) -> list:
    env = dict(os.environ, DRLAB_MALLOC=policy)
    out = subprocess.run(
        [sys.executable, "-c", CHILD.replace("BLOCK", str(BLOCK))],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])["faults"]


@pytest.mark.skipif(not allocator.glibc_version(), reason="the policy is glibc's mallopt")
def test_large_blocks_are_reused_without_page_faults():
    kept, system = _faults("heap"), _faults("system")
    # glibc's own policy maps every block anew: a fault per page written, every round
    assert min(system) > 0.9 * PAGES, system
    # kept in the heap, freed blocks are handed out again with their pages mapped: most rounds
    # map nothing (glibc's aligned allocations now and then leave a round a block short:
    # measured 0-20 % of the pages over five rounds)
    assert min(kept) < 0.1 * PAGES, kept
    assert sum(kept) < 0.5 * sum(system), (kept, system)


def test_system_policy_is_left_alone(monkeypatch):
    monkeypatch.setenv("DRLAB_MALLOC", "system")
    assert allocator.keep_large_blocks() is False
