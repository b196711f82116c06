"""The founding paper's creep experiment (its Figure 2) on the built-in liver phantom.

Both ends of the liver fixed, a 1 N force applied at once on a surface node at the top and held
for 20 s, liver hyperelastic law with the paper's Prony series. This is what ``python -m
viscera`` (the README's main command) runs; see ``python -m viscera --help`` for the options.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from viscera.__main__ import main as run


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Runs the experiment with command-line style ``argv``; returns the summary dict."""
    argv = list(sys.argv[1:] if argv is None else argv)
    code = run(argv)
    if code != 0:
        raise SystemExit(code)
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else Path("results/creep")
    return json.loads((out / "summary.json").read_text())


if __name__ == "__main__":
    main()
