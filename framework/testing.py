"""Low-resolution golden-image tests for users' own render code (a pytest plugin).

Enable it in a `conftest.py` with ``pytest_plugins = ["drlab.framework.testing"]``; then

    def test_my_scene(golden):
        img = render_my_scene(res=32)                 # (H, W[, C]) float array or tensor
        golden.check("my_scene_front", img, atol=0.02)

compares against `<test dir>/goldens/my_scene_front.exr` (a name may hold `/` for subfolders,
never `..` or an absolute path). Run pytest with `--update-goldens` (or DRLAB_UPDATE_GOLDENS=1)
to (re)write goldens instead; a missing golden fails with a message that says how to create it.

Tolerances (Monte Carlo noise: compare at low resolution with enough spp):

- `atol`: bound on the MEAN absolute error over all pixels and channels (not numpy's
  element-wise `atol`);
- a pixel is "bad" when its error in any channel exceeds ``pixel_tol + rtol * |golden|``;
  `max_bad_fraction` bounds the fraction of bad pixels (0: none may be off).

An image with NaN or inf values always fails (and is never written as a golden). A failure
names the worst pixel, the box holding the bad pixels and, under pytest, where the rendered
image and the per-pixel error were written (`<basetemp>/golden_failures/`).

Gradient checks: `directional_derivatives(loss, n, eps)` gives the AD and central-FD
derivatives of a scalar loss of n parameters (render with a fixed seed inside `loss`, so both
sides of a difference see the same samples), and `gradient_agreement(ad, fd)` their
least-squares slope (scale errors show here, not in a correlation), correlation and worst
direction; drlab's own render tests assert slope within 0.1 of 1.

End-to-end checks of a plugin or config: `run_drlab(["run", "my_exp", "--out", d])` runs the
`drlab` command line of this Python in a subprocess and returns its exit code and output.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Optional

import numpy as np

from drlab.framework.imaging.files import read_exr, write_exr

_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"", "0", "false", "no", "off"}
_INDEXED = re.compile(r"C(\d+)$")


@dataclass
class GoldenResult:
    """Error statistics of one comparison (`worst`: (y, x, channel) of the largest error;
    `bad_box`: (y0, y1, x0, x1), inclusive, around the bad pixels, or None)."""

    mean_abs_error: float
    bad_fraction: float
    max_abs_error: float
    n_bad: int = 0
    worst: tuple = ()
    bad_box: Optional[tuple] = None


def env_update() -> bool:
    """DRLAB_UPDATE_GOLDENS as a boolean (1/true/yes/on, 0/false/no/off/empty)."""
    raw = os.environ.get("DRLAB_UPDATE_GOLDENS", "0").strip().lower()
    if raw not in _TRUE | _FALSE:
        raise ValueError(f"DRLAB_UPDATE_GOLDENS={raw!r}: use 1 or 0")
    return raw in _TRUE


def as_image(image) -> np.ndarray:
    """An (H, W) or (H, W, C) array or tensor (any real dtype, with grad, on any device) as a
    float32 (H, W, C) array; ValueError for anything else."""
    if hasattr(image, "detach"):
        image = image.detach().cpu()
        image = (image.float() if image.is_floating_point() else image).numpy()
    a = np.asarray(image)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise ValueError(f"a golden image must be real numbers, got dtype {a.dtype}")
    a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"a golden image must be (H, W) or (H, W, C), got shape {a.shape}")
    return a


def nonfinite_message(a: np.ndarray) -> Optional[str]:
    """None when every value is finite, else how many are NaN / inf and where the first is."""
    bad = ~np.isfinite(a)
    if not bad.any():
        return None
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    return (
        f"{int(np.isnan(a).sum())} NaN and {int(np.isinf(a).sum())} inf values "
        f"(first at (y, x, c) = {first})"
    )


def golden_path(directory, name: str) -> Path:
    """`directory/name.exr`; ValueError for a name that is empty or would leave `directory`."""
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"golden name must be a non-empty string, got {name!r}")
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if name.startswith(("/", "\\")) or ".." in parts or re.match(r"^[A-Za-z]:", name):
        raise ValueError(f"golden name {name!r} must stay inside the goldens folder (no '..')")
    return Path(directory).joinpath(*parts[:-1], parts[-1] + ".exr")


def channel_names(c: int) -> Optional[list[str]]:
    """EXR channel names: Y / RGB / RGBA for 1, 3, 4 channels, else C0, C1, ..."""
    return None if c in (1, 3, 4) else [f"C{i}" for i in range(c)]


def read_golden(path) -> np.ndarray:
    """A golden as (H, W, C) float32, `C<i>` channels in index order (EXR files list their
    channels alphabetically, so C10 would come before C2)."""
    gold, names = read_exr(path)
    idx = [_INDEXED.match(n) for n in names]
    if names and all(idx):
        gold = gold[..., np.argsort([int(m.group(1)) for m in idx])]
    return gold


def _bad_box(bad: np.ndarray) -> Optional[tuple]:
    """(y0, y1, x0, x1), inclusive, around the True pixels of an (H, W) map, or None."""
    if not bad.any():
        return None
    ys, xs = np.nonzero(bad)
    return int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max())


def compare_images(image, golden, pixel_tol: float = 0.1, rtol: float = 0.0) -> GoldenResult:
    """Error statistics between two (H, W[, C]) images of the same shape; a pixel is bad when
    its error in any channel exceeds ``pixel_tol + rtol * |golden|`` (NaN counts as bad)."""
    a, b = as_image(image), as_image(golden)
    if a.shape != b.shape:
        raise AssertionError(f"image shape {a.shape} differs from golden shape {b.shape}")
    err = np.abs(a.astype(np.float64) - b)
    over = ~(err <= pixel_tol + rtol * np.abs(b))  # NaN errors are over
    bad = over.any(-1)
    safe = np.where(np.isfinite(err), err, np.inf)
    worst = tuple(int(i) for i in np.unravel_index(int(np.argmax(safe)), err.shape))
    return GoldenResult(
        float(err.mean()), float(bad.mean()), float(err.max()), int(bad.sum()), worst, _bad_box(bad)
    )


def _write_failure(failure_dir, name: str, a: np.ndarray, gold: np.ndarray) -> str:
    """Write the rendered image and |image - golden| under `failure_dir`; the message part."""
    if failure_dir is None:
        return ""
    actual = golden_path(failure_dir, name + ".actual")
    diff = golden_path(failure_dir, name + ".diff")
    try:
        write_exr(actual, a, channel_names(a.shape[2]))
        if gold is not None:
            write_exr(diff, np.abs(a - gold), channel_names(a.shape[2]))
            return f"; rendered image: {actual}, |error|: {diff}"
    except OSError as e:
        return f"; (could not write the failure images: {e})"
    return f"; rendered image: {actual}"


def _update(name: str, a: np.ndarray, path: Path) -> GoldenResult:
    """Write `a` as the golden at `path` (refusing NaN / inf)."""
    msg = nonfinite_message(a)
    if msg:
        raise AssertionError(f"{name}: refusing to write a golden with {msg}")
    try:
        write_exr(path, a, channel_names(a.shape[2]))
    except OSError as e:
        raise AssertionError(f"{name}: cannot write golden {path}: {e}") from e
    return GoldenResult(0.0, 0.0, 0.0)


def _failure_message(name, res, path, atol, pixel_tol, rtol, max_bad_fraction) -> str:
    """One line: what was off, by how much, and where."""
    tol = f"{pixel_tol}" + (f" + {rtol} * |golden|" if rtol else "")
    where = ""
    if res.bad_box is not None:
        y0, y1, x0, x1 = res.bad_box
        where = f" in rows {y0}-{y1}, columns {x0}-{x1}"
    y, x, c = res.worst
    return (
        f"{name}: mean |error| {res.mean_abs_error:.4g} (atol {atol}); {res.n_bad} pixels "
        f"({100 * res.bad_fraction:.2f}%) off by > {tol}{where} (max_bad_fraction "
        f"{100 * max_bad_fraction:.2f}%); max |error| {res.max_abs_error:.4g} at (y, x, c) = "
        f"({y}, {x}, {c}); golden {path}; rerun with --update-goldens if the change is intended"
    )


def _check_tolerances(**tols: float) -> None:
    """A `ValueError` naming the first tolerance that is not a finite number >= 0, or a
    `max_bad_fraction` above 1 (a NaN tolerance failed every image, a negative one every
    image too, and a fraction of 2 passed any)."""
    for k, v in tols.items():
        try:
            ok = math.isfinite(float(v)) and float(v) >= 0
        except (TypeError, ValueError):
            ok = False
        if not ok or (k == "max_bad_fraction" and float(v) > 1):
            want = "in [0, 1]" if k == "max_bad_fraction" else "a finite number >= 0"
            raise ValueError(f"golden check: {k}={v!r} must be {want}")


def check_golden(
    name: str,
    image,
    golden_dir,
    atol: float = 0.01,
    pixel_tol: float = 0.1,
    max_bad_fraction: float = 0.02,
    update: Optional[bool] = None,
    rtol: float = 0.0,
    failure_dir=None,
) -> GoldenResult:
    """Compare `image` with `golden_dir/name.exr` (or write it when updating); AssertionError
    when they differ, when `image` has NaN / inf values, or when its shape differs. With
    `failure_dir`, a failure also writes the rendered image and its error there."""
    __tracebackhide__ = True
    _check_tolerances(atol=atol, pixel_tol=pixel_tol, rtol=rtol, max_bad_fraction=max_bad_fraction)
    path = golden_path(golden_dir, name)
    update = env_update() if update is None else update
    a = as_image(image)
    if update:
        return _update(name, a, path)
    if not path.exists():
        raise AssertionError(
            f"golden {path} does not exist: run pytest with --update-goldens "
            "(or DRLAB_UPDATE_GOLDENS=1) to create it"
        )
    try:
        gold = read_golden(path)
    except Exception as exc:  # not an EXR, truncated: say so, and how to write it again
        raise AssertionError(
            f"golden {path} cannot be read ({type(exc).__name__}: {exc}): rerun pytest with "
            "--update-goldens to write it again"
        ) from None
    msg = nonfinite_message(a)
    if msg:
        files = _write_failure(failure_dir, name, a, None)
        raise AssertionError(f"{name}: the image has {msg}; golden {path}{files}")
    if a.shape != gold.shape:
        files = _write_failure(failure_dir, name, a, None)
        raise AssertionError(
            f"{name}: image shape {a.shape} differs from golden shape {gold.shape} ({path}); "
            f"rerun with --update-goldens if the new size is intended{files}"
        )
    res = compare_images(a, gold, pixel_tol, rtol)
    if not (res.mean_abs_error <= atol and res.bad_fraction <= max_bad_fraction):
        files = _write_failure(failure_dir, name, a, gold)
        raise AssertionError(
            _failure_message(name, res, path, atol, pixel_tol, rtol, max_bad_fraction) + files
        )
    return res


class Golden:
    """The `golden` fixture: `golden.check(name, image, **tolerances)`, each name once a test.

    `written` (shared by the session, path -> test id) catches two tests that write the same
    golden under --update-goldens (the golden would depend on the test order)."""

    def __init__(self, directory: Path, update: bool, failure_dir=None, written=None, test=""):
        self.directory, self.update = Path(directory), update
        self.failure_dir, self.test = failure_dir, test
        self.written = {} if written is None else written
        self._names: set[Path] = set()

    def check(self, name: str, image, **kw) -> GoldenResult:
        """`check_golden` against this test folder's goldens (see the module docstring)."""
        __tracebackhide__ = True
        path = golden_path(self.directory, name)
        if path in self._names:
            raise ValueError(
                f"golden {name!r} checked twice in one test: give each check its own name"
            )
        self._names.add(path)
        if self.update and self.written.get(path, self.test) != self.test:
            raise ValueError(
                f"golden {name!r} is also written by {self.written[path]}: give each test "
                "(and each parameter of a parametrised test) its own golden name"
            )
        kw.setdefault("failure_dir", self.failure_dir)
        res = check_golden(name, image, self.directory, update=self.update, **kw)
        if self.update:
            self.written[path] = self.test
        return res


