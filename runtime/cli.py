"""The `rockstep` command. Each module in runtime.commands adds its own subcommand."""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import logging
import pkgutil
import sys

from runtime import commands, config
from runtime.commands import UsageError
from runtime.config import ConfigError
from runtime.telemetry import LogError

EXIT_CONFIG = 2


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command line; given argv, only the command it names is loaded (so `rockstep serve`
    imports neither the other commands nor the lab), every command otherwise."""
    parser = argparse.ArgumentParser(
        prog="rockstep",
        description="Onboard controller of a LittleDog-class quadruped walking over rock terrain.")
    parser.add_argument("--version", action="version", version=f"rockstep {_version()}")
    _add_global_options(parser, default="INFO")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    names = sorted(info.name for info in pkgutil.iter_modules(commands.__path__))
    # a module registers its command under its name, with dashes (firmware_sim: firmware-sim)
    named = next((a.replace("-", "_") for a in argv or () if a.replace("-", "_") in names and
                  not a.startswith("-")), None)
    for name in [named] if named else names:
        importlib.import_module(f"{commands.__name__}.{name}").register(sub)
    for p in _subcommand_parsers(parser):
        # Global options are accepted after the subcommand too; SUPPRESS keeps a subcommand
        # that was not given one from resetting what came before it.
        _add_global_options(p, default=argparse.SUPPRESS)
        if "--config" in p._option_string_actions or p.prog in _FILE_COMMANDS:
            p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                           dest="config_sets", help="override one configuration key (repeatable; "
                           "checked as the file is)")
    return parser


_FILE_COMMANDS = ("rockstep config check", "rockstep config show")   # a config as FILE


def _add_global_options(parser: argparse.ArgumentParser, default) -> None:
    parser.add_argument("--log-level", default=default,
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")


def _subcommand_parsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in dict.fromkeys(action.choices.values()):     # an alias maps to its parser
                yield p
                yield from _subcommand_parsers(p)


def _version() -> str:
    try:
        return importlib.metadata.version("rockstep")
    except importlib.metadata.PackageNotFoundError:     # run from a checkout, not installed
        return "unknown (not installed)"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(args.log_level)    # also when a handler was already installed
    try:
        with config.command_line_sets(getattr(args, "config_sets", ())):
            return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"rockstep: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except (LogError, UsageError) as e:
        print(f"rockstep: {e}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
