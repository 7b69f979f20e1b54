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


def cmd_bench(argv: Sequence[str]) -> int:
    p = ArgumentParser(prog="drlab bench", description="Run a benchmark and write its JSON.")
    p.add_argument("name", help="benchmark: " + ", ".join(available()))
    p.add_argument("--json", required=True, dest="json_path", help="output JSON file")
    a, rest = p.parse_known_args(argv)
    if not a.name.isidentifier():
        raise DrlabInputError(f"unknown benchmark {a.name!r} (available: {', '.join(available())})")
    path = Path(a.json_path)
    if path.is_dir():
        raise DrlabInputError(f"--json {path}: is a directory")
    check_writable_dir(path.parent, "--json")  # before the (long) benchmark runs
    result = _bench_module(a.name).run(list(rest))
    atomic_write_text(path, json.dumps(result, indent=2))
    print(f"wrote {path}")
    return 0
