"""The `larpose` command: one subcommand per pipeline step.

The steps register themselves: each entry point of the group ``COMMAND_GROUP`` (pyproject.toml) is a
torch-free ``register(subparsers)`` that adds its subcommand and sets ``handler`` on its parser;
handlers import their step lazily, so ``larpose serve`` never imports torch. The core names no
package above it: an entry whose package is not installed (the serve image has no ``training/``)
is left out. Logging is configured here and nowhere else; a LarposeError ends as one clear line and
exit code 1, without a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from importlib.metadata import entry_points

from larpose.errors import LarposeError

COMMAND_GROUP = "larpose.commands"


def command_registrars() -> dict[str, Callable[[argparse._SubParsersAction], None]]:
    """{entry point module: its ``register``} of every installed ``COMMAND_GROUP`` entry, in order."""
    out = {}
    for entry in entry_points(group=COMMAND_GROUP):
        try:
            out[entry.module] = entry.load()
        except ModuleNotFoundError as exc:
            if exc.name is None or not entry.module.startswith(exc.name):
                raise  # a broken import inside an installed package, not an absent package
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="larpose",
        description="Camera re-localization: render data, train, evaluate, export, serve, benchmark.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in command_registrars().values():
        register(subparsers)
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
