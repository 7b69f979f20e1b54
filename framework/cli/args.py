"""The argparse parser every drlab command uses: errors raise instead of exiting, and typed
options (`int_range`, `int_list`, `float_range`) that name the valid range when they refuse."""

from __future__ import annotations

import argparse
import math
from typing import Callable, List, Optional

from drlab.framework.errors import DrlabInputError


class ArgumentParser(argparse.ArgumentParser):
    """argparse that raises `error_class` (a DrlabInputError) instead of printing the usage and
    exiting, so a bad command line is one line on stderr and exit code 2 (the CLI prefixes it
    with ``drlab COMMAND:``). `--help` shows each option's default."""

    def __init__(self, *args, error_class=DrlabInputError, **kw):
        kw.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kw)
        self._error_class = error_class

    def error(self, message):
        raise self._error_class(message)


def _bounds(lo, hi) -> str:
    """``between LO and HI`` / ``>= LO``: the range a refusal states."""
    return f">= {lo}" if hi is None else f"between {lo} and {hi}"


def int_range(lo: int, hi: Optional[int] = None) -> Callable[[str], int]:
    """An argparse ``type=``: an integer in lo..hi (hi None: no upper bound). A refusal is
    argparse's one line, ``argument --opt: expected an integer between LO and HI, got 'x'``."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except (TypeError, ValueError):
            n = None
        if n is None or n < lo or (hi is not None and n > hi):
            raise argparse.ArgumentTypeError(f"expected an integer {_bounds(lo, hi)}, got {text!r}")
        return n

    parse.__name__ = "integer"  # argparse names the type in some messages
    return parse


def int_list(lo: int, hi: Optional[int] = None) -> Callable[[str], List[int]]:
    """An argparse ``type=``: comma-separated integers, each in lo..hi, at least one (empty
    items are refused too: ``--res 64,,128`` is a typo more often than not)."""
    one = int_range(lo, hi)

    def parse(text: str) -> List[int]:
        items = str(text).split(",")
        try:
            return [one(s.strip()) for s in items]
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated integers, each {_bounds(lo, hi)}, got {text!r}"
            ) from None

    parse.__name__ = "integer list"
    return parse


def float_range(lo: float, hi: Optional[float] = None, lo_open: bool = False):
    """An argparse ``type=``: a finite float >= lo (> lo with `lo_open`) and <= hi; nan and inf
    are refused (``float()`` would take them)."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except (TypeError, ValueError):
            x = math.nan
        ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and (hi is None or x <= hi)
        if not ok:
            low = f"> {lo}" if lo_open else f">= {lo}"
            rng = low if hi is None else f"{low} and <= {hi}"
            raise argparse.ArgumentTypeError(f"expected a finite number {rng}, got {text!r}")
        return x

    parse.__name__ = "number"
    return parse
