"""The HTML page of ``viscera reproduce``: one self-contained file beside its PNG figures.

:func:`render` turns the results document (the dict written to ``results.json``, schema
:data:`viscera.report.results_json.SCHEMA`) into HTML; :func:`write_html` writes it. The page has
inline CSS and no scripts or external resources; figures are ``<img>`` tags with paths relative to
the page (``figures/fig2_creep.png``), so the output directory can be copied or zipped as a whole.

Only the keys the page shows are read; every value is escaped; a missing or not-applicable
value is an em dash. Sections: provenance (mesh hash, commit, machine; a warning when the mesh is not
the shipped default), summary, the train / select / test sets, the models (what each was trained
and selected on, its time per step), the errors of every model on every set, phenomena (each paper
claim, its evidence and verdict), figures (click to enlarge), stiffness candidates, creep, half
load, timing, phase timings, configuration.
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
figure { margin: 1.2em 0; } figure img { width: 100%; border: 1px solid #eee; cursor: zoom-in; }
.warn { background: #fff4e0; border: 1px solid #e0a040; padding: 0.5em 0.8em; }
figcaption { font-size: 0.9em; color: #444; }
.meta { color: #555; font-size: 0.9em; } code { background: #f6f6f6; padding: 0 0.2em; }
"""


def fmt(value: Any, digits: int = 4) -> str:
    """A number for a table cell: ``digits`` significant digits, an em dash for missing or not
    applicable, ``nan`` kept visible (a failed measurement must not look like a value)."""
    if value is None:
        return "\u2014"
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


def _section_provenance(r: dict[str, Any]) -> str:
    p = r.get("provenance", {})
    m, code, mach = p.get("mesh", {}), p.get("code", {}), p.get("machine", {})
    default = {True: "yes, the shipped default of this level", False: "NO", None: "unknown"}[m.get("is_default")]
    items = [
        f"Mesh sha256 <code>{_e(m.get('sha256'))}</code> ({_e(m.get('sha256_form'))}); {_e(m.get('n_nodes'))} nodes, "
        f"{_e(m.get('n_tets'))} tetrahedra; level {_e(m.get('level'))}; default mesh: {_e(default)}.",
        f"Code: viscera {_e(code.get('viscera_version'))}, commit <code>{_e(code.get('commit') or 'unknown')}</code>"
        + (" (with uncommitted changes)" if code.get("dirty") else "") + ".",
        f"Machine: {_e(mach.get('cpus'))} CPUs, load average before the run "
        f"{_e(', '.join(fmt(v, 3) for v in mach.get('load_average', [])))}; {_e(mach.get('platform'))}.",
        f"Total wall time {fmt(r.get('wall_s'), 3)} s.",
    ]
    warn = f"<p class='warn'>Warning: {_e(m['warning'])}</p>" if m.get("warning") else ""
    return warn + "<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>"


def _section_summary(r: dict[str, Any]) -> str:
    mesh, load = r.get("mesh", {}), r.get("load", {})
    items = [
        f"Mesh: liver phantom level {_e(mesh.get('level'))}, {_e(mesh.get('n_nodes'))} nodes, "
        f"{_e(mesh.get('n_tets'))} tetrahedra, {_e(mesh.get('n_dofs'))} dofs "
        f"({_e(mesh.get('n_fixed'))} fixed nodes), element <code>{_e(mesh.get('element'))}</code>, material "
        f"<code>{_e(mesh.get('material'))}</code>.",
        f"Load: {_e(fmt(load.get('force_n')))} N at node {_e(load.get('node'))} (the top surface node) along its "
        f"inward normal, held {_e(fmt(load.get('hold_s')))} s; ROI radius {_e(fmt(load.get('roi_radius_mm')))} mm; "
        f"probe radius {_e(fmt(load.get('probe_radius_mm')))} mm.",
    ]
    return "<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>"


def _section_sets(r: dict[str, Any]) -> str:
    rows = []
    for key, s in r.get("sets", {}).items():
        if not isinstance(s, dict):
            continue
        nodes = s.get("load_nodes", [])
        extra = f"; + {len(s['enrichment_nodes'])} enrichment nodes" if s.get("enrichment_nodes") else ""
        rows.append([key, s.get("label"), s.get("where"), s.get("n_cases"),
                     ", ".join(str(a) for a in nodes[:12]) + (" ..." if len(nodes) > 12 else "") + extra])
    skipped = r.get("sets", {}).get("probe_skipped")
    d = r.get("disjointness", {})
    verdict = ("The load nodes of train (with the enrichment), select, test and the paper case are disjoint."
               if d.get("disjoint") else f"The sets overlap: {d.get('overlaps')}")
    return (_table(["set", "what", "where", "cases", "load nodes"], rows, left=3)
            + (f"<p class='meta'>No probe set: {_e(skipped)}.</p>" if skipped else "")
            + f"<p class='meta'>{_e(verdict)} Every error below is labelled with its set and with the set's role "
              "for the model: <b>in-sample</b> (the model was trained and chosen on it), <b>select</b> (its "
              "stiffness was chosen on it) or <b>test</b> (nothing was chosen on it).</p>")


