"""viscera.fitting and `viscera fit`: the homogeneous model is the engine's, fits recover known
materials, invalid results and bad data are rejected, and the material file round-trips."""

from __future__ import annotations

import importlib.util
import math
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from scipy.optimize import brentq

import viscera as vc
from viscera.fitting import (
    CreepData,
    DataError,
    FitError,
    RelaxationData,
    UniaxialData,
    UnstableFitError,
    check_stability,
    fit,
    fit_creep,
    fit_hyperelastic,
    fit_prony,
    predict,
    read_relaxation_csv,
    read_uniaxial_csv,
)
from viscera.fitting import homogeneous as hm
from viscera.materials import LIVER_COEFFICIENTS_PA as C, LIVER_G as G, LIVER_TAU_S as TAU, load_material

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "05_fit_material.py"


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("fit_material_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _lateral_free(material: vc.Material, lam: float) -> float:
    """Engine nominal stress P_11 = lambda S_11 at F = diag(lambda, s, s) with S_22(s) = 0."""
    s = brentq(lambda s: material.evaluate(np.diag([lam, s, s]))[1][1, 1], 0.3, 3.0, xtol=1e-14)
    return lam * material.evaluate(np.diag([lam, s, s]))[1][0, 0]


# ----------------------------------------------------------------------------------------------
# The homogeneous model is the engine's


def test_uniaxial_stress_matches_engine_within_the_compressibility_error() -> None:
    for lam in (0.7, 0.85, 1.15, 1.4):
        p = float(hm.uniaxial_nominal_stress(lam, C))
        errors = []
        for ratio in (1e3, 1e5):
            mat = vc.Material.reduced_polynomial(list(C), kappa=ratio * 2 * C[0])
            errors.append(abs(_lateral_free(mat, lam) / p - 1.0))
        # kappa = 1000 mu: the difference is of the order of the volumetric strain |sigma|/kappa ...
        assert errors[0] < 3.0 * abs(lam * p) / (1e3 * 2 * C[0]), (lam, errors)
        # ... and it vanishes like 1/kappa in the incompressible limit.
        assert errors[1] < 0.03 * errors[0] + 1e-9, (lam, errors)


def test_cauchy_stiffness_is_the_derivative_of_cauchy_stress() -> None:
    lam, h = np.linspace(0.6, 1.6, 11), 1e-6
    fd = (hm.uniaxial_cauchy_stress(lam + h, C) - hm.uniaxial_cauchy_stress(lam - h, C)) / (2 * h)
    np.testing.assert_allclose(hm.uniaxial_cauchy_stiffness(lam, C), fd, rtol=1e-6)


def test_ramp_and_hold_matches_an_engine_run_step_for_step() -> None:
    # A one-cell cube in homogeneous uniaxial tension, ramped to 25% over 0.5 s and held, nearly
    # incompressible (kappa = 1e5 mu): the engine's QLV stress is our recurrence at the same steps.
    mesh = vc.Mesh.box_grid([1, 1, 1], [1.0, 1.0, 1.0])
    x = mesh.points
    on = lambda axis, v: np.flatnonzero(np.isclose(x[:, axis], v)).tolist()  # noqa: E731
    model = vc.Model(mesh, vc.Material.reduced_polynomial(list(C), kappa=1e5 * 2 * C[0]),
                     prony=vc.Prony(list(zip(G, TAU))),
                     dirichlet=[vc.Dirichlet(on(0, 0.0), "x"), vc.Dirichlet(on(1, 0.0), "y"),
                                vc.Dirichlet(on(2, 0.0), "z"),
                                vc.Dirichlet(on(0, 1.0), "x", [0.25, 0.0, 0.0], vc.TimeFunction.ramp(0.0, 0.5))])
    state, solver, dt = model.new_state(), vc.Solver(), 0.1
    times, sigma = [0.0], [0.0]
    while state.time < 4.0 - 1e-9:
        solver.quasi_static(model, state, state.time + dt, dt)
        times.append(state.time)
        sigma.append(model.fields(state)["cauchy"][:, 0].mean())
    t = np.array(times)
    lam = 1.0 + 0.25 * np.clip(t / 0.5, 0.0, 1.0)
    ours = lam * hm.qlv_nominal_stress(t, lam, C, G, TAU, substeps=1)
    np.testing.assert_allclose(ours[1:], np.array(sigma)[1:], rtol=1e-4)
    # A Fung convolution of the nominal stress (not the engine's model) differs by 5x more than that
    # during the ramp, so the comparison above can tell them apart.
    pe = hm.uniaxial_nominal_stress(lam, C)
    a, b = hm.recurrence_coefficients(np.diff(t, prepend=0.0), G, TAU)
    h, fung = np.zeros(2), []
    for n in range(t.size):
        h = a[n] * h + b[n] * (pe[n] - (pe[n - 1] if n else 0.0))
        fung.append((1 - sum(G)) * pe[n] + h.sum())
    assert np.max(np.abs(lam[1:] * np.array(fung[1:]) / np.array(sigma[1:]) - 1.0)) > 5e-4


def test_step_relaxation_is_g_of_t_times_the_elastic_stress() -> None:
    t = np.linspace(0.0, 30.0, 61)
    p = hm.qlv_nominal_stress(t, np.full(t.size, 1.3), C, G, TAU)
    prony = vc.Prony(list(zip(G, TAU)))
    np.testing.assert_allclose(p / hm.uniaxial_nominal_stress(1.3, C), [prony.relaxation(s) for s in t], rtol=1e-12)


def test_creep_solution_carries_the_load_it_was_solved_for() -> None:
    t = np.concatenate([np.linspace(0, 1, 11), np.linspace(1.5, 120, 80)])
    load = 800.0 * np.clip(t / 0.5, 0, 1)
    lam = hm.qlv_creep_stretch(t, load, C, G, TAU, substeps=1)
    np.testing.assert_allclose(hm.qlv_nominal_stress(t, lam, C, G, TAU, substeps=1), load, atol=1e-6)
    assert np.all(np.diff(lam[t > 0.5]) > 0)  # it creeps
    # fully relaxed (t >> tau2): the long-term law g_inf P_e carries the load
    assert hm.uniaxial_nominal_stress(lam[-1], C) * (1 - sum(G)) == pytest.approx(800.0, rel=1e-4)


# ----------------------------------------------------------------------------------------------
# Fits recover known materials


def test_liver_defaults_are_fitted_back_from_noisy_synthetic_tests(tmp_path: Path) -> None:
    module = _example()
    uni_csv, rel_csv = module.make_data(tmp_path)
    uni, rel = read_uniaxial_csv(uni_csv), read_relaxation_csv(rel_csv)
    with pytest.warns(UserWarning) as record:
        result = fit(uniaxial=uni, relaxation=rel, n_terms=5, n_prony=2)
    assert any("not all identifiable" in str(w.message) for w in record)
    # The fitted curves follow the noise-free truth to well within the 1% noise.
    for d in (uni, rel):
        truth = predict(d, C, G, TAU)
        rms_truth = math.sqrt(np.mean(truth**2))
        assert math.sqrt(np.mean((result.predict(d) - truth) ** 2)) < 0.5 * module.NOISE * rms_truth
    for d in result.datasets:  # residual RMS is the noise level, R^2 close to 1
        assert 0.7 * module.NOISE < d.rms_relative < 1.3 * module.NOISE
        assert d.r2 > 0.99
    assert result.shear_modulus_pa == pytest.approx(2 * C[0], rel=0.03)
    truth_values = [*C, *G, *TAU]
    for est, true in zip(result.parameters, truth_values):
        assert est.ci_low <= true <= est.ci_high, est
    for name, true in zip(("g1", "g2", "tau1", "tau2"), (*G, *TAU)):
        assert result.estimate(name).value == pytest.approx(true, rel=0.05)
    # The higher coefficients are poorly identified, and the result says so.
    assert result.condition_number > 100
    assert result.estimate("C50").stderr > 0.5 * C[4]


def test_exact_data_are_fitted_exactly() -> None:
    lam = np.linspace(0.8, 1.3, 25)
    result = fit_hyperelastic(lam, hm.uniaxial_nominal_stress(lam, [900.0, 1500.0]), 2)
    np.testing.assert_allclose(result.coefficients_pa, [900.0, 1500.0], rtol=1e-6)
    assert result.datasets[0].r2 == pytest.approx(1.0)


def test_weights_change_the_fit() -> None:
    rng = np.random.default_rng(0)
    lam = np.linspace(0.8, 1.3, 30)
    p = hm.uniaxial_nominal_stress(lam, C) * (1 + 0.05 * rng.standard_normal(lam.size))
    w = np.where(lam > 1.0, 10.0, 1.0)
    plain = fit_hyperelastic(lam, p, 1)
    weighted = fit_hyperelastic(lam, p, 1, weights=w)
    assert plain.coefficients_pa[0] != pytest.approx(weighted.coefficients_pa[0], rel=1e-3)


def test_creep_test_recovers_the_prony_series_with_known_elasticity() -> None:
    rng = np.random.default_rng(3)
    t = np.concatenate([np.linspace(0.0, 2.0, 21), np.linspace(2.5, 40.0, 36)])
    lam = hm.qlv_creep_stretch(t, np.full(t.size, 1000.0), C, G, TAU)
    noisy = lam + 0.002 * (lam[-1] - 1) * rng.standard_normal(t.size)
    result = fit_creep(t, noisy, 2, nominal_stress_pa=1000.0, coefficients_pa=C)
    assert result.names == ["g1", "g2", "tau1", "tau2"]
    np.testing.assert_allclose(result.g, G, rtol=0.05)
    np.testing.assert_allclose(result.tau_s, TAU, rtol=0.1)


def test_normalised_relaxation_fits_g_of_t_only() -> None:
    t = np.geomspace(0.01, 60.0, 80)
    prony = vc.Prony(list(zip(G, TAU)))
    result = fit_prony(t, [prony.relaxation(s) for s in t], 2, stretch=1.1, normalised=True)
    np.testing.assert_allclose(result.g, G, rtol=1e-5)
    np.testing.assert_allclose(result.tau_s, TAU, rtol=1e-5)
    with pytest.raises(FitError, match="no hyperelastic coefficients"):
        result.to_material("g-only")


# ----------------------------------------------------------------------------------------------
# Invalid results and bad data are rejected


def test_a_softening_fit_is_rejected_with_the_reason() -> None:
    # A curve that softens at large stretch (W1 = 1000 - 1600 (I1 - 3) vanishes at I1 - 3 = 0.625)
    # is fitted well by two terms but is unstable within the checked range: rejected.
    lam = np.linspace(0.8, 1.4, 40)
    p = hm.uniaxial_nominal_stress(lam, [1000.0, -800.0])
    with pytest.raises(UnstableFitError, match="decreases with stretch") as err:
        fit_hyperelastic(lam, p, 2)
    assert err.value.hint and "fewer" in err.value.hint
    assert err.value.result is not None and err.value.result.coefficients_pa[1] == pytest.approx(-800.0, rel=1e-4)
    assert isinstance(err.value, vc.MaterialError)
    # the same data over a small range, without margin, pass: the check is range-dependent
    small = lam <= 1.1
    fit_hyperelastic(lam[small], p[small], 2, stability_margin=0.0)


def test_stability_conditions() -> None:
    with pytest.raises(UnstableFitError, match="mu = 2 C10"):
        check_stability([-10.0, 500.0])
    with pytest.raises(UnstableFitError, match="sum to"):
        check_stability([1000.0], [0.6, 0.5], [1.0, 2.0])
    with pytest.raises(UnstableFitError, match="negative"):
        check_stability([1000.0], [-0.1], [1.0])
    with pytest.raises(UnstableFitError, match="not positive"):
        check_stability([1000.0], [0.1], [0.0])
    check_stability(C, G, TAU, (0.3, 3.0))  # the paper's liver is stable far beyond its data


@pytest.mark.parametrize(("text", "match"), [
    ("stretch,nominal_stress_pa\n1.0,0\n1.1,nan\n", "line 3"),
    ("# comment\nstretch,nominal_stress_pa\n1.0,0\n-0.1,5\n", r"stretch -0\.1 <= 0 at line 4"),
    ("stretch,nominal_stress_pa\n1.0,abc\n", r"line 2, column nominal_stress_pa: 'abc'"),
    ("stretch,stress\n1.0,0\n", "unknown column 'stress'"),
    ("strain,nominal_stress_pa,stretch\n0,0,1\n", "not both"),
])
def test_bad_uniaxial_csv_names_the_row(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "u.csv"
    path.write_text(text)
    with pytest.raises(DataError, match=match):
        read_uniaxial_csv(path)


def test_bad_relaxation_data_names_the_row(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    path.write_text("time_s,nominal_stress_pa\n0,10\n1,9\n0.5,8\n")
    with pytest.raises(DataError, match=r"not increasing at line 4"):
        read_relaxation_csv(path, stretch=1.2)
    path.write_text("time_s,nominal_stress_pa\n0,10\n1,9\n")
    with pytest.raises(DataError, match="stretch of the test is unknown") as err:
        read_relaxation_csv(path)
    assert err.value.hint and "--stretch" in err.value.hint


def test_too_few_points_for_the_parameters() -> None:
    lam = np.linspace(0.9, 1.2, 5)
    with pytest.raises(DataError, match="5 data points for 5 parameters"):
        fit_hyperelastic(lam, hm.uniaxial_nominal_stress(lam, C), 5)


def test_prony_terms_without_time_data_are_refused() -> None:
    lam = np.linspace(0.9, 1.2, 20)
    with pytest.raises(FitError, match="no data depend on time"):
        fit(uniaxial=UniaxialData(lam, hm.uniaxial_nominal_stress(lam, C)), n_terms=2, n_prony=2)


def test_unit_columns_are_converted(tmp_path: Path) -> None:
    lam = np.array([0.9, 1.0, 1.2])
    p = hm.uniaxial_nominal_stress(lam, C)
    path = tmp_path / "u.csv"
    path.write_text("strain,cauchy_stress_kpa\n" + "".join(f"{a - 1},{a * b / 1e3}\n" for a, b in zip(lam, p)))
    d = read_uniaxial_csv(path)
    np.testing.assert_allclose(d.stretch, lam)
    np.testing.assert_allclose(d.nominal_stress_pa, p, atol=1e-9)


def test_ramp_time_defines_the_stretch_history(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    path.write_text("time_s,nominal_stress_kpa\n0.05,0.1\n0.3,1\n5,0.6\n")
    d = read_relaxation_csv(path, stretch=1.2, ramp_time_s=0.1)
    np.testing.assert_allclose(d.stretch, [1.1, 1.2, 1.2])
    t, lam, idx = d.grid()
    assert 0.1 in t and 0.0 in t and np.allclose(t[idx], d.time_s)
    np.testing.assert_allclose(d.nominal_stress_pa, [100.0, 1000.0, 600.0])


# ----------------------------------------------------------------------------------------------
# Material file and command line


def test_material_file_round_trips_and_builds_an_engine_material(tmp_path: Path) -> None:
    t = np.linspace(0, 20, 60)
    rel = RelaxationData(t, hm.qlv_nominal_stress(t, np.full(t.size, 1.2), C, G, TAU), np.full(t.size, 1.2))
    lam = np.linspace(0.8, 1.3, 30)
    uni = UniaxialData(lam, hm.uniaxial_nominal_stress(lam, C))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = fit(uniaxial=uni, relaxation=rel, n_terms=3, n_prony=2)
    spec = result.to_material("liver-fit", bulk_modulus_pa=2e6)
    path = spec.save(tmp_path / "m.toml")
    back = load_material(path)
    assert back.name == "liver-fit"
    np.testing.assert_allclose(back.parameters["coefficients_pa"], result.coefficients_pa)
    np.testing.assert_allclose(back.g, result.g)
    np.testing.assert_allclose(back.tau_s, result.tau_s)
    assert back.fit["parameters"]["C10"]["ci95"][0] <= result.coefficients_pa[0]
    material = back.material()
    assert material.bulk_modulus == pytest.approx(2e6)
    assert material.shear_modulus == pytest.approx(2 * result.coefficients_pa[0])
    assert back.prony() is not None and back.prony().g_inf == pytest.approx(result.g_inf)


def test_cli_fits_the_example_csvs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from viscera.cli import main

    data = EXAMPLE.parent / "data"
    out, png = tmp_path / "liver_fit.toml", tmp_path / "fit.png"
    code = main(["fit", "--uniaxial", str(data / "liver_uniaxial.csv"), "--relaxation",
                 str(data / "liver_relaxation.csv"), "--terms", "5", "--prony", "2", "-o", str(out),
                 "--plot", str(png)])
    assert code == 0
    text = capsys.readouterr().out
    assert "95% confidence interval" in text and "tau2" in text and "RMS residual" in text
    spec = load_material(out)
    assert spec.name == "liver_fit" and len(spec.g) == 2
    assert 2 * spec.parameters["coefficients_pa"][0] == pytest.approx(2 * C[0], rel=0.03)
    assert png.stat().st_size > 1000


def test_cli_errors_are_one_line_with_a_hint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from viscera.cli import main

    rel = tmp_path / "r.csv"
    rel.write_text("time_s,nominal_stress_pa\n0,10\n1,9\n2,8.5\n")
    assert main(["fit", "--relaxation", str(rel), "-o", str(tmp_path / "m.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("viscera fit: error:") and "stretch" in err[0]
    assert err[1].strip().startswith("hint:")
    assert not (tmp_path / "m.toml").exists()
    # an unstable optimum is refused and nothing is written
    lam = np.linspace(0.8, 1.4, 40)
    uni = tmp_path / "u.csv"
    uni.write_text("stretch,nominal_stress_pa\n" + "".join(
        f"{a},{b}\n" for a, b in zip(lam, hm.uniaxial_nominal_stress(lam, [1000.0, -800.0]))))
    assert main(["fit", "--uniaxial", str(uni), "--terms", "2", "-o", str(tmp_path / "m.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "physically invalid" in err[0] and "fewer" in err[1]
    assert not (tmp_path / "m.toml").exists()


def test_creep_data_model_is_the_creep_solution() -> None:
    t = np.linspace(0, 10, 21)
    d = CreepData.ramp_hold(t, np.ones(t.size), 500.0, ramp_time_s=1.0)
    lam = predict(d, C, G, TAU)
    assert lam[0] == pytest.approx(1.0) and np.all(np.diff(lam) > 0)
