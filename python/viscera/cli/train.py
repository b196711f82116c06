"""`viscera train`: (being written; owned by the train work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `train` subcommand."""
    p = sub.add_parser("train", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera train`."""
    from viscera.cli import CliError

    raise CliError("viscera train is not available in this build yet")
