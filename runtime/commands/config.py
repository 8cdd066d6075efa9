"""`rockstep config check FILE` and `rockstep config show [FILE]`."""
from __future__ import annotations

import argparse

from runtime import config


def register(sub) -> None:
    p = sub.add_parser("config", help="validate or print the configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    c = csub.add_parser("check", help="validate a configuration file (exit 2 on error)")
    c.add_argument("file")
    c.set_defaults(func=_check)
    s = csub.add_parser("show", help="print the effective configuration as TOML")
    s.add_argument("file", nargs="?")
    s.add_argument("--docs", action="store_true", help="annotate each key with unit, range, doc")
    s.set_defaults(func=_show)


def _check(args: argparse.Namespace) -> int:
    from runtime import app, rt
    cfg = config.load(args.file)
    rt.check_config(cfg.service)
    app.check_camera(cfg)          # the calibration file it names must load (no device opened)
    print(f"{args.file}: ok")
    return 0


def _show(args: argparse.Namespace) -> int:
    print(config.to_toml(config.load(args.file), with_docs=args.docs), end="")
    return 0
