"""Shared helper of the command-line tests."""

from __future__ import annotations

import contextlib
import io

from towerwatch.cli import main


def run(argv: list[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of one command line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = int(exc.code)
    return code, out.getvalue(), err.getvalue()
