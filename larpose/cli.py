"""The `larpose` command: one subcommand per pipeline step.

Each entry of COMMAND_MODULES is a torch-free module with ``register(subparsers)``, which adds
its subcommand and sets ``handler`` on its parser; handlers import their step lazily, so
``larpose serve`` never imports torch. Logging is configured here and nowhere else; a
LarposeError ends as one clear line and exit code 1, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from larpose.errors import LarposeError

COMMAND_MODULES = (
    "larpose.data.cli",
    "training.cli",
    "training.experiments_cli",
    "export.cli",
    "service.cli",
    "bench.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="larpose",
        description="Camera re-localization: render data, train, evaluate, export, serve, benchmark.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def configure_logging(verbose: bool) -> None:
    """The one logging set-up: INFO (DEBUG with -v) to stderr; also called by each spawned training rank."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbose)
    try:
        result = args.handler(args)
    except LarposeError as exc:
        print(f"larpose: error: {exc}", file=sys.stderr)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
