"""``drlab fit NAME [...]``: fit a method's model to a user's own data.

Dispatches to ``drlab.runs.NAME.cli.cmd_fit`` (a method package that offers fitting of
captures defines it); ``drlab fit NAME --help`` shows that fitter's usage. Available:
``wrinkles`` (skin micro-geometry from images of a flat skin patch under known lights).
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
from typing import Sequence

from drlab.framework.errors import DrlabInputError


def fitters() -> list[str]:
    """Method packages under drlab.runs whose `cli` module defines `cmd_fit` (a method's cli
    module may hold other commands only, e.g. `drlab lego apply`)."""
    import drlab.runs as runs

    out = []
    for info in pkgutil.iter_modules(runs.__path__):
        name = f"drlab.runs.{info.name}.cli"
        if info.ispkg and importlib.util.find_spec(name) is not None:
            if callable(getattr(importlib.import_module(name), "cmd_fit", None)):
                out.append(info.name)
    return sorted(out)


def cmd_fit(argv: Sequence[str]) -> int:
    argv = list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        print("fitters: " + ", ".join(fitters()))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in fitters():
        raise DrlabInputError(f"no fitter {name!r} (available: {', '.join(fitters())})")
    fn = getattr(importlib.import_module(f"drlab.runs.{name}.cli"), "cmd_fit")
    return int(fn(rest) or 0)
