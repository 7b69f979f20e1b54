"""The `drlab` command line.

    drlab doctor
    drlab render MESH --rig front|orbit:N|hierarchical --passes normals,mask --res 64 --out DIR
    drlab bench NAME --json FILE [...]
    drlab run EXPERIMENT [...] --out DIR      drlab sweep SPEC.yaml --out DIR
    drlab fit wrinkles IMAGE [IMAGE ...] --lights LIGHTS.json --out DIR
    drlab wrinkles lights IMAGE [IMAGE ...] --rig RIG.json --out DIR
    drlab report DIR                          drlab demo [--out DIR]
    drlab face sample --n N --seed S [--expressions K] --out DIR
    drlab lego apply RUN_DIR MESH [MESH ...] --out DIR
    drlab lego prefer [--styles zoo] --out FILE.json
    drlab --version                           drlab COMMAND --help

Bad input (a missing file, an unknown pass, a wrong config key...) prints ONE line on stderr,
``drlab COMMAND: problem``, and exits with code 2, writing nothing. Interrupted: exit 130
(SIGINT) or 143 (SIGTERM), after the command's cleanup ran (no temporary folder is left).
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
import threading
import warnings
from typing import Callable, Optional, Sequence

from drlab.framework.errors import DrlabInputError

# command -> (module, function); modules are imported only when their command runs
COMMANDS: dict[str, tuple[str, str]] = {
    "doctor": ("drlab.framework.cli.doctor", "cmd_doctor"),
    "render": ("drlab.framework.cli.render", "cmd_render"),
    "bench": ("drlab.framework.cli.bench", "cmd_bench"),
    "run": ("drlab.framework.lab.runner", "cli_run"),
    "fit": ("drlab.framework.cli.fit", "cmd_fit"),
    "sweep": ("drlab.framework.lab.sweep", "cli_sweep"),
    "report": ("drlab.framework.lab.report", "cli_report"),
    "demo": ("drlab.framework.lab.demo", "cli_demo"),
    "face": ("drlab.framework.cli.face", "cmd_face"),
    "lego": ("drlab.runs.lego.cli", "cmd_lego"),
    "wrinkles": ("drlab.runs.wrinkles.lights_cli", "cmd_wrinkles"),
}


def _command(name: str) -> Callable[[list], int]:
    module, func = COMMANDS[name]
    return getattr(importlib.import_module(module), func)


def _fail(cmd: str, msg: str) -> int:
    msg = msg.splitlines()[0] if msg else "error"
    prefix = f"drlab {cmd}: " if cmd else "drlab: "
    if msg.startswith(prefix):  # already prefixed by a nested parser
        prefix = ""
    print(prefix + msg, file=sys.stderr)
    return 2


def _one_line_warnings(cmd: str) -> None:
    """Python warnings (a degenerate face, a library's deprecation...) as ONE stderr line each,
    ``drlab COMMAND: warning: ...``, instead of two lines with a source excerpt."""

    def show(message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())
        print(f"drlab {cmd}: warning: {text}", file=file or sys.stderr)

    warnings.showwarning = show


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt for SIGINT, so that every
    ``finally`` and context manager on the way out runs (a command's hidden temporary folder
    beside --out is removed) before drlab exits with 143. A BaseException, so that no
    ``except Exception`` of a command swallows it."""


_MAIN_PID = os.getpid()


def _on_sigterm(signum, frame):
    if os.getpid() != _MAIN_PID:  # a forked child (not exec'd) inherits the handler: die as usual
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
        return
    raise Terminated()


def _catch_sigterm() -> Callable[[], None]:
    """Turn SIGTERM into `Terminated` for the command's duration; returns the function that
    puts the previous handler back (main() called in-process, by tests, leaves it as found).
    Outside the main thread Python cannot install a handler: nothing changes there."""
    global _MAIN_PID
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    _MAIN_PID = os.getpid()
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    # None: the old handler was set outside Python and cannot be reinstalled; the default then
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if hasattr(signal, "SIGPIPE"):  # `drlab doctor | head` ends quietly, like other CLI tools
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        if not argv:  # bad input: its one line on stderr too (the usage above is for reading)
            print("drlab: missing COMMAND (drlab --help lists them)", file=sys.stderr)
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        from drlab import __version__

        print(f"drlab {__version__}")
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        return _fail("", f"unknown command {cmd!r} (commands: {', '.join(COMMANDS)})")
    _one_line_warnings(cmd)
    restore_sigterm = _catch_sigterm()
    try:
        return int(_command(cmd)(rest) or 0)
    except DrlabInputError as exc:
        return _fail(cmd, str(exc) or type(exc).__name__)
    except KeyboardInterrupt:
        return 130
    except Terminated:
        return 143
    finally:
        restore_sigterm()


if __name__ == "__main__":
    sys.exit(main())
