"""Shared pytest set-up: drlab's golden-image plugin and the backend (initialised once)."""

import os

os.environ.setdefault("DRLAB_THREADS", "2")
# before anything imports torch: its OpenMP workers must not spin between parallel regions,
# or they starve Dr.Jit's threads (see framework/render/backend.py)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import pytest  # noqa: E402

import drlab  # noqa: E402, F401  (pins the CPU numerics before torch or numpy start)

pytest_plugins = ["drlab.framework.testing"]


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a test module (small tensors on a shared 2-core machine
    gain nothing from two), restored after. Use: ``pytestmark =
    pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
