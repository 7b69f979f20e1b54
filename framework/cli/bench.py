"""``drlab bench NAME --json FILE``: runs ``drlab.framework.bench.NAME`` (generic benches) or
``drlab.runs.NAME.bench`` (a method's bench); each exposes ``run(argv) -> dict``."""

from __future__ import annotations

import importlib
import importlib.util
import json
import pkgutil
from pathlib import Path
from typing import Sequence

from drlab.framework.atomic import atomic_write_text, check_writable_dir
from drlab.framework.cli.args import ArgumentParser
from drlab.framework.errors import DrlabInputError


def available() -> list[str]:
    """Names of every bench: the generic ones and one per method package that has a bench."""
    from drlab import runs
    from drlab.framework import bench

    names = {m.name for m in pkgutil.iter_modules(bench.__path__) if not m.name.startswith("_")}
    for m in pkgutil.iter_modules(runs.__path__):
        if m.ispkg and importlib.util.find_spec(f"drlab.runs.{m.name}.bench") is not None:
            names.add(m.name)
    return sorted(names)


def _bench_module(name: str):
    for modname in (f"drlab.framework.bench.{name}", f"drlab.runs.{name}.bench"):
        try:
            return importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name not in (modname, modname.rpartition(".")[0]):
                raise  # the bench exists but one of its imports is missing
    raise DrlabInputError(f"unknown benchmark {name!r} (available: {', '.join(available())})")


def _bench_help(name: str) -> int:
    """``drlab bench NAME --help``: the bench's own options (its parser prints them and exits)."""
    try:
        _bench_module(name).run(["--help"])
    except SystemExit as exc:  # argparse's help action: printed, then exit(0)
        return int(exc.code or 0)
    return 0


def cmd_bench(argv: Sequence[str]) -> int:
    """Parse NAME and --json here, hand the rest to the bench (which checks every option of its
    own before it starts, so a bad one is exit 2 and one line before anything is written);
    ``--help`` after NAME shows the bench's options, without NAME the benches."""
    p = ArgumentParser(
        prog="drlab bench",
        description="Run a benchmark and write its JSON (drlab bench NAME --help: its options).",
        add_help=False,  # -h goes to the bench when a NAME is given
    )
    p.add_argument("-h", "--help", action="store_true", help="show this help (or NAME's)")
    p.add_argument("name", nargs="?", help="benchmark: " + ", ".join(available()))
    p.add_argument("--json", dest="json_path", help="output JSON file (required)")
    a, rest = p.parse_known_args(argv)
    if a.name is not None and not a.name.isidentifier():
        raise DrlabInputError(f"unknown benchmark {a.name!r} (available: {', '.join(available())})")
    if a.help:
        if a.name is None:
            p.print_help()
            return 0
        return _bench_help(a.name)
    if a.name is None:
        raise DrlabInputError("missing NAME; usage: drlab bench NAME --json FILE [options]")
    if a.json_path is None:
        raise DrlabInputError(f"missing --json FILE; usage: drlab bench {a.name} --json FILE")
    path = Path(a.json_path)
    if path.is_dir():
        raise DrlabInputError(f"--json {path}: is a directory")
    check_writable_dir(path.parent, "--json")  # before the (long) benchmark runs
    result = _bench_module(a.name).run(list(rest))
    atomic_write_text(path, json.dumps(result, indent=2))
    print(f"wrote {path}")
    return 0