def _section_models(r: dict[str, Any]) -> str:
    rows = [[m.get("label"), m.get("trained_on"), m.get("selected_on"), m.get("stiffness"), m.get("n_modes"),
             m.get("time_s"), m.get("rate_hz"), m.get("time_includes")] for m in r.get("models", [])]
    return _table(["model", "trained on", "selected on", "stiffness", "modes", "time per step [s]", "rate [Hz]",
                   "what one timed step includes"], rows, left=4)


_SET_ORDER = ("paper", "select", "test_patch", "test_surface", "probe")


def _section_table(r: dict[str, Any]) -> str:
    labels = {m.get("key"): m.get("label") for m in r.get("models", [])}
    rows = []
    for e in r.get("evaluation", []):
        rows.append([labels.get(e.get("model"), e.get("model")), e.get("set"), e.get("role"), e.get("n_cases"),
                     e.get("l2_pct"), e.get("l2_worst_pct"), e.get("loaded_pct"), e.get("max_nodal_mm"),
                     e.get("force_pct"), e.get("paper")])
    head = ["model", "set", "role", "cases", "L2 mean [%]", "L2 worst [%]", "loaded point, worst [%]",
            "max nodal error [mm]", "force error at the loaded point, worst [%]", "paper"]
    pc = r.get("paper_case", {})
    note = (f"<p class='meta'>Errors against the full nonlinear model on the same loads (static). Loaded point: "
            f"the displacement along the force at the loaded node (probe: patch-weighted), signed (negative = too "
            f"stiff). Force error: the force the model needs to push the loaded point as far as the full model does, "
            f"relative to the true force (what a position-controlled haptic device renders). Paper case: the full "
            f"model moves the loaded node {_e(fmt(pc.get('full_loaded_mm')))} mm along the force (paper: "
            f"4.5 mm).</p>")
    return _table(head, rows, left=3) + note


def _section_phenomena(r: dict[str, Any]) -> str:
    rows = []
    for p in r.get("phenomena", []):
        rows.append("<tr>" + "".join([
            f'<td class="l">{_e(p.get("claim"))}</td>',
            f'<td class="l">{_e(p.get("paper"))}</td>',
            f'<td class="l">{_e(p.get("ours"))}</td>',
            f'<td class="l">{_e(p.get("evidence"))}</td>',
            f'<td class="l">{_e(p.get("criterion"))}</td>',
            f'<td class="l">{_verdict(p.get("shown"))}</td>',
        ]) + "</tr>")
    if not rows:
        return "<p>No phenomena were assessed.</p>"
    head = "".join(f'<th class="l">{h}</th>' for h in ("paper claim", "paper", "this run", "evidence", "criterion",
                                                        "verdict"))
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def _section_figures(r: dict[str, Any]) -> str:
    out = []
    for f in r.get("figures", []):
        out.append(f'<figure id="{_e(f.get("id"))}"><a href="{_e(f.get("file"))}" target="_blank">'
                   f'<img src="{_e(f.get("file"))}" alt="{_e(f.get("title"))}"></a>'
                   f'<figcaption><b>{_e(f.get("title"))}.</b> {_e(f.get("caption", ""))}</figcaption></figure>')
    return "".join(out) or "<p>No figures.</p>"


def _stiffness_table(st: dict[str, Any]) -> str:
    rows = [[c.get("name"), c.get("l2_error_pct"), c.get("max_l2_error_pct"), c.get("max_error_mm"),
             "selected" if c.get("name") == st.get("best") else None] for c in st.get("candidates", [])]
    return _table(["candidate K", "mean L2 [%]", "worst L2 [%]", "max nodal error [mm]", ""], rows)


def _section_stiffness(r: dict[str, Any]) -> str:
    st = r.get("stiffness", {})
    out = ["<p>Candidate stiffness matrices K for K_r = B^T K B: the initial matrix and the tangents of the "
           "solution steps, ranked by the mean relative L2 error on the set they are chosen on.</p>",
           f"<h3>Paper protocol ({_e(st.get('protocol', ''))})</h3>", _stiffness_table(st)]
    if st.get("design"):
        out += [f"<h3>Design protocol (chosen on the {_e(st['design'].get('selected_on', ''))})</h3>",
                _stiffness_table(st["design"])]
    return "".join(out)


