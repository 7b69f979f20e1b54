"""Shared pytest set-up: drlab's golden-image plugin and the backend (initialised once)."""

import os

os.environ.setdefault("DRLAB_THREADS", "2")
# before anything imports torch: its OpenMP workers must not spin between parallel regions,
# or they starve Dr.Jit's threads (see framework/render/backend.py)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
pytest_plugins = ["drlab.framework.testing"]
