"""``python -m viscera``: placeholder entry point (prints the version and what is built)."""

from __future__ import annotations

import sys

import viscera
from viscera import _core


def main() -> int:
    print(f"viscera {viscera.__version__}")
    print(
        f"Nonlinear visco-hyperelastic FEM for soft tissue; extension {_core.__name__} "
        f"loaded from {_core.__file__}, Python {sys.version.split()[0]}."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