def _section_creep(r: dict[str, Any]) -> str:
    c = r.get("creep", {})
    rows = [[n.get("label"), n.get("node"), n.get("distance_mm"), n.get("instant_mm"), n.get("final_mm"),
             n.get("ratio_full"), n.get("final_reduced_mm"), n.get("ratio_reduced")] for n in c.get("nodes", [])]
    head = ["node", "index", "distance to N [mm]", "|u(0+)| full [mm]", "|u(end)| full [mm]",
            "creep ratio full", "|u(end)| reduced [mm]", "creep ratio replay"]
    small = c.get("small_load", {})
    extra = ""
    if small:
        extra = (f"<p>Small load {fmt(small.get('force_n'))} N at N: creep ratio {fmt(small.get('ratio'))} "
                 f"(linear theory at the end of the hold {fmt(c.get('linear_ratio_end'))}, 1/g_inf = "
                 f"{fmt(c.get('inv_g_inf'))}); at {fmt(c.get('force_n'))} N: {fmt(c.get('ratio_loaded_full'))}. "
                 f"Linear theory leaves {fmt(100 * c['remaining_linear'] if c.get('remaining_linear') is not None else None, 3)} % "
                 f"of the creep to come after {fmt(c.get('duration_s'))} s.</p>")
    return _table(head, rows, left=1) + extra


def _section_half(r: dict[str, Any]) -> str:
    h = r.get("half_load", {})
    fi, ff = h.get("instant_mm", {}), h.get("final_mm", {})
    paper = {"full": 2.1, "linear": 2.7, "interpolated": 2.25}
    rows = [[k, fi.get(k), ff.get(k), paper[k]] for k in ("full", "linear", "interpolated")]
    errs = h.get("error_vs_full_pct", {})
    err_rows = "".join(f"<li>{_e(k)}: {_e(fmt(v))} % from the full model at the end of the hold</li>"
                       for k, v in errs.items())
    levels = ", ".join(fmt(v) for v in h.get("levels_n", []))
    note = (f"<p class='meta'>The interpolation is exact by construction at the fitted levels ({_e(levels)} N): only "
            f"a load between them tests it. {fmt(h.get('force_n'))} N "
            + ("<b>is a fitted level</b>: this check proves nothing." if h.get("half_is_a_level")
               else "is not a fitted level.") + "</p>")
    return (f"<p>|u| of the loaded node under {fmt(h.get('force_n'))} N ({_e(h.get('model', ''))}).</p>"
            + _table(["estimate", "|u(0+)| [mm]", "|u(end of hold)| [mm]", "paper (elastic) [mm]"], rows)
            + (f"<ul>{err_rows}</ul>" if err_rows else "") + note)


def _section_benchmark(r: dict[str, Any]) -> str:
    b = r.get("benchmark", {})
    rows = [[row.get("what"), row.get("includes"), row.get("median_s"), row.get("p10_s"), row.get("p90_s"),
             row.get("rate_hz"), row.get("n")] for row in b.get("rows", [])]
    return (_table(["operation", "what one call includes", "median [s]", "10th pct. [s]", "90th pct. [s]",
                    "rate [Hz]", "samples"], rows, left=2)
            + f"<p class='meta'>The paper's mixed method ran at 500 Hz; haptics needs 400-1000 Hz. "
              f"{_e(b.get('note', ''))}</p>")


def _section_phases(r: dict[str, Any]) -> str:
    rows = [[p.get("name"), p.get("wall_s"), "cached" if p.get("cached") else "computed"] for p in r.get("phases", [])]
    return _table(["phase", "wall time [s]", ""], rows)


def render(results: dict[str, Any]) -> str:
    """The report page for a results document (see :data:`viscera.report.results_json.SCHEMA`)."""
    r = results
    title = "Viscera: reproduction of the founding paper's experiments"
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f"<p class='meta'>viscera {_e(r.get('viscera_version'))}, {_e(r.get('created'))}; results in "
        f"<a href='results.json'>results.json</a> (schema <code>{_e(r.get('schema'))}</code>). "
        "Units: mm, N, s, Hz.</p>",
        "<h2 id='provenance'>Provenance</h2>", _section_provenance(r),
        "<h2>Summary</h2>", _section_summary(r),
        "<h2 id='sets'>Train, select and test sets</h2>", _section_sets(r),
        "<h2 id='models'>Models</h2>", _section_models(r),
        "<h2 id='table'>Errors of every model on every set</h2>", _section_table(r),
        "<h2 id='phenomena'>Phenomena</h2>",
        "<p>For each claim of the paper: what it reports, what this run measured, on which evidence, and whether "
        "the phenomenon appears here. Our liver is a phantom and our element is recorded above, so numbers "
        "need not equal the paper's.</p>",
        _section_phenomena(r),
        "<h2 id='figures'>Figures</h2>", _section_figures(r),
        "<h2 id='stiffness'>Stiffness candidates</h2>", _section_stiffness(r),
        "<h2 id='creep'>Creep</h2>", _section_creep(r),
        "<h2 id='half-load'>Half load</h2>", _section_half(r),
        "<h2 id='benchmark'>Timing (same run, medians)</h2>", _section_benchmark(r),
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
