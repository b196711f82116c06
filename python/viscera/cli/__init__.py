"""The ``viscera`` command: one entry point, one module per subcommand.

Each module ``viscera.cli.<name>`` defines ``register(subparsers)``, which adds its parser and sets
``func`` to a ``run(args) -> int``. Errors become one line with a hint (``--debug`` shows the
traceback); Ctrl-C exits with 130 after the command has saved what it had.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from viscera.exceptions import CliError

#: (subcommand, module) in the order ``viscera --help`` lists them
COMMANDS: tuple[tuple[str, str], ...] = (
    ("mesh", "viscera.cli.mesh"),
    ("simulate", "viscera.cli.simulate"),
    ("fit", "viscera.cli.fit"),
    ("info", "viscera.cli.info"),
    ("train", "viscera.cli.train"),
    ("reproduce", "viscera.cli.reproduce"),
    ("demo", "viscera.cli.demo"),
    ("serve", "viscera.cli.serve"),
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (all subcommands)."""
    from viscera import __version__

    p = argparse.ArgumentParser(
        prog="viscera",
        description="Viscera: visco-hyperelastic soft-organ simulation, reduced models and real time. "
        "Units: every option names its own; inside, everything is SI.",
    )
    p.add_argument("--version", action="version", version=f"viscera {__version__}")
    p.add_argument("--debug", action="store_true", help="show full tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for _, module in COMMANDS:
        importlib.import_module(module).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs ``viscera`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"viscera {args.command}: interrupted (what was written is kept; rerun the same command to resume)",
              file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the one place that turns errors into one line
        if args.debug:
            raise
        print(f"viscera {args.command}: error: {_one_line(e)}", file=sys.stderr)
        hint = getattr(e, "hint", None)
        if hint:
            print(f"  hint: {hint}", file=sys.stderr)
        elif not isinstance(e, (CliError, ValueError, OSError, LookupError)) and not _is_viscera(e):
            print("  (an unexpected error; rerun with --debug for the traceback and please report it)", file=sys.stderr)
        return 2 if isinstance(e, (CliError, ValueError, FileNotFoundError)) else 1


def _is_viscera(e: BaseException) -> bool:
    from viscera import VisceraError

    return isinstance(e, VisceraError)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if isinstance(e, CliError) or _is_viscera(e) else f"{text} ({type(e).__name__})"
