"""`viscera fit`: (being written; owned by the fit work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `fit` subcommand."""
    p = sub.add_parser("fit", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera fit`."""
    from viscera.cli import CliError

    raise CliError("viscera fit is not available in this build yet")
