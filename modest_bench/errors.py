"""Expected failures. The CLI turns any ModestBenchError into one line and exit code 2;
every other exception is a bug and keeps its traceback."""

from __future__ import annotations


class ModestBenchError(Exception):
    """Base class of every failure caused by the user's input or options."""


class ConfigError(ModestBenchError):
    """A bad parameter or option combination."""


class ContractError(ModestBenchError):
    """A file breaks an on-disk contract. Names the file and, where known, the line."""

    def __init__(self, message: str, path=None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class DataError(ModestBenchError):
    """Input data that cannot be processed (empty scan, NaN points, missing pose...).
    The message names the frame."""


class WorkError(ModestBenchError):
    """A step of a pipeline failed (a detector crashed, wrote malformed output...).
    Exit code 1: the input was fine, the work was not."""

    exit_code = 1


def check_param(name: str, value, ok: bool, expected: str, owner: str):
    """Raise the one message template for a bad parameter (sklearn style)."""
    if not ok:
        raise ConfigError(
            f"The '{name}' parameter of {owner} must be {expected}. Got {value!r} instead."
        )
