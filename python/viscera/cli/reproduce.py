"""`viscera reproduce`: (being written; owned by the reproduce work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `reproduce` subcommand."""
    p = sub.add_parser("reproduce", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera reproduce`."""
    from viscera.cli import CliError

    raise CliError("viscera reproduce is not available in this build yet")
