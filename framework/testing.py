"""Low-resolution golden-image tests for users' own render code (a pytest plugin).

Enable it in a `conftest.py` with ``pytest_plugins = ["drlab.framework.testing"]``; then

    def test_my_scene(golden):
        img = render_my_scene(res=32)                 # (H, W, C) float array or tensor
        golden.check("my_scene_front", img, atol=0.02)

compares against `<test dir>/goldens/my_scene_front.exr`. Run pytest with `--update-goldens`
(or DRLAB_UPDATE_GOLDENS=1) to (re)write goldens instead; a missing golden fails with a message
that says how to create it. Monte Carlo noise: compare at low resolution with enough spp, use a
tolerance on the mean absolute error (`atol`) and on the fraction of pixels off by more than
`pixel_tol` (`max_bad_fraction`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from drlab.framework.imaging.files import read_exr, write_exr


@dataclass
class GoldenResult:
    mean_abs_error: float
    bad_fraction: float
    max_abs_error: float


def compare_images(image, golden, pixel_tol: float = 0.1) -> GoldenResult:
    """Error statistics between two (H, W, C) float images of the same shape."""
    a = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image, np.float32)
    b = np.asarray(golden, np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape != b.shape:
        raise AssertionError(f"image shape {a.shape} differs from golden shape {b.shape}")
    err = np.abs(a - b)
    return GoldenResult(
        float(err.mean()), float((err.max(-1) > pixel_tol).mean()), float(err.max())
    )


def check_golden(
    name: str,
    image,
    golden_dir,
    atol: float = 0.01,
    pixel_tol: float = 0.1,
    max_bad_fraction: float = 0.02,
    update: Optional[bool] = None,
) -> GoldenResult:
    """Compare `image` with `golden_dir/name.exr` (or write it when updating); AssertionError
    when they differ."""
    golden_dir = Path(golden_dir)
    path = golden_dir / f"{name}.exr"
    update = bool(int(os.environ.get("DRLAB_UPDATE_GOLDENS", "0"))) if update is None else update
    a = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image, np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if update:
        golden_dir.mkdir(parents=True, exist_ok=True)
        write_exr(
            path, a, [f"C{i}" for i in range(a.shape[2])] if a.shape[2] not in (1, 3, 4) else None
        )
        return GoldenResult(0.0, 0.0, 0.0)
    if not path.exists():
        raise AssertionError(
            f"golden {path} does not exist: run pytest with --update-goldens to create it"
        )
    gold, _ = read_exr(path)
    res = compare_images(a, gold, pixel_tol)
    if res.mean_abs_error > atol or res.bad_fraction > max_bad_fraction:
        raise AssertionError(
            f"{name}: mean |error| {res.mean_abs_error:.4f} (tolerance {atol}), "
            f"{100 * res.bad_fraction:.1f}% "
            f"of pixels off by > {pixel_tol} (tolerance {100 * max_bad_fraction:.1f}%) vs {path}"
        )
    return res


class Golden:
    """The `golden` fixture: `golden.check(name, image, **tolerances)`."""

    def __init__(self, directory: Path, update: bool):
        self.directory, self.update = Path(directory), update

    def check(self, name: str, image, **kw) -> GoldenResult:
        return check_golden(name, image, self.directory, update=self.update, **kw)


def pytest_addoption(parser):
    parser.addoption(
        "--update-goldens",
        action="store_true",
        default=False,
        help="rewrite drlab golden images instead of comparing against them",
    )


try:
    import pytest

    @pytest.fixture
    def golden(request) -> Golden:
        update = request.config.getoption("--update-goldens") or bool(
            int(os.environ.get("DRLAB_UPDATE_GOLDENS", "0"))
        )
        return Golden(Path(request.fspath).parent / "goldens", update)
except ImportError:  # pytest is a test-only dependency
    pass
