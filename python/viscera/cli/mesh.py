"""`viscera mesh`: (being written; owned by the mesh work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `mesh` subcommand."""
    p = sub.add_parser("mesh", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera mesh`."""
    from viscera.cli import CliError

    raise CliError("viscera mesh is not available in this build yet")
