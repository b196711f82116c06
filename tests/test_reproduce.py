"""`viscera reproduce` (python/viscera/report): figures, HTML page, results JSON, phenomena, and one
small end-to-end run on the coarse liver phantom (level -1).

The pure parts are checked on synthetic data with known answers; the end-to-end run uses tiny
settings (6 + 2 cases, 3 modes, one sampled creep node besides the top node, 4 s of creep) in this
process (``scheduler="serial"``), so it takes well under a minute.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import viscera as vc
from viscera.report import figures as F
from viscera.report.html import render, write_html
from viscera.report.reproduce import (
    SCHEMA,
    TABLE_KEYS,
    ReproduceConfig,
    assess_phenomena,
    linear_creep_ratio,
    reproduce,
    time_calls,
    write_results,
)

LIVER_TERMS = [(0.5054, 0.5784), (0.1485, 6.8863)]


# ----------------------------------------------------------------------------------------------
# pure helpers


def test_linear_creep_ratio_starts_at_one_and_tends_to_inverse_g_inf():
    r = linear_creep_ratio(LIVER_TERMS, np.array([0.0, 1e4]))
    assert r[0] == pytest.approx(1.0, abs=1e-12)
    assert r[1] == pytest.approx(1.0 / 0.3461, rel=1e-9)


def test_linear_creep_ratio_solves_the_volterra_equation():
    # Independent check: step int_0^t G(t - s) dJ(s) = 1 with the exact exponential integrator of a
    # piecewise-linear J (second order in dt), and compare at t = 5 s.
    g = np.array([a for a, _ in LIVER_TERMS])
    tau = np.array([b for _, b in LIVER_TERMS])
    g_inf, dt, steps = 1.0 - g.sum(), 1e-3, 5000
    e = np.exp(-dt / tau)
    c = (1.0 - e) * tau / dt
    j_prev, h = 1.0, g * 1.0
    for _ in range(steps):
        j = (1.0 - np.sum(e * h - g * c * j_prev)) / (g_inf + np.sum(g * c))
        h = e * h + g * c * (j - j_prev)
        j_prev = j
    assert linear_creep_ratio(LIVER_TERMS, 5.0) == pytest.approx(j_prev, rel=1e-5)


def test_linear_creep_ratio_rejects_a_series_without_long_term_modulus():
    with pytest.raises(ValueError, match="sum g_k < 1"):
        linear_creep_ratio([(0.7, 1.0), (0.4, 2.0)], 1.0)


def test_time_calls_reports_median_and_rate():
    out = time_calls(lambda i: sum(range(100)), 50, warmup=2)
    assert out["n"] == 50 and out["median_s"] > 0
    assert out["rate_hz"] == pytest.approx(1.0 / out["median_s"])
    assert out["p10_s"] <= out["median_s"] <= out["p90_s"]


def test_config_validation_names_the_bad_setting():
    with pytest.raises(ValueError, match="n_modes"):
        ReproduceConfig(n_modes=0).validate()
    with pytest.raises(ValueError, match="creep_dt_s"):
        ReproduceConfig(creep_duration_s=1.0, creep_dt_s=0.5).validate()
    ReproduceConfig().validate()
    ReproduceConfig.quick().validate()


def _synthetic_results(**over) -> dict:
    """A results document with the keys assess_phenomena reads, numbers chosen per case."""
    doc = {
        "pod": {"eigenvalues_m2": [8e-1, 3.5e-4, 2.1e-7]},
        "stiffness": {"best": "tangent at 0.5 N",
                      "candidates": [{"name": "tangent at 0.5 N", "l2_error_pct": 17.0},
                                     {"name": "initial", "l2_error_pct": 22.0}]},
        "table": [{"key": "full", "loaded_node_mm": 4.5}, {"key": "p_best", "loaded_node_mm": 5.28}],
        "creep": {"inv_g_inf": 2.889, "linear_ratio_end": 2.75, "duration_s": 20.0, "force_n": 1.0,
                  "ratio_loaded_full": 1.6, "late_growth_share": 0.02,
                  "small_load": {"force_n": 0.02, "ratio": 2.7},
                  "nodes": [{"label": "N", "ratio_full": 1.6}, {"label": "N1", "ratio_full": 1.62}]},
        "half_load": {"force_n": 0.5, "unit_force_n": 1.0, "unit_ratio": 1.6,
                      "instant_mm": {"full": 2.1, "linear": 2.7, "interpolated": 2.25},
                      "final_mm": {"full": 3.4, "linear": 4.3, "interpolated": 3.5},
                      "error_vs_full_pct": {"interpolated": 3.0}},
        "benchmark": {"rows": [{"key": "full", "rate_hz": 2.0}, {"key": "all", "rate_hz": 800.0},
                               {"key": "surface", "rate_hz": 2000.0}]},
    }
    doc.update(over)
    return doc


def test_phenomena_of_the_paper_numbers_are_all_shown():
    verdicts = {p["id"]: p["shown"] for p in assess_phenomena(_synthetic_results())}
    expected = {"eigen_decay", "best_k", "reduced_softer", "creep_small_load", "creep_nonlinear",
                "neighbours_creep", "creep_over", "half_interp", "half_linear_over", "creep_scales", "rate"}
    assert expected <= set(verdicts)
    assert all(verdicts[k] is True for k in expected), verdicts


def test_phenomena_say_when_a_claim_does_not_appear():
    doc = _synthetic_results(
        stiffness={"best": "initial", "candidates": [{"name": "initial", "l2_error_pct": 22.0},
                                                     {"name": "tangent", "l2_error_pct": 30.0}]},
        half_load={"force_n": 0.5, "unit_force_n": 1.0, "unit_ratio": 1.6,
                   "instant_mm": {"full": 2.1, "linear": 2.3, "interpolated": 1.5},
                   "final_mm": {"full": 4.0, "interpolated": 3.0}},
        benchmark={"rows": [{"key": "full", "rate_hz": 2.0}, {"key": "all", "rate_hz": 100.0}]},
    )
    verdicts = {p["id"]: p["shown"] for p in assess_phenomena(doc)}
    assert verdicts["best_k"] is False
    assert verdicts["half_interp"] is False
    assert verdicts["creep_scales"] is False  # 4.0 / 2.1 = 1.9 vs 1.6
    assert verdicts["rate"] is False


def test_phenomena_without_three_eigenvalues_are_not_assessed():
    verdicts = {p["id"]: p["shown"] for p in assess_phenomena(_synthetic_results(pod={"eigenvalues_m2": [1.0]}))}
    assert verdicts["eigen_decay"] is None


def test_results_json_replaces_non_finite_numbers_and_lists_them(tmp_path):
    doc = write_results(tmp_path / "r.json", {"a": [1.0, float("nan")], "b": {"c": np.float64(np.inf)},
                                              "d": np.arange(3)})
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert doc["non_finite"] == ["$.a[1]", "$.b.c"]
    assert json.loads(text)["d"] == [0, 1, 2]


# ----------------------------------------------------------------------------------------------
# figures and the page


def _box():
    m = vc.Mesh.box_grid([6, 3, 2], [0.12, 0.06, 0.04])
    x = m.points
    u = np.zeros_like(x)
    u[:, 2] = -2e-3 * x[:, 0] / 0.12
    return x, np.asarray(m.boundary_faces()), u


def test_figures_write_pngs(tmp_path):
    x, tri, u = _box()
    t = np.linspace(0.0, 20.0, 41)
    paths = [
        F.creep_curve(tmp_path / "f2.png", t, 1e-3 * (2 - np.exp(-t)), force_n=1.0, node=3, reduced_m=1.1e-3 * (2 - np.exp(-t)),
                      hold_s=20.0, g_inf=0.3461),
        F.eigenvalue_spectrum(tmp_path / "f3.png", [("a", np.array([1e-1, 1e-4, 1e-7]), 2),
                                                    ("b", np.array([1e-2, 5e-3, 1e-3, 1e-4]), 4)]),
        F.surface_fields(tmp_path / "f4.png", x, tri, [F.SurfacePanel("full", u), F.SurfacePanel("reduced", 0.9 * u)],
                         title="box", loaded_node=int(np.argmax(x[:, 0])), force_m=np.array([0.0, 0.0, -1.0])),
        F.neighbour_creep(tmp_path / "f6.png", [F.Curve("N (full)", t, 1 + t / 20), F.Curve("N1 (full)", t, 1 + t / 21)],
                          reference=2.89),
        F.half_load(tmp_path / "f7.png", [F.Curve("full", t, 1e-3 + t * 1e-5)], force_n=0.5, unit_force_n=1.0,
                    bars={"full": 2.1e-3, "linear": 2.7e-3}),
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_surface_fields_rejects_a_field_of_the_wrong_shape(tmp_path):
    x, tri, u = _box()
    with pytest.raises(ValueError, match="shape"):
        F.surface_fields(tmp_path / "bad.png", x, tri, [F.SurfacePanel("full", u[:-1])], title="bad")


def test_figures_refuse_non_finite_data(tmp_path):
    t = np.linspace(0.0, 1.0, 5)
    with pytest.raises(ValueError, match="non-finite"):
        F.creep_curve(tmp_path / "f.png", t, np.array([0, 1, np.nan, 1, 1.0]), force_n=1.0, node=0)


def test_html_escapes_text_and_lists_figures_and_verdicts(tmp_path):
    doc = {"schema": SCHEMA, "table": [{"key": "full", "model": "<full>", "rel_l2_pct": 0.0}],
           "figures": [{"id": "fig2", "file": "figures/fig2_creep.png", "title": "Figure 2"}],
           "phenomena": assess_phenomena(_synthetic_results())}
    page = render(doc)
    assert "&lt;full&gt;" in page and "<full>" not in page
    assert 'src="figures/fig2_creep.png"' in page
    assert page.count('class="shown"') == len(doc["phenomena"])
    path = write_html(tmp_path / "report.html", doc)
    assert path.read_text(encoding="utf-8") == page


# ----------------------------------------------------------------------------------------------
# end to end on the coarse phantom


@pytest.fixture(scope="module")
def coarse_liver():
    """The default liver problem on the coarse phantom (meshed once for the module)."""
    from viscera.rom.problem import OrganProblem

    return OrganProblem.default_liver(level=-1)


@pytest.fixture(scope="module")
def run(tmp_path_factory, coarse_liver) -> tuple[Path, dict, float]:
    import time

    out = tmp_path_factory.mktemp("reproduce")
    cfg = ReproduceConfig.quick(n_cases=6, validation_cases=2, n_increments=2, n_modes=3, paper_increments=4,
                                creep_nodes=1, creep_duration_s=4.0, creep_dt_s=0.5, timing_steps=50,
                                scheduler="serial")
    t0 = time.perf_counter()
    doc = reproduce(cfg, out, problem=coarse_liver, progress=False)
    return out, doc, time.perf_counter() - t0


def test_reproduce_writes_report_figures_json_and_models(run):
    out, doc, _ = run
    for name in ("report.html", "results.json", "liver.vrom", "liver_paper.vrom", "train.zarr"):
        assert (out / name).exists(), name
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["schema"] == SCHEMA and on_disk["non_finite"] == []
    assert {f["id"] for f in doc["figures"]} == {"fig2", "fig3", "fig4", "fig5", "fig6", "fig7"}
    page = (out / "report.html").read_text(encoding="utf-8")
    for f in doc["figures"]:
        png = out / f["file"]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'src="{f["file"]}"' in page
    assert set(re.findall(r'src="([^"]+)"', page)) == {f["file"] for f in doc["figures"]}


def test_reproduce_table_has_every_entry_as_a_finite_number(run):
    _, doc, _ = run
    keys = [r["key"] for r in doc["table"]]
    assert keys == ["full", "p_init", "p_best", "d_init", "d_best"]
    for row in doc["table"]:
        for k in TABLE_KEYS:
            v = row[k]
            assert isinstance(v, (int, float)) and math.isfinite(v), (row["key"], k, v)
        assert row["time_per_solve_s"] > 0 and row["rate_hz"] == pytest.approx(1.0 / row["time_per_solve_s"])
    full = doc["table"][0]
    assert full["rel_l2_pct"] == 0.0 and full["loaded_node_mm"] > 0


def test_reproduce_reduced_errors_are_sane_percentages(run):
    _, doc, _ = run
    rows = {r["key"]: r for r in doc["table"]}
    for key in ("p_init", "p_best", "d_init", "d_best"):
        assert 0.0 < rows[key]["rel_l2_pct"] < 200.0, rows[key]
    # The paper protocol's basis holds the paper case itself: its error is a small percentage.
    assert rows["p_best"]["rel_l2_pct"] < 30.0


def test_reproduce_creep_and_phenomena_are_computed(run):
    _, doc, wall = run
    c = doc["creep"]
    assert c["small_load"]["ratio"] > 1.0 and c["ratio_loaded_full"] > 1.0
    # A small load creeps as linear viscoelasticity predicts (the engine's QLV, checked end to end).
    assert c["small_load"]["ratio"] == pytest.approx(c["linear_ratio_end"], rel=0.05)
    ids = {p["id"] for p in doc["phenomena"]}
    assert {"eigen_decay", "best_k", "creep_small_load", "half_interp", "rate"} <= ids
    assert all(p["shown"] in (True, False, None) for p in doc["phenomena"])
    assert [p["name"] for p in doc["phases"]][-1] == "report"
    assert wall > 0.0  # the wall time is recorded; a bound would be flaky on a shared machine


def test_reproduce_rerun_resumes_from_the_store(run, coarse_liver):
    out, _, _ = run
    cfg = ReproduceConfig.quick(n_cases=6, validation_cases=2, n_increments=2, n_modes=3, paper_increments=4,
                                creep_nodes=1, creep_duration_s=4.0, creep_dt_s=0.5, timing_steps=20,
                                scheduler="serial")
    doc = reproduce(cfg, out, problem=coarse_liver, progress=False)
    cached = {p["name"]: p["cached"] for p in doc["phases"]}
    assert cached["design model (build_reduced_model)"] and cached["paper protocol model"]
    assert cached["creep"] and cached["half load"]
