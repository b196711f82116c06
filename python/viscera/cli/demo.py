"""`viscera demo`: (being written; owned by the demo work package)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `demo` subcommand."""
    p = sub.add_parser("demo", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera demo`."""
    from viscera.cli import CliError

    raise CliError("viscera demo is not available in this build yet")
