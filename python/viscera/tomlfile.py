"""Reading TOML input files (experiments, materials) with errors that name the file and the fix.

The one place that turns what :mod:`tomllib` and the file system raise into the caller's own
exception class: a missing file, a folder, bytes that are not UTF-8 text (random or binary data),
invalid TOML, or nesting so deep that the parser runs out of recursion.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def parse_toml(text: str, source: str, error: type[Exception]) -> dict[str, Any]:
    """The document in ``text`` (from ``source``, for messages); invalid TOML raises ``error``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{source}: not valid TOML ({e}); fix the line named, or compare with the examples "
                    "in examples/experiments/") from None
    except RecursionError:
        raise error(f"{source}: the TOML is nested too deeply to read (thousands of levels of arrays or "
                    "tables); a viscera input file is a few tables of numbers and strings") from None


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """The TOML document at ``path`` (a ``what``, e.g. "material file"), or ``error`` saying why not."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a folder; give the .toml file") from None
    except OSError as e:
        raise error(f"{what} {path} cannot be read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{what} {path} is not a text file (byte {data[e.start]:#04x} at offset {e.start} is not "
                    "UTF-8): give a TOML file, not a binary or damaged one") from None
    return parse_toml(text, f"{what} {path}", error)
