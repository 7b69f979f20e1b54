"""Atomic file writes: a temporary file in the same folder, fsync'ed, then renamed into place,
so a crash or a full disk never leaves a torn file under the final name. Every file drlab
writes for a user (run outputs, renders, meshes, indexes' exports) goes through here."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional, Sequence


def _umask() -> int:
    """The process's file-mode creation mask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def staging_dir(out) -> Path:
    """A new, empty temporary folder beside the output folder `out` (created with its parents),
    with the permissions a plain `mkdir` would give: `tempfile.mkdtemp` makes it 0700, which
    would leave a result that is moved into place unreadable to the user's group."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


@contextmanager
def staged_output(out, stale: Sequence[str] = ()) -> Iterator[Path]:
    """Yield a new folder beside the output folder `out` (`staging_dir`) to write a result
    into; on success the result takes `out`'s place: `out` itself when it does not exist, else
    each file is moved over the one of its name (the files of `out` matching a `stale` glob,
    an earlier result's, are removed first unless the new result has them). On error the
    folder is removed and `out` is as it was; an OS error (a full disk, a folder where a file
    of the result goes, a place that cannot hold folders) is a one-line `DrlabInputError`
    naming `out`."""
    from drlab.framework.errors import DrlabInputError

    out = Path(out)
    try:
        tmp = staging_dir(out)
    except OSError as exc:
        raise DrlabInputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        yield tmp
        if not out.exists():
            os.replace(tmp, out)
            return
        names = sorted(f.name for f in tmp.iterdir())
        blocked = [n for n in names if (out / n).exists() and not (out / n).is_file()]
        if blocked:
            raise DrlabInputError(f"--out {out}: {blocked[0]} there is not a file")
        for pattern in stale:
            for f in out.glob(pattern):
                if f.is_file() and not (tmp / f.name).exists():
                    f.unlink()
        for n in names:
            os.replace(tmp / n, out / n)
        tmp.rmdir()
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DrlabInputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix, so writers that pick a format from
    the extension still work); on success it replaces `path`, on error it is removed."""
    path = Path(path)
    if path.is_dir():  # os.replace would fail only after the whole file was written
        from drlab.framework.errors import DrlabInputError

        raise DrlabInputError(f"{path}: is a directory, where a file is to be written")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600, not what open() would have made
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically (fsync'ed before the rename)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    atomic_write_bytes(path, text.encode())


def unwritable_reason(path) -> Optional[str]:
    """Why the directory `path` could not be created or written into, or None when it can.

    Checks the nearest existing ancestor (or `path` itself): it must be a directory, writable
    and searchable. Cheap and side-effect free, so commands call it before writing anything."""
    p = Path(os.path.abspath(path))
    q = p
    while not os.path.lexists(q):
        q = q.parent
    if q.is_symlink() and not q.exists():
        return f"{q} is a broken symbolic link"
    if not q.is_dir():
        return f"{q} is not a directory" if q != p else "exists and is not a directory"
    if not os.access(q, os.W_OK | os.X_OK):
        return f"{q} is not writable" if q != p else "is not writable"
    try:  # the names still to be made must fit the file system (else ENAMETOOLONG mid-run)
        name_max = os.pathconf(q, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for part in p.relative_to(q).parts:
        if len(os.fsencode(part)) > name_max:
            return f"the name {part[:24]}... is longer than {name_max} bytes"
    return None


def out_path(path) -> Path:
    """The folder an output path names once its missing parents are made: `new/../done` with
    `new` missing is `done`. The OS resolves `..` only after `new` exists, so a check of the
    path as written found nothing there and a run then went into the existing (finished)
    folder; such a path is resolved first. Paths without `..` are kept as written."""
    p = Path(path)
    return Path(os.path.realpath(p)) if ".." in p.parts else p


def check_writable_dir(path, what: str = "--out") -> None:
    """Raise a one-line `DrlabInputError` naming `what` and `path` when `unwritable_reason`."""
    why = unwritable_reason(path)
    if why is not None:
        from drlab.framework.errors import DrlabInputError

        raise DrlabInputError(f"{what} {path}: {why}")


def check_output_dir(path, what: str = "--out", overwrite: bool = False, hint: str = "") -> bool:
    """Check an output folder before anything is written: new or empty, creatable and writable.
    A folder holding files is refused (one-line `DrlabInputError`, `hint` appended, e.g. "add
    --overwrite to replace an earlier render there") unless `overwrite`; returns True when it
    holds files (the caller then replaces its own earlier result there), False otherwise."""
    from drlab.framework.errors import DrlabInputError

    p = out_path(path)
    if p.exists() and not p.is_dir():
        raise DrlabInputError(f"{what} {p}: exists and is not a directory")
    check_writable_dir(p, what)
    if not (p.is_dir() and any(p.iterdir())):
        return False
    if not overwrite:
        raise DrlabInputError(
            f"{what} {p}: exists and is not empty" + (f" ({hint})" if hint else "")
        )
    return True
