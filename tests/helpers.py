"""Helpers shared by test modules (import as ``from helpers import ...``)."""

from __future__ import annotations

from typing import NamedTuple

from modest_bench.cli import main


class CliResult(NamedTuple):
    code: int
    out: str | None
    err: str | None


def run_cli(args, capsys=None) -> CliResult:
    """Run the console entry point exactly as a user's shell would; with ``capsys``,
    also return what it printed."""
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as e:
        code = e.code or 0
    if capsys is None:
        return CliResult(code, None, None)
    captured = capsys.readouterr()
    return CliResult(code, captured.out, captured.err)
