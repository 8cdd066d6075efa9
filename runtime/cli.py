"""The `rockstep` command. Each module in runtime.commands adds its own subcommand."""
from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from runtime import commands
from runtime.commands import UsageError
from runtime.config import ConfigError
from runtime.telemetry import LogError

EXIT_CONFIG = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rockstep",
        description="Onboard controller of a LittleDog-class quadruped walking over rock terrain.")
    parser.add_argument("--log-level", default="INFO",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"rockstep: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except (LogError, UsageError) as e:
        print(f"rockstep: {e}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
