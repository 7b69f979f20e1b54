"""User-facing errors. The CLI turns a `DrlabInputError` into one line on stderr and exit code 2."""


class DrlabInputError(ValueError):
    """Bad user input (file, key or value). The message names the culprit and the problem."""


class MeshError(DrlabInputError):
    """A mesh file that cannot be used (missing, unreadable, empty, NaN vertices, bad indices)."""


class ConfigError(DrlabInputError):
    """An unknown config key, a wrong type or an invalid value."""
