"""Image files: float32 OpenEXR for data, 8-bit PNG for previews (`imaging.previews`).

Channel conventions (also used by `drlab render`): single-channel images are written as `Y`,
3-channel ones as `R, G, B`, other channel counts need explicit `channels` names.
Writes are atomic (`framework.atomic`), so a crash never leaves a half-written image.
"""

from __future__ import annotations

import gc
import os
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.atomic import atomic_path


def as_hwc(array) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {a.shape}")
    return a


def default_channels(c: int) -> list[str]:
    if c == 1:
        return ["Y"]
    if c == 3:
        return ["R", "G", "B"]
    if c == 4:
        return ["R", "G", "B", "A"]
    raise ValueError(f"{c}-channel image needs explicit channel names")


def write_exr(path, array, channels: Optional[Sequence[str]] = None) -> Path:
    """Write an (H, W[, C]) float image as a float32 EXR (ZIP compression). Returns the path."""
    import OpenEXR

    a = as_hwc(array)
    names = list(channels) if channels is not None else default_channels(a.shape[2])
    if len(names) != a.shape[2]:
        raise ValueError(f"{len(names)} channel names for a {a.shape[2]}-channel image")
    path = Path(path)
    data = {n: np.ascontiguousarray(a[..., i]) for i, n in enumerate(names)}
    with atomic_path(path) as tmp:
        OpenEXR.File(
            {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, data
        ).write(str(tmp))
    return path


def _flush_c_stdio() -> None:
    """fflush(NULL): C's (and C++'s synced) stdout and stderr buffers, written out now."""
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no libc symbols: nothing to flush this way
        pass


def quiet_exr_read(path, fn, *args):
    """`fn(*args)` (an OpenEXR read of `path`) with what C code writes to file descriptors 1 and
    2 captured: OpenEXR prints its own lines for a bad file besides raising (a warning on
    stdout, its error on stderr), so a one-line error became three. On success the captured
    text is passed on as it came; on failure a `RuntimeError` with one line: OpenEXR's own
    error (it names the cause: a truncated file's bad chunk), else the exception's."""
    import io

    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    py = sys.stdout, sys.stderr  # the binding writes some lines through these (PySys_Write*)
    failed = None
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
        try:
            try:
                return fn(*args)
            except (RuntimeError, OSError, ValueError, TypeError) as exc:
                failed = (str(exc).splitlines() or [type(exc).__name__])[0]
            gc.collect()  # OpenEXR's objects, freed with the exception, print as they go
        finally:
            _flush_c_stdio()  # C's and C++'s buffers, into the files
            said_py = (sys.stdout.getvalue(), sys.stderr.getvalue())
            sys.stdout, sys.stderr = py
            for fd, dup in saved.items():
                os.dup2(dup, fd)
                os.close(dup)
            text = {}
            for fd, f, extra in ((1, out, said_py[0]), (2, err, said_py[1])):
                f.seek(0)
                text[fd] = f.read().decode("utf-8", "replace") + extra
            if failed is None:
                sys.stdout.write(text[1])
                sys.stderr.write(text[2])
    lines = [ln.strip() for ln in (text[2] + text[1]).splitlines() if ln.strip()]
    said = next((ln for ln in lines if "EXR_ERR" in ln), None)
    if said is None:
        raise RuntimeError(failed)
    # (OpenEXR names the file itself)
    raise RuntimeError("corrupt or truncated EXR: " + said.split(f"{path}: ", 1)[-1])


def read_exr(path, channels: Optional[Sequence[str]] = None) -> tuple[np.ndarray, list[str]]:
    """Read an EXR: (H, W, C) float32 array and its channel names.

    Without `channels`, the order is Y, or R,G,B(,A) when present, else the file's order. A file
    OpenEXR cannot read is a `RuntimeError` of one line naming it (`quiet_exr_read`).
    """
    try:
        return quiet_exr_read(path, _read_exr, path, channels)
    except RuntimeError as exc:
        raise RuntimeError(f"{path}: {exc}") from None


def _read_exr(path, channels: Optional[Sequence[str]]) -> tuple[np.ndarray, list[str]]:
    import OpenEXR

    f = OpenEXR.File(str(path), separate_channels=True)  # else R,G,B come back merged as "RGB"
    chans = f.channels()
    if channels is None:
        names = list(chans)
        for pref in (["R", "G", "B", "A"], ["R", "G", "B"], ["Y"]):
            if set(pref) == set(names):
                names = pref
                break
    else:
        names = list(channels)
    planes = []
    for n in names:
        px = np.asarray(chans[n].pixels, dtype=np.float32)
        planes.append(px if px.ndim == 2 else px[..., 0])
    return np.stack(planes, -1), names


def write_png(path, rgb8: np.ndarray) -> Path:
    """Write a uint8 (H, W, 3|4) array as PNG (atomically)."""
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(rgb8, np.uint8)).save(tmp, format="PNG")
    return path


def write_png_preview(path, array, kind: str = "linear") -> Path:
    """sRGB PNG preview of a float image (see `imaging.previews.preview` for the pass kinds)."""
    from drlab.framework.imaging.previews import preview

    return write_png(path, preview(array, kind))


def write_image(stem, image, kind: str = "linear") -> tuple[Path, Path]:
    """``stem.exr`` (float32 linear data) and ``stem.png`` (sRGB preview); returns both paths."""
    stem = Path(stem)
    exr, png = stem.with_name(stem.name + ".exr"), stem.with_name(stem.name + ".png")
    write_exr(exr, image)
    write_png_preview(png, image, kind)
    return exr, png
