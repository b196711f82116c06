"""Experiment outputs (viscera.experiments.outputs, plots): the VTU + PVD field series read back
with meshio in the documented units, per-element strain energy that integrates to the model's
energy, von Mises stress, the CSV/JSON histories and the summary, the plots."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import viscera as vc
from viscera.experiments import ExperimentSpec, run_experiment, strain_energy_density, von_mises
from viscera.experiments.outputs import read_pvd, write_atomic
from viscera.experiments.spec import dumps_toml

BOX = Path(__file__).resolve().parent.parent / "examples" / "experiments" / "box_creep.toml"


@pytest.fixture(scope="module")
def creep_run(tmp_path_factory: pytest.TempPathFactory):
    """box_creep for 6 s with a frame every 2 steps (frames at t = 0, 2, 4, 6 s)."""
    doc = tomllib.loads(BOX.read_text())
    doc["experiment"]["duration_s"] = 6.0
    doc["record"]["fields_every"] = 2
    out = tmp_path_factory.mktemp("creep")
    return run_experiment(ExperimentSpec.from_dict(doc, "test"), out, show_progress=False)


def test_pvd_indexes_the_frames_with_their_physical_times(creep_run) -> None:
    out = creep_run.out
    frames = read_pvd(out / "fields.pvd")
    assert [t for t, _ in frames] == [0.0, 2.0, 4.0, 6.0]
    assert all((out / f).is_file() for _, f in frames)
    assert creep_run.summary["files"]["frames"] == 4


def test_vtu_frames_hold_the_fields_in_their_units(creep_run) -> None:
    s, h, out = creep_run.setup, creep_run.history, creep_run.out
    for t, file in read_pvd(out / "fields.pvd"):
        m = meshio.read(out / file)
        np.testing.assert_allclose(m.points, s.mesh.points * 1e3, rtol=1e-15)  # mm
        np.testing.assert_array_equal(m.cells_dict["tetra"], s.mesh.tets)
        assert set(m.point_data) == {"displacement_mm", "reaction_N"}
        assert set(m.cell_data) == {"cauchy_stress_Pa", "von_mises_Pa", "strain_energy_density_J_m3", "volume_ratio"}
        k = h.time.index(t)
        u_mm = m.point_data["displacement_mm"]
        np.testing.assert_allclose(u_mm[h.nodes], h.displacement[k] * 1e3, rtol=1e-12)
        sig = m.cell_data["cauchy_stress_Pa"][0]
        assert sig.shape == (s.mesh.n_tets, 6)
        np.testing.assert_allclose(m.cell_data["von_mises_Pa"][0], von_mises(sig), rtol=1e-12)
        w = m.cell_data["strain_energy_density_J_m3"][0]
        assert w.max() > 0 and np.all(w >= 0)  # loaded from t = 0+: strained everywhere near the load
        # The supports carry the load: reactions on the fixed nodes sum to minus the 20 mN force.
        np.testing.assert_allclose(m.point_data["reaction_N"][s.fixed].sum(axis=0), [0, 0, 0.02], atol=1e-8)
    # Stress magnitudes of a few kPa at most under 20 mN on a 1 cm^2 bar: Pa, not kPa or MPa.
    assert 10.0 < m.cell_data["von_mises_Pa"][0].max() < 1e4


def test_vtu_stress_is_the_engines_relaxed_cauchy_stress(creep_run) -> None:
    s = creep_run.setup
    state = s.model.new_state()
    solver = vc.Solver()
    solver.quasi_static(s.model, state, 0.0, 1.0, ramp_steps=4)
    for t in (1.0, 2.0):
        solver.quasi_static(s.model, state, t, 1.0)
    m = meshio.read(creep_run.out / "fields" / "step_0002.vtu")
    np.testing.assert_allclose(m.cell_data["cauchy_stress_Pa"][0], s.model.fields(state)["cauchy"],
                               rtol=1e-6, atol=1e-6 * np.abs(m.cell_data["cauchy_stress_Pa"][0]).max())


@pytest.mark.parametrize("element", ["tet4", "tet4anp"])
@pytest.mark.parametrize("law", ["liver", "neo_hookean", "mooney_rivlin"])
def test_element_strain_energy_integrates_to_the_model_energy(element: str, law: str) -> None:
    material = {"liver": vc.Material.liver(),
                "neo_hookean": vc.Material.neo_hookean_from_young_poisson(5e3, 0.45),
                "mooney_rivlin": vc.Material.mooney_rivlin(600.0, 300.0, 1e6)}[law]
    mesh = vc.Mesh.box_grid([4, 2, 2], [0.02, 0.01, 0.01])
    x = mesh.points
    rng = np.random.default_rng(3)
    u = 0.08 * 0.01 * rng.standard_normal(x.shape)  # a rough field: J varies from element to element
    model = vc.Model(mesh, material, element=element, fixed=np.flatnonzero(x[:, 0] == 0).tolist())
    w = strain_energy_density(model, material, u)
    assert w.shape == (mesh.n_tets,) and np.all(w >= 0)
    energy = model.assemble(u, tangent=False)["energy"]
    assert float(mesh.volumes @ w) == pytest.approx(energy, rel=1e-10)


def test_strain_energy_density_of_a_homogeneous_stretch_is_the_law() -> None:
    # Uniaxial isochoric stretch l: W = sum C_i0 (l^2 + 2/l - 3)^i for the liver law, every element.
    mesh = vc.Mesh.box_grid([2, 2, 2], [1.0, 1.0, 1.0])
    lam = 1.2
    f = np.diag([lam, lam**-0.5, lam**-0.5])
    u = mesh.points @ (f - np.eye(3)).T
    model = vc.Model(mesh, vc.Material.liver(), fixed=np.flatnonzero(mesh.points[:, 0] == 0).tolist())
    i1 = lam**2 + 2.0 / lam
    c = [883.8, 1707.9, 1449.9, 2691.8, 1757.5]
    exact = sum(ci * (i1 - 3.0) ** (i + 1) for i, ci in enumerate(c))
    np.testing.assert_allclose(strain_energy_density(model, vc.Material.liver(), u), exact, rtol=1e-9)


def test_von_mises_of_uniaxial_stress_and_pure_shear() -> None:
    s = np.array([[5.0, 0, 0, 0, 0, 0], [0, 0, 0, 2.0, 0, 0], [3.0, 3.0, 3.0, 0, 0, 0]])
    np.testing.assert_allclose(von_mises(s), [5.0, 2.0 * np.sqrt(3.0), 0.0], atol=1e-12)


def test_history_csv_and_json_agree_with_units(creep_run) -> None:
    out, h = creep_run.out, creep_run.history
    lines = (out / "history.csv").read_text().splitlines()
    head = lines[0].split(",")
    n = h.nodes[0]
    assert head[:6] == ["time_s", "force_N", f"n{n}_ux_mm", f"n{n}_uy_mm", f"n{n}_uz_mm", f"n{n}_u_mm"]
    rows = np.loadtxt(out / "history.csv", delimiter=",", skiprows=1)
    assert rows.shape == (7, 2 + 4 * len(h.nodes) + 1)
    np.testing.assert_allclose(rows[:, 5], np.linalg.norm(rows[:, 2:5], axis=1), rtol=1e-8)
    np.testing.assert_allclose(rows[:, 1], 0.02)
    js = json.loads((out / "history.json").read_text())
    assert js["format"] == "viscera-experiment-history" and js["nodes"][0] == n and js["roles"][0] == "loaded"
    np.testing.assert_allclose(np.asarray(js["displacement_mm"])[:, 0], rows[:, 2:5], rtol=1e-8)
    np.testing.assert_allclose(js["positions_mm"][0], creep_run.setup.mesh.points[n] * 1e3, rtol=1e-9)


def test_summary_reports_the_key_numbers(creep_run) -> None:
    s = json.loads((creep_run.out / "summary.json").read_text())
    r = s["results"]
    u = creep_run.history.magnitude_mm(0)
    assert r["instantaneous_mm"] == pytest.approx(u[0]) and r["final_mm"] == pytest.approx(u[-1])
    assert r["creep_ratio"] == pytest.approx(u[-1] / u[0])
    assert s["mesh"]["nodes"] == 81 and s["mesh"]["tets"] == 192 and len(s["mesh"]["sha256"]) == 64
    assert s["mesh"]["element"] == "tet4anp" and s["complete"] is True
    assert s["load"]["position_mm"] == pytest.approx([20.0, 5.0, 10.0])
    assert s["newton_iterations"]["total"] == sum(creep_run.history.iterations)
    assert s["solver_timings_s"]["factorisations"] >= 1 and s["wall_time_s"] > 0


def test_plots_are_pngs(creep_run, tmp_path: Path) -> None:
    from viscera.experiments.plots import plot_history

    assert (creep_run.out / "creep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    h = creep_run.history
    h.reaction_along = [1.0 - 0.1 * k for k in range(len(h))]
    for kind in ("relaxation", "ramp"):
        p = plot_history(h, kind, tmp_path / f"{kind}.png", g_inf=0.3461, title=kind)
        assert p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 10_000


def test_atomic_write_leaves_no_temporary_file(tmp_path: Path) -> None:
    write_atomic(tmp_path / "a.txt", "one")
    write_atomic(tmp_path / "a.txt", "two")
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"] and (tmp_path / "a.txt").read_text() == "two"


def test_compact_toml_round_trips() -> None:
    doc = {"a": {"s": 'quote " and \\ back', "x": 1e-9, "i": -3, "b": True, "v": [0.0, -1.0],
                 "t": {"box": {"min": [1, 2, 3], "max": [4.5, 5, 6]}}, "odd key": 1}}
    assert tomllib.loads(dumps_toml(doc)) == doc
