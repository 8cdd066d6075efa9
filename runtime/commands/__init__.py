"""Subcommands of `rockstep`: every module here defines register(subparsers)."""


class UsageError(ValueError):
    """A command-line argument that cannot be used (a path that is not what it must be)."""
