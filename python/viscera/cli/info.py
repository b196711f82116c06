"""`viscera info`: (being written; owned by the info work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `info` subcommand."""
    p = sub.add_parser("info", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera info`."""
    from viscera.cli import CliError

    raise CliError("viscera info is not available in this build yet")
