"""`viscera serve`: (being written; owned by the serve work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `serve` subcommand."""
    p = sub.add_parser("serve", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera serve`."""
    from viscera.cli import CliError

    raise CliError("viscera serve is not available in this build yet")
