"""`viscera simulate`: (being written; owned by the simulate work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `simulate` subcommand."""
    p = sub.add_parser("simulate", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera simulate`."""
    from viscera.cli import CliError

    raise CliError("viscera simulate is not available in this build yet")
