"""The ``avlips`` command: parses arguments, calls the Python API, prints. It holds no logic of its own.

Each subcommand has a ``_add_<name>`` function that declares its arguments and a ``_run_<name>`` function that calls
the API. Errors of :mod:`avlips.errors` become one line on stderr and exit status 1; 2 is a usage error.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from avlips import __version__
from avlips.errors import AvlipsError

Handler = Callable[[argparse.Namespace], int]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or progress messages")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the built-in demo on generated data (no data of your own needed)")
    p.add_argument("-o", "--output", default="demo-out", help="folder for the demo's files (default: demo-out)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    _common(p)
    p.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from avlips.demo import run_demo

    run_demo(args.output, seed=args.seed, quiet=args.quiet)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avlips",
        description="Photo-realistic lip animation from speech and lip action units (Wang & Soong 2012).",
    )
    parser.add_argument("--version", action="version", version=f"avlips {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_demo,):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return handler(args)
    except AvlipsError as exc:
        print(f"avlips: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("avlips: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
