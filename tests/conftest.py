"""Shared pytest set-up: drlab's golden-image plugin and the backend (initialised once)."""

import os

os.environ.setdefault("DRLAB_THREADS", "2")
pytest_plugins = ["drlab.framework.testing"]
