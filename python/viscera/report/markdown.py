"""The report's main tables as Markdown, from a ``results.json`` (for a README or a review).

``python -m viscera.report.markdown results/reproduce/results.json`` prints the models table
(training, selection, rate), the errors of every model on every set (with the set's role for the
model and the paper's value), and the phenomena with their verdicts, all read from the file: the
numbers are the report's, not recomputed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from viscera.report.html import fmt

__all__ = ["markdown_tables", "main"]


def _row(cells) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def _table(head, rows) -> list[str]:
    return [_row(head), _row(["---"] * len(head)), *(_row([fmt(c) for c in r]) for r in rows)]


def markdown_tables(r: dict[str, Any]) -> str:
    """The models, errors and phenomena tables of a results document as Markdown text."""
    mesh = r.get("provenance", {}).get("mesh", {})
    code = r.get("provenance", {}).get("code", {})
    lines = [f"Mesh sha256 `{mesh.get('sha256')}` ({mesh.get('n_nodes')} nodes, {mesh.get('n_tets')} tetrahedra), "
             f"commit `{code.get('commit')}`, wall time {fmt(r.get('wall_s'), 3)} s.", ""]
    lines += _table(["model", "trained on", "selected on", "time per step [s]", "rate [Hz]"],
                    [[m.get("label"), m.get("trained_on"), m.get("selected_on"), m.get("time_s"), m.get("rate_hz")]
                     for m in r.get("models", [])])
    labels = {m.get("key"): m.get("label") for m in r.get("models", [])}
    lines += ["", *_table(["model", "set", "role", "L2 mean [%]", "loaded point, worst [%]", "max nodal error [mm]",
                           "force error at the loaded point, worst [%]", "paper"],
                          [[labels.get(e["model"], e["model"]), e["set"], e["role"], e.get("l2_pct"),
                            e.get("loaded_pct"), e.get("max_nodal_mm"), e.get("force_pct"), e.get("paper")]
                           for e in r.get("evaluation", [])])]
    verdict = {True: "shown", False: "NOT shown", None: "not assessed"}
    lines += ["", *_table(["claim", "paper", "this run", "verdict"],
                          [[p["claim"], p["paper"], p["ours"], verdict[p["shown"]]] for p in r.get("phenomena", [])])]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Prints :func:`markdown_tables` of the results file named on the command line."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m viscera.report.markdown RESULTS.json", file=sys.stderr)
        return 2
    sys.stdout.write(markdown_tables(json.loads(Path(args[0]).read_text(encoding="utf-8"))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
