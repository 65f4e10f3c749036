"""The `towerwatch` command line: one subcommand per module in `towerwatch.commands`.

Every command prints JSON on stdout. Exit 0 on success; 2 on unusable input (one line on
stderr naming the problem, no output file written); 1 on anything else.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from towerwatch.geometry.errors import InputError

COMMANDS = (
    "calibrate",
    "propose-survey",
    "locate",
    "match",
    "fit-conductors",
    "checkerboard",
    "reproduce",
    "sim-cameras",
    "db",
    "apikey",
    "run",
    "demo",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # argparse exits 2 with usage; keep one line
        print(f"towerwatch: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = _Parser(prog="towerwatch", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"towerwatch.commands.{name.replace('-', '_')}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    args = build_parser().parse_args(argv)
    try:
        result = args.run(args)
    except InputError as exc:
        print(f"towerwatch {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # report, don't hide: one line, exit 1 (TOWERWATCH_DEBUG re-raises)
        if os.environ.get("TOWERWATCH_DEBUG"):
            raise
        print(
            f"towerwatch {args.command}: internal error: {type(exc).__name__}: {exc}",
            file=sys.stderr,
        )
        return 1
    if result is not None:
        json.dump(result, sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
