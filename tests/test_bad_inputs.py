"""Bad inputs found by fuzzing the API, the CLI and the files: each gets a clear error naming the
file or argument and the fix, never an abort, a hang, an escape or a silently wrong result."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

import viscera as vc
from conftest import nodes_at
from viscera.cli import main
from viscera.exceptions import ExperimentError

ROOT = Path(__file__).resolve().parent.parent
BOX = ROOT / "examples" / "experiments" / "box_creep.toml"


def _cantilever(mesh: vc.Mesh, **kw) -> vc.Model:
    tip = nodes_at(mesh, 0, float(mesh.points[:, 0].max()))
    return vc.Model(mesh, vc.Material.liver(), prony=vc.Prony.liver(), fixed=nodes_at(mesh, 0, 0.0),
                    loads=[vc.Load.nodal_force(tip, [0.0, 0.0, 1e-3 / len(tip)])], **kw)


# ----------------------------------------------------------------------------------------------
# Aborts and panics


@pytest.mark.parametrize("cells", [[2000] * 3, [2**21] * 3, [100_000] * 3])
def test_huge_box_grids_raise_a_mesh_error_with_the_size(cells: list[int]) -> None:
    with pytest.raises(vc.MeshError, match=r"tetrahedra .*limits are .* nodes and 50000000 tetrahedra"):
        vc.Mesh.box_grid(cells, [1.0, 1.0, 1.0])


def test_a_toml_box_beyond_the_limit_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "huge.toml"
    text = BOX.read_text()
    assert "cells = [8, 2, 2]" in text
    bad.write_text(text.replace("cells = [8, 2, 2]", "cells = [100000, 100000, 100000]"))
    assert main(["simulate", str(bad), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "box_grid with [100000, 100000, 100000] cells" in err and "Traceback" not in err


# ----------------------------------------------------------------------------------------------
# Escapes


@pytest.mark.parametrize("content", [b"", b"<?xml version='1.0'?><VTKFile type='UnstructuredGrid'", b"\x00\x01\x02" * 50])
def test_read_mesh_of_an_empty_truncated_or_wrong_file_raises_mesh_error(tmp_path: Path, content: bytes) -> None:
    from viscera.meshing.io import read_mesh

    path = tmp_path / "organ.vtu"
    path.write_bytes(content)
    try:
        read_mesh(path)
    except vc.MeshError as e:
        assert "organ.vtu" in str(e) and ".vtu" in str(e) and "re-export" in str(e)
    except SystemExit:  # pragma: no cover - the defect
        pytest.fail("read_mesh raised SystemExit")
    else:  # pragma: no cover
        pytest.fail("no error")


def test_the_cli_reports_an_unreadable_mesh_as_a_viscera_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "organ.vtu"
    path.write_bytes(b"<?xml version='1.0'?><VTKFile type='UnstructuredGrid'")
    assert main(["mesh", "check", str(path)]) != 0
    err = capsys.readouterr().err
    assert "cannot read" in err and "organ.vtu" in err and "hint:" in err and "SystemExit" not in err


# ----------------------------------------------------------------------------------------------
# Hangs


def test_ctrl_c_interrupts_a_static_solve_between_increments() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    state = model.new_state()
    # 1e6 increments take far longer than the 0.2 s before the interrupt arrives. The kernel
    # delivers it (an interval timer whose SIGALRM runs Python's own SIGINT handler), so it does
    # not wait for a Python thread to get the GIL: a timer thread could starve on a busy machine
    # while the solve takes the GIL back between increments.
    previous = signal.signal(signal.SIGALRM, signal.default_int_handler)
    signal.setitimer(signal.ITIMER_REAL, 0.2)
    try:
        with pytest.raises(KeyboardInterrupt):
            vc.Solver().static(model, state, n_steps=vc.MAX_LOAD_STEPS)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)
    full = model.new_state()
    vc.Solver().static(model, full, n_steps=2)
    # Stopped part-way: the state holds a converged fraction of the load, not all of it.
    part, whole = np.abs(state.displacement).max(), np.abs(full.displacement).max()
    assert 0.0 < part < 0.99 * whole


def test_quasi_static_refuses_a_step_count_that_would_never_end() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    with pytest.raises(vc.ParameterError, match=r"dt = 1e-300 s .* t_end = 1 s .*larger dt"):
        vc.Solver().quasi_static(model, model.new_state(), 1.0, 1e-300)


# ----------------------------------------------------------------------------------------------
# Silent wrong results


def test_duplicated_tetrahedra_and_a_mesh_listed_twice_are_refused() -> None:
    m = vc.Mesh.box_grid([2, 2, 2], [0.02, 0.02, 0.02])
    p, t = m.points, m.tets
    with pytest.raises(vc.MeshError, match="duplicated element"):
        vc.Mesh(p, np.vstack([t, t[3:4, [1, 0, 3, 2]]]))
    with pytest.raises(vc.MeshError, match="listed twice"):
        vc.Mesh(np.vstack([p, p]), np.vstack([t, t + len(p)]))


@pytest.mark.parametrize("scale", [1e200, 1e-120, 1e6])
def test_coordinates_out_of_range_for_metres_are_refused_with_a_units_hint(scale: float) -> None:
    m = vc.Mesh.box_grid([2, 2, 2], [0.02, 0.02, 0.02])
    with pytest.raises(vc.MeshError, match="metres"):
        vc.Mesh(m.points * scale, m.tets)


def test_a_nodal_force_repeating_a_node_is_refused() -> None:
    with pytest.raises(vc.BoundaryConditionError, match="node 9 more than once"):
        vc.Load.nodal_force([9, 9], [0.0, 0.0, 1.0])


def test_conflicting_dirichlet_values_on_one_dof_are_refused() -> None:
    mesh = vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01])
    left, right = nodes_at(mesh, 0, 0.0), nodes_at(mesh, 0, 0.02)
    pull = [vc.Dirichlet(right, "x", [1e-3, 0, 0]), vc.Dirichlet(right, "x", [2e-3, 0, 0])]
    with pytest.raises(vc.BoundaryConditionError, match="different values"):
        vc.Model(mesh, vc.Material.liver(), fixed=left, dirichlet=pull)
    vc.Model(mesh, vc.Material.liver(), fixed=left, dirichlet=[pull[0], pull[0]])  # identical: merged


def test_a_non_finite_displacement_is_refused() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    state = model.new_state()
    u = np.zeros((model.n_nodes, 3))
    u[3, 1] = np.nan
    with pytest.raises(vc.ParameterError, match="node 3"):
        state.displacement = u


def test_saved_states_are_checksummed() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    state = model.new_state()
    vc.Solver().quasi_static(model, state, 0.2, 0.1)
    data = bytearray(state.to_bytes())
    data[len(data) // 2] ^= 0x01
    with pytest.raises(vc.StateMismatchError, match="checksum"):
        model.state_from_bytes(bytes(data))


def test_relaxation_and_time_functions_refuse_undefined_times() -> None:
    with pytest.raises(vc.ParameterError, match="t = -1 s"):
        vc.Prony.liver().relaxation(-1.0)
    with pytest.raises(vc.ParameterError, match="NaN"):
        vc.TimeFunction.ramp(0.0, 1.0)(float("nan"))
    assert vc.TimeFunction.ramp(0.0, 2.0)(1.0) == 0.5


# ----------------------------------------------------------------------------------------------
# Data


def test_an_interrupted_quasi_static_keeps_what_it_recorded() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    state = model.new_state()
    seen = []

    def stop(t: float, iterations: int) -> None:
        seen.append(t)
        if len(seen) == 6:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as info:
        vc.Solver().quasi_static(model, state, 2.0, 0.1, ramp_steps=2, record_nodes=[5], callback=stop)
    history = info.value.history
    assert len(history["time"]) == 6 and history["displacement"].shape == (6, 1, 3)
    assert history["time"][-1] == pytest.approx(state.time)
    np.testing.assert_array_equal(history["displacement"][-1, 0], state.displacement[5])


# ----------------------------------------------------------------------------------------------
# Unclear errors


def test_random_bytes_as_toml_material_or_info_target_name_the_file(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from viscera.materials import MaterialFileError, load_material

    junk = tmp_path / "junk.toml"
    junk.write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(ExperimentError, match="junk.toml is not a text file"):
        from viscera.experiments import load_experiment

        load_experiment(junk)
    with pytest.raises(MaterialFileError, match="junk.toml is not a text file"):
        load_material(junk)
    assert main(["info", str(junk)]) == 2
    assert "junk.toml is not a text file" in capsys.readouterr().err


def test_deeply_nested_toml_is_a_clear_error(tmp_path: Path) -> None:
    from viscera.experiments import load_experiment

    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ExperimentError, match="nested too deeply"):
        load_experiment(deep)


def test_a_coefficient_given_as_a_string_names_the_key(tmp_path: Path) -> None:
    from viscera.materials import MaterialFileError, load_material, preset

    doc = preset("liver").to_dict()
    doc["hyperelastic"]["coefficients_pa"][1] = "1707.9"
    import tomli_w

    path = tmp_path / "m.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(MaterialFileError, match=r"coefficients_pa must be a number .*'1707.9' \(str\)"):
        load_material(path)


def test_counts_and_indices_out_of_range_name_the_argument() -> None:
    model = _cantilever(vc.Mesh.box_grid([2, 1, 1], [0.02, 0.01, 0.01]))
    with pytest.raises(ValueError, match="n_steps = -3"):
        vc.Solver().static(model, model.new_state(), n_steps=-3)
    with pytest.raises(ValueError, match=r"nodes\[0\] = 18446744073709551616"):
        vc.Load.nodal_force([2**64], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="ramp_steps"):
        vc.Solver().quasi_static(model, model.new_state(), 1.0, 0.1, ramp_steps=2**70)
    with pytest.raises(ValueError, match="max_iterations = 18446744073709551616"):
        vc.Solver(max_iterations=2**64)
    with pytest.raises(ValueError, match="max_cutbacks = -1"):
        vc.Solver(max_cutbacks=-1)
    with pytest.raises(TypeError, match="max_iterations must be an integer"):
        vc.Solver(max_iterations=2.5)


def _run_box(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    assert main(["simulate", str(BOX), "--out", str(out), "--duration", "2", "--no-progress"]) == 0
    return out


def test_damaged_checkpoints_are_refused_with_the_file_and_the_fix(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from viscera.experiments.run import read_checkpoint

    out = _run_box(tmp_path)
    ck = out / "checkpoint.npz"
    good = ck.read_bytes()
    for damaged in (good[: len(good) // 2], os.urandom(len(good))):
        ck.write_bytes(damaged)
        with pytest.raises(ExperimentError) as info:
            read_checkpoint(ck)
        assert "checkpoint.npz" in str(info.value) and "--overwrite" in info.value.hint
        assert "zip file" not in str(info.value) and "unsafely" not in str(info.value)
    # A NaN written into the recorded history (a valid archive) does not resume.
    ck.write_bytes(good)
    summary = (out / "summary.json").read_text()
    data, meta = read_checkpoint(ck)
    data = {k: v for k, v in data.items()}
    data["time"] = data["time"].copy()
    data["time"][-1] = np.nan
    np.savez(ck, **data)
    assert main(["simulate", str(out / "inputs.toml"), "--out", str(out), "--resume", "--duration", "3",
                 "--no-progress"]) == 2
    assert "non-finite" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == summary  # the finished run's summary is left alone


def test_damaged_reduced_model_files_name_the_file(tmp_path: Path) -> None:
    from viscera.rom.reduced_model import ReducedModelFileError, _read

    junk = tmp_path / "junk.vrom"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(ReducedModelFileError, match="junk.vrom is not a viscera reduced model") as info:
        _read(junk)
    assert "unsafely" not in str(info.value)
    arrays = {k: np.ones((2, 2)) for k in ("basis", "k_r", "eigenvalues", "points", "tets", "surface_triangles",
                                            "surface_nodes", "fixed")}
    arrays["k_r"][0, 1] = np.nan
    from viscera.rom.reduced_model import FORMAT, VERSION

    nan = tmp_path / "nan.vrom"
    with nan.open("wb") as f:
        np.savez(f, meta=np.frombuffer(json.dumps({"format": FORMAT, "version": VERSION}).encode(), np.uint8), **arrays)
    with pytest.raises(ReducedModelFileError, match="k_r hold NaN"):
        _read(nan)


def test_a_damaged_store_case_is_detected_reported_and_solved_again(tmp_path: Path) -> None:
    from test_rom_store import bar_problem
    from viscera.exceptions import StoreDamagedError
    from viscera.rom.design import design_cases
    from viscera.rom.store import SnapshotStore, describe
    from viscera.rom.train import train

    problem = bar_problem()
    store = SnapshotStore.create(tmp_path / "s.zarr", problem, design_cases(problem, 3, magnitude_n=(0.01, 0.02), seed=1),
                                 n_increments=2)
    assert train(store, scheduler="serial", progress=False).done == 3
    good = store.case(1).displacements.copy()
    # Delete the displacement chunk of case 1: Zarr reads the missing chunk back as zeros.
    chunks = [p for p in (store.path / "cases" / "000001" / "displacements").rglob("*") if p.is_file()
              and p.name != "zarr.json"]
    assert chunks
    for p in chunks:
        p.unlink()
    with pytest.raises(StoreDamagedError, match="case 1 .* damaged"):
        store.case(1)
    with pytest.raises(StoreDamagedError):
        store.snapshot_matrix()
    text = describe(store.path)
    assert "2 complete" in text and "1 damaged" in text and "damaged case 1" in text
    summary = train(store, scheduler="serial", progress=False)
    assert summary.done == 1 and not store.damaged()
    np.testing.assert_allclose(store.case(1).displacements, good, rtol=1e-9, atol=1e-15)


def test_an_experiment_time_step_that_would_never_finish_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", str(BOX), "--dt", "1e-300", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "dt_s = 1e-300 s" in err and "larger dt_s" in err


def test_recording_fields_beyond_memory_is_refused_before_running() -> None:
    model = _cantilever(vc.Mesh.box_grid([4, 4, 4], [0.02, 0.02, 0.02]))
    with pytest.raises(vc.ParameterError, match=r"would hold .* GB"):
        vc.Solver().quasi_static(model, model.new_state(), 1e6, 0.1, record_fields=True)
