"""The argparse parser every drlab command uses: errors raise instead of exiting."""

from __future__ import annotations

import argparse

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