def pytest_addoption(parser):
    parser.addoption(
        "--update-goldens",
        action="store_true",
        default=False,
        help="rewrite drlab golden images instead of comparing against them",
    )


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Under --update-goldens, list the goldens this run wrote."""
    written = getattr(config, "_drlab_goldens_written", None)
    if written:
        terminalreporter.write_line(f"drlab: wrote {len(written)} golden(s):")
        for path in sorted(written, key=str):
            terminalreporter.write_line(f"  {path}")


try:
    import pytest

    @pytest.fixture
    def golden(request, tmp_path_factory) -> Golden:
        """Golden images beside the test file, in `goldens/`."""
        config = request.config
        update = config.getoption("--update-goldens") or env_update()
        if not hasattr(config, "_drlab_goldens_written"):
            config._drlab_goldens_written = {}
        return Golden(
            Path(request.path).parent / "goldens",
            update,
            failure_dir=tmp_path_factory.getbasetemp() / "golden_failures",
            written=config._drlab_goldens_written,
            test=request.node.nodeid,
        )
except ImportError:  # pytest is a test-only dependency
    pass


# ------------------------------------------------------------------------- gradient checks
def directional_derivatives(loss, n: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """AD and central finite-difference derivatives of `loss` at theta = 0 along each of the n
    coordinates. loss: (n,) float64 torch tensor -> scalar tensor (deform or set the inputs
    from theta, render with a FIXED seed); eps: the FD step in theta's units. Returns
    (ad (n,), fd (n,)) as float64 arrays; costs one backward and 2 n forward evaluations.
    A `ValueError` for eps that is not a positive finite number, a loss that is not a scalar
    tensor, or one whose graph does not reach theta (rendering the undeformed vertices, a
    .detach() or a float() on the way)."""
    import torch

    try:
        ok = math.isfinite(float(eps)) and float(eps) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(
            f"directional_derivatives: eps must be a positive finite number, got {eps!r}"
        )
    th = torch.zeros(n, dtype=torch.float64, requires_grad=True)
    value = loss(th)
    if not isinstance(value, torch.Tensor) or value.numel() != 1:
        raise ValueError(
            "directional_derivatives: loss(theta) must return a scalar tensor, got "
            f"{type(value).__name__}{tuple(value.shape) if isinstance(value, torch.Tensor) else ''}"
        )
    if not value.requires_grad:
        raise ValueError(
            "directional_derivatives: loss(theta) does not depend on theta (its graph does not "
            "reach it: the inputs were not built from theta, or were detached on the way)"
        )
    value.backward()
    ad = (th.grad if th.grad is not None else torch.zeros(n)).detach().double().numpy().copy()
    fd = np.zeros(n)
    with torch.no_grad():
        for j in range(n):
            e = torch.zeros(n, dtype=torch.float64)
            e[j] = eps
            fd[j] = (float(loss(e)) - float(loss(-e))) / (2 * eps)
    return ad, fd


def gradient_agreement(ad, fd) -> tuple[float, float, float]:
    """(least-squares slope of AD on FD, their correlation, the worst |AD - FD| / rms(FD)) over
    directional derivatives ad, fd (k,); a slope away from 1 is a scale error, which a
    correlation alone does not show.

    The correlation is uncentred (the cosine of the angle between the two k-vectors): it is
    defined for any k >= 1 and is 1 only when AD is a positive multiple of FD; Pearson's
    centred one is undefined for k = 1, +-1 for any two points and NaN for equal derivatives.
    A `ValueError` when FD is all zero (no direction moved the loss: a larger eps or other
    directions are needed) or either holds NaN / inf."""
    ad, fd = np.asarray(ad, np.float64).ravel(), np.asarray(fd, np.float64).ravel()
    if ad.shape != fd.shape or len(ad) == 0:
        raise ValueError(
            f"gradient_agreement: ad {ad.shape} and fd {fd.shape} must be (k,), k >= 1"
        )
    if not (np.isfinite(ad).all() and np.isfinite(fd).all()):
        raise ValueError(f"gradient_agreement: non-finite derivatives (ad {ad}, fd {fd})")
    if not (fd != 0).any():
        raise ValueError(
            "gradient_agreement: every finite difference is 0 (the loss did not change along "
            "any direction): use a larger eps or directions that move what the loss sees"
        )
    slope = float(ad @ fd / (fd @ fd))
    corr = float(ad @ fd / max(np.linalg.norm(ad) * np.linalg.norm(fd), 1e-300))
    worst = float(np.abs(ad - fd).max() / np.sqrt(np.mean(fd**2)))
    return slope, corr, worst


# ------------------------------------------------------------------------- the command line
def drlab_main(args) -> int:
    """`drlab ARGS` through the CLI's `main()` in this process, for tests of refusals and small
    commands: no interpreter start (a refusal takes ~0.1 s, against ~3 s with `run_drlab`).
    Returns the exit code; the output goes to this process's stdout / stderr (pytest's `capsys`
    reads it). The SIGPIPE disposition `main()` sets is put back. A plugin loaded this way
    stays registered in this process: give plugins to `run_drlab`."""
    import signal

    from drlab.framework.cli.main import main

    saved = signal.getsignal(signal.SIGPIPE)
    try:
        return main([str(a) for a in args])
    finally:
        signal.signal(signal.SIGPIPE, saved)


def run_drlab(args, cwd=None, env=None, timeout: float = 180) -> subprocess.CompletedProcess:
    """`python -m drlab ARGS` with this interpreter (the drlab it imports, not whichever
    `drlab` is first on PATH), text output captured. args: strings or paths; cwd: the working
    directory (None: the caller's); env: variables set on top of os.environ; timeout in s.
    Returns the CompletedProcess (returncode, stdout, stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "drlab", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
