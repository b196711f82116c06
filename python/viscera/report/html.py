"""The HTML page of ``viscera reproduce``: one self-contained file beside its PNG figures.

:func:`render` turns the results document (the dict written to ``results.json``, schema
:data:`viscera.report.reproduce.SCHEMA`) into HTML; :func:`write_html` writes it. The page has
inline CSS and no scripts or external resources; figures are ``<img>`` tags with paths relative to
the page (``figures/fig2_creep.png``), so the output directory can be copied or zipped as a whole.

Only the keys the page shows are read; every value is escaped. Sections: summary, results table
(full vs reduced), phenomena (each paper claim, what our run shows), figures, stiffness candidates,
creep, half load, benchmark, phase timings, configuration.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["render", "write_html", "fmt"]

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 1100px;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; vertical-align: top; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
.shown { color: #116611; font-weight: 600; } .not-shown { color: #aa2222; font-weight: 600; }
.na { color: #777; font-weight: 600; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #444; }
.meta { color: #555; font-size: 0.9em; } code { background: #f6f6f6; padding: 0 0.2em; }
"""


def fmt(value: Any, digits: int = 4) -> str:
    """A number for a table cell: ``digits`` significant digits, ``-`` for missing, ``nan`` kept
    visible (a failed measurement must not look like a value)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.{digits}g}"
    return str(value)


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], left: int = 1) -> str:
    """An HTML table; the first ``left`` columns are left-aligned text, the rest numbers."""
    out = ["<table><tr>"]
    out += [f'<th class="{"l" if i < left else ""}">{_e(h)}</th>' for i, h in enumerate(header)]
    out.append("</tr>")
    for row in rows:
        out.append("<tr>")
        for i, v in enumerate(row):
            out.append(f'<td class="{"l" if i < left else ""}">{_e(fmt(v))}</td>')
        out.append("</tr>")
    out.append("</table>")
    return "".join(out)


def _verdict(shown: bool | None) -> str:
    if shown is None:
        return '<span class="na">not assessed</span>'
    return '<span class="shown">shown</span>' if shown else '<span class="not-shown">not shown</span>'


def _section_summary(r: dict[str, Any]) -> str:
    mesh, load = r.get("mesh", {}), r.get("load", {})
    cfg = r.get("config", {})
    items = [
        f"Mesh: liver phantom level {_e(mesh.get('level'))}, {_e(mesh.get('n_nodes'))} nodes, "
        f"{_e(mesh.get('n_tets'))} tetrahedra, {_e(mesh.get('n_dofs'))} dofs "
        f"({_e(mesh.get('n_fixed'))} fixed nodes), element <code>{_e(mesh.get('element'))}</code>.",
        f"Material: <code>{_e(mesh.get('material'))}</code>. Paper protocol: snapshots are the "
        f"{_e(cfg.get('paper_increments'))} load increments of the paper case itself (as the paper sampled its "
        f"experiment). Design protocol: {_e(cfg.get('n_cases'))} training cases x {_e(cfg.get('n_increments'))} "
        f"increments over the surface, {_e(cfg.get('validation_cases'))} held-out validation cases. "
        f"Up to {_e(cfg.get('n_modes'))} modes.",
        f"Paper load case: {fmt(load.get('force_n'))} N at the top surface node {_e(load.get('node'))} "
        f"along ({', '.join(fmt(v, 3) for v in load.get('direction', []))}), held "
        f"{fmt(load.get('hold_s'))} s; ROI radius {fmt(load.get('roi_radius_mm'))} mm.",
        f"Total wall time {fmt(r.get('wall_s'), 3)} s on {_e(r.get('machine', {}).get('cpus'))} CPUs "
        f"(load average before: {_e(', '.join(fmt(v, 3) for v in r.get('machine', {}).get('load_average', [])))}).",
    ]
    return "<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>"


def _section_table(r: dict[str, Any]) -> str:
    rows = []
    for row in r.get("table", []):
        rows.append([row.get("model"), row.get("stiffness", "-"), row.get("rel_l2_pct"), row.get("max_nodal_error_mm"),
                     row.get("max_displacement_mm"), row.get("loaded_node_mm"), row.get("time_per_solve_s"),
                     row.get("rate_hz"), row.get("validation_l2_pct")])
    head = ["model", "stiffness", "rel. L2 error [%]", "max nodal error [mm]", "max |u| [mm]",
            "|u| loaded node [mm]", "time per solve [s]", "rate [Hz]", "validation mean L2 [%]"]
    note = ("<p class='meta'>Errors are against the full hyperelastic model on the paper's load case "
            "(static, the force at full magnitude). The last column is the mean L2 error on the cases the "
            "stiffness was chosen on: the paper case's own increments (paper protocol, as in the paper) or "
            "the held-out cases (design protocol). Full model: one nonlinear static solve (all load "
            "increments). Reduced: median of many solves, each with creep ratio and reconstruction of "
            "every node.</p>")
    return _table(head, rows, left=2) + note


def _section_phenomena(r: dict[str, Any]) -> str:
    rows = []
    for p in r.get("phenomena", []):
        rows.append("<tr>" + "".join([
            f'<td class="l">{_e(p.get("claim"))}</td>',
            f'<td class="l">{_e(p.get("paper"))}</td>',
            f'<td class="l">{_e(p.get("ours"))}</td>',
            f'<td class="l">{_verdict(p.get("shown"))}</td>',
        ]) + "</tr>")
    if not rows:
        return "<p>No phenomena were assessed.</p>"
    head = "".join(f'<th class="l">{h}</th>' for h in ("paper claim", "paper", "this run", "verdict"))
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def _section_figures(r: dict[str, Any]) -> str:
    out = []
    for f in r.get("figures", []):
        out.append(f'<figure id="{_e(f.get("id"))}"><img src="{_e(f.get("file"))}" alt="{_e(f.get("title"))}">'
                   f'<figcaption><b>{_e(f.get("title"))}.</b> {_e(f.get("caption", ""))}</figcaption></figure>')
    return "".join(out) or "<p>No figures.</p>"


def _stiffness_table(st: dict[str, Any]) -> str:
    rows = [[c.get("name"), c.get("l2_error_pct"), c.get("max_l2_error_pct"), c.get("max_error_mm"),
             "selected" if c.get("name") == st.get("best") else ""] for c in st.get("candidates", [])]
    return _table(["candidate K", "mean L2 [%]", "worst L2 [%]", "max nodal error [mm]", ""], rows)


def _section_stiffness(r: dict[str, Any]) -> str:
    st = r.get("stiffness", {})
    out = ["<p>Candidate stiffness matrices K for K_r = B^T K B: the initial matrix and the tangents of the "
           "solution steps, ranked by the mean relative L2 error against the full model.</p>",
           f"<h3>Paper protocol ({_e(st.get('protocol', ''))})</h3>", _stiffness_table(st)]
    if st.get("design"):
        out += [f"<h3>Design protocol (validated on {_e(st['design'].get('validated_on', ''))})</h3>",
                _stiffness_table(st["design"])]
    return "".join(out)


def _section_creep(r: dict[str, Any]) -> str:
    c = r.get("creep", {})
    rows = [[n.get("label"), n.get("node"), n.get("distance_mm"), n.get("instant_mm"), n.get("final_mm"),
             n.get("ratio_full"), n.get("ratio_reduced"), n.get("final_reduced_mm")] for n in c.get("nodes", [])]
    head = ["node", "index", "distance to N [mm]", "|u(0+)| full [mm]", "|u(end)| full [mm]",
            "creep ratio full", "creep ratio replay", "|u(end)| reduced [mm]"]
    small = c.get("small_load", {})
    extra = ""
    if small:
        extra = (f"<p>Small load {fmt(small.get('force_n'))} N at N: creep ratio {fmt(small.get('ratio'))} "
                 f"(1/g_inf = {fmt(c.get('inv_g_inf'))}); at {fmt(c.get('force_n'))} N: "
                 f"{fmt(c.get('ratio_loaded_full'))}.</p>")
    return _table(head, rows, left=1) + extra


def _section_half(r: dict[str, Any]) -> str:
    h = r.get("half_load", {})
    fi, ff = h.get("instant_mm", {}), h.get("final_mm", {})
    rows = [[k, fi.get(k), ff.get(k)] for k in ("full", "linear", "interpolated")]
    errs = h.get("error_vs_full_pct", {})
    err_rows = "".join(f"<li>{_e(k)}: {_e(fmt(v))} % from the full model at the end of the hold</li>"
                       for k, v in errs.items())
    note = ""
    if h.get("half_is_a_level"):
        note = "<p class='not-shown'>The half load is one of the stored load levels: the interpolation is exact there by construction.</p>"
    return (f"<p>|u| of the loaded node under {fmt(h.get('force_n'))} N ({_e(h.get('model', ''))}); load levels "
            f"{_e(', '.join(fmt(v) for v in h.get('levels_n', [])))} N.</p>"
            + _table(["estimate", "|u(0+)| [mm]", "|u(end of hold)| [mm]"], rows)
            + (f"<ul>{err_rows}</ul>" if err_rows else "") + note)


def _section_benchmark(r: dict[str, Any]) -> str:
    b = r.get("benchmark", {})
    rows = [[row.get("what"), row.get("median_s"), row.get("p90_s"), row.get("rate_hz"), row.get("n")]
            for row in b.get("rows", [])]
    return (_table(["operation", "median time [s]", "90th percentile [s]", "rate [Hz]", "samples"], rows)
            + f"<p class='meta'>The paper's mixed method ran at 500 Hz; haptics needs 400-1000 Hz. "
              f"{_e(b.get('note', ''))}</p>")


def _section_phases(r: dict[str, Any]) -> str:
    rows = [[p.get("name"), p.get("wall_s"), "cached" if p.get("cached") else "computed"] for p in r.get("phases", [])]
    return _table(["phase", "wall time [s]", ""], rows)


def render(results: dict[str, Any]) -> str:
    """The report page for a results document (see :data:`viscera.report.reproduce.SCHEMA`)."""
    r = results
    title = "Viscera: reproduction of the founding paper's experiments"
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f"<p class='meta'>viscera {_e(r.get('viscera_version'))}, {_e(r.get('created'))}; results in "
        f"<a href='results.json'>results.json</a> (schema <code>{_e(r.get('schema'))}</code>). "
        "Units: mm, N, s, Hz.</p>",
        "<h2>Summary</h2>", _section_summary(r),
        "<h2 id='table'>Full model versus reduced model</h2>", _section_table(r),
        "<h2 id='phenomena'>Phenomena</h2>",
        "<p>For each claim of the paper: what it reports, what this run measured, and whether the "
        "phenomenon appears here. Our liver is a phantom and our element is recorded above, so numbers "
        "need not equal the paper's.</p>",
        _section_phenomena(r),
        "<h2 id='figures'>Figures</h2>", _section_figures(r),
        "<h2 id='stiffness'>Stiffness candidates</h2>", _section_stiffness(r),
        "<h2 id='creep'>Creep</h2>", _section_creep(r),
        "<h2 id='half-load'>Half load</h2>", _section_half(r),
        "<h2 id='benchmark'>Online rate</h2>", _section_benchmark(r),
        "<h2 id='phases'>Phase wall times</h2>", _section_phases(r),
        "<h2 id='config'>Configuration</h2>",
        f"<pre>{_e(json.dumps(r.get('config', {}), indent=2, sort_keys=True))}</pre>",
        "</body></html>",
    ]
    return "\n".join(parts)


def write_html(path: str | Path, results: dict[str, Any]) -> Path:
    """Writes :func:`render` of ``results`` to ``path`` (atomically: a partial page never replaces a
    good one) and returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(render(results), encoding="utf-8")
    tmp.replace(path)
    return path
