"""Subcommands of `rockstep`: every module here defines register(subparsers)."""
