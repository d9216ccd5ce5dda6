"""The ``strategist`` command line: one module per subcommand.

Exit codes: 0 success (an optimal plan), 2 bad input (a message, never a traceback),
3 no feasible plan (the message says which constraint, where), 4 the solver stopped
without an answer, 1 anything unexpected.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from strategist.errors import StrategistError

from . import _calibrate, _evpcm, _ingest, _plan, _replay, _serve, _simulate, _sweep

__all__ = ["main"]

_COMMANDS = (_plan, _evpcm, _serve, _replay, _simulate, _sweep, _calibrate, _ingest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="strategist", description="Solar-car race strategist: optimal speed plans.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", category=RuntimeWarning, module="pvlib")
    try:
        return int(args.run(args) or 0)
    except StrategistError as exc:
        print(f"strategist {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
