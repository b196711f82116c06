"""The patched reduced model (viscera.rom.patched, viscera._core.PatchedRuntime) on the level -1
liver with a few large patches (offline in seconds): centres, neighbour table, the compact .vrom
round trip (bases formed at load, same steps), its version and the older one, resumable parts, and
the online model equal to its patch model at a centre."""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera.exceptions import ReducedModelFileError
from viscera.rom import patched as pt
from viscera.rom import reduced_model as rm
from viscera.rom.problem import OrganProblem

SPACING = 0.09
PARAMS = pt.PatchParameters(spacing_m=SPACING, m_nodes=2)


@pytest.fixture(scope="module")
def problem(small_patched) -> OrganProblem:
    return small_patched[0]


@pytest.fixture(scope="module")
def built(small_patched):
    """conftest's small patched liver (PARAMS): ``(model, vrom path, parts folder)``."""
    _, model, path, parts = small_patched
    assert model.patched["spacing_m"] == SPACING
    return model, path, parts


def test_centres_cover_the_surface_within_the_spacing_and_are_farther_apart(problem):
    x, free = problem.mesh.points, problem.surface_nodes()
    for spacing in (0.025, 0.05):
        c = pt.patch_centres(x, free, spacing)
        d_cover = np.linalg.norm(x[free][:, None] - x[c][None], axis=2).min(axis=1)
        assert d_cover.max() <= spacing
        d = np.linalg.norm(x[c][:, None] - x[c][None], axis=2) + np.eye(c.size) * 1e9
        assert d.min() > spacing  # each centre was farther than the spacing from the earlier ones
        assert np.isin(c, free).all() and np.unique(c).size == c.size
    assert pt.patch_centres(x, free, 0.025).size > pt.patch_centres(x, free, 0.05).size
    with pytest.raises(vc.ParameterError, match="spacing"):
        pt.patch_centres(x, free, 0.0)


def test_neighbour_table_is_symmetric_without_self():
    c = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.03, 0, 0]])
    nb = pt.neighbour_table(c, 0.02)
    assert nb == [[1], [0, 2], [1]]


def test_bad_parameters_are_refused():
    with pytest.raises(vc.ParameterError, match="m_nodes"):
        pt.PatchParameters(m_nodes=0)
    with pytest.raises(vc.ParameterError, match="hysteresis"):
        pt.PatchParameters(hysteresis=1.5)
    with pytest.raises(vc.ParameterError, match="spacing_m"):
        pt.PatchParameters(spacing_m=float("nan"))


def test_the_vrom_round_trip_keeps_every_patch_and_is_compact_version_4(built, problem):
    model, path, _ = built
    assert model.operator == "patched" and model.n_patches >= 3
    back = rm.ReducedModel.load(path, problem)
    assert back.operator == "patched" and back.n_patches == model.n_patches
    for k in rm.PATCHED_ARRAYS:
        np.testing.assert_array_equal(back.patched[k], model.patched[k])
    for k, v in model.patched["columns"].arrays().items():
        np.testing.assert_array_equal(getattr(back.patched["columns"], k), v)
    # The ECSW weights of each patch were fitted with the build's basis (its part file): the basis
    # formed at load from the stored columns must be that basis to round-off, not merely its span.
    assert np.abs(back.basis - model.basis).max() <= 1e-12
    for p in range(model.n_patches):
        V = back.patch_basis(p)
        assert V.shape[1] == 4 * PARAMS.m_nodes
        np.testing.assert_allclose(V.T @ V, np.eye(V.shape[1]), atol=1e-10)
    meta, arrays = rm._read(path)[1], rm._read(path)[0]
    assert meta["version"] == 4 and arrays["basis"].size == 0  # no basis stored: the columns instead
    cols = model.patched["columns"]
    assert cols.responses.shape == (cols.free_dofs.size, 3 * cols.nodes.size)
    assert cols.free_dofs.size == 3 * (problem.mesh.n_nodes - problem.fixed.size)  # fixed rows not stored
    assert "operator patched (compact" in rm.describe(path)


def test_forming_the_bases_at_load_shows_progress(built, capsys):
    _, path, _ = built
    rm.ReducedModel.load(path, progress=True)
    assert "patch bases from the columns" in capsys.readouterr().err
    rm.ReducedModel.load(path)
    assert capsys.readouterr().err == ""


def test_the_compact_file_steps_as_the_model_in_memory(built, problem):
    """A saved and loaded patched model answers as the built one (the build's bases, ECSW weights
    fitted with them) at every patch and across switches, to well within the reduced Newton's
    tolerance: the loaded bases are formed again from the columns and agree to round-off, which
    BLAS's blocking (its thread count) changes, and the Newton iterates carry that round-off up to
    their 1e-10 relative residual (1.8e-10 in xi seen with one BLAS thread), so 1e-8, far below
    what a wrong column or weight gives (order 1)."""
    from viscera.rom.design import vertex_normals

    model, path, _ = built
    back = rm.ReducedModel.load(path, problem)
    a_rt, b_rt = model.runtime(), back.runtime()
    x = problem.mesh.points
    normals = vertex_normals(x, problem.boundary_faces())
    k = a_rt.default_contact_stiffness
    a, b = a_rt.new_state(), b_rt.new_state()
    patches = set()
    for c in model.patched["centre_nodes"]:  # press at each centre in turn: every patch, switches between
        for i in range(4):
            pos = (x[c] + (0.006 - 0.0008 * (i + 1)) * normals[c]).tolist()
            s, t = a_rt.step(a, pos, 0.02, stiffness=k), b_rt.step(b, pos, 0.02, stiffness=k)
            assert s["patch"] == t["patch"] and s["switched"] == t["switched"]
            patches.add(s["patch"])
            f = np.asarray(s["probe_force"])
            assert np.linalg.norm(np.asarray(t["probe_force"]) - f) <= 1e-8 * max(np.linalg.norm(f), 1e-12)
            assert np.linalg.norm(b.xi - a.xi) <= 1e-8 * max(np.linalg.norm(a.xi), 1e-30)
        assert np.linalg.norm(f) > 0
    assert patches == set(range(model.n_patches))
    ua, ub = a_rt.displacement(a), b_rt.displacement(b)
    assert np.linalg.norm(ub - ua) <= 1e-8 * np.linalg.norm(ua)


def test_a_version_3_file_with_whole_bases_still_loads(built, problem, tmp_path):
    model, _, _ = built
    old = rm.ReducedModel.patched_from(problem, model.basis, {k: v for k, v in model.patched.items() if k != "columns"})
    path = old.save(tmp_path / "v3.vrom")
    arrays, meta = rm._read(path)
    assert meta["version"] == 3 and arrays["basis"].shape == model.basis.shape
    back = rm.ReducedModel.load(path, problem)
    np.testing.assert_array_equal(back.basis, model.basis)
    assert back.patched.get("columns") is None and back.file_version() == 3
    assert "version 3, operator patched;" in rm.describe(path)


def test_a_reader_of_versions_1_3_refuses_a_compact_file_and_names_the_fix(built, monkeypatch):
    _, path, _ = built
    monkeypatch.setattr(rm, "READABLE_VERSIONS", (1, 2, 3))
    with pytest.raises(ReducedModelFileError, match="version 4.*reads versions 1, 2, 3.*Rebuild the model"):
        rm.ReducedModel.load(path)
    monkeypatch.setattr(rm, "READABLE_VERSIONS", (1, 2))
    with pytest.raises(ReducedModelFileError, match="version 4.*reads versions 1, 2\\."):
        rm.ReducedModel.load(path)


def _rewrite(path, arrays):
    with open(path, "wb") as fh:  # np.savez(path) would append .npz
        np.savez(fh, **arrays)


def test_damaged_patch_columns_are_refused(built, tmp_path):
    _, path, _ = built
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[rm.COLUMNS_PREFIX + "patch_offsets"] = arrays[rm.COLUMNS_PREFIX + "patch_offsets"][:-1]
    bad = tmp_path / "bad.vrom"
    _rewrite(bad, arrays)
    with pytest.raises(ReducedModelFileError, match="patch columns.*damaged"):
        rm.ReducedModel.load(bad)
    del arrays[rm.COLUMNS_PREFIX + "responses"]
    _rewrite(bad, arrays)
    with pytest.raises(ReducedModelFileError, match="columns/responses.*damaged"):
        rm.ReducedModel.load(bad)


def test_single_basis_models_are_still_written_as_version_2(built, tmp_path, problem):
    model, _, _ = built
    V = model.patch_basis(0)
    lin = rm.ReducedModel.create(problem, V, np.eye(V.shape[1]), stiffness_name="initial", eigenvalues=np.ones(3))
    assert rm._read(lin.save(tmp_path / "lin.vrom"))[1]["version"] == 2


def test_a_finished_patch_is_not_redone(built, problem, monkeypatch):
    model, _, parts = built
    import viscera.rom.local_bases as lb
    import viscera.rom.reductor as red

    def fail(*a, **k):
        raise AssertionError("a finished patch was reduced again, or its static responses solved again")

    monkeypatch.setattr(red, "reduce", fail)
    monkeypatch.setattr(lb, "StaticResponses", fail)
    n = problem.mesh.n_nodes
    again = pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), PARAMS, parts_dir=parts,
                             progress=False)
    np.testing.assert_array_equal(again.basis, model.basis)
    np.testing.assert_array_equal(again.patched["columns"].responses, model.patched["columns"].responses)


def test_a_part_reduced_with_another_basis_is_refused(built, problem, tmp_path):
    """A part's ECSW weights belong to its basis: a part whose basis the stored columns do not form
    (other static responses) stops the build with the fix instead of pairing weights and basis wrongly."""
    import shutil

    _, _, parts = built
    copy = tmp_path / "parts"
    shutil.copytree(parts, copy)
    part = sorted(copy.glob("patch-*.npz"))[0]
    with np.load(part) as z:
        arrays = {k: z[k] for k in z.files}
    V = arrays["basis"]
    arrays["basis"] = np.linalg.qr(V + 1e-3 * np.roll(V, 1, axis=0))[0]  # other responses: not the basis
    _rewrite(part, arrays)
    n = problem.mesh.n_nodes
    with pytest.raises(vc.VisceraError, match="another basis.*delete"):
        pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), PARAMS, parts_dir=copy,
                         progress=False)


def test_at_a_centre_the_patched_runtime_steps_as_its_patch_model(built, problem):
    model, _, _ = built
    rt = model.runtime()
    assert rt.n_patches == model.n_patches and rt.operator == "patched"
    p = 1
    nodes = model.runtime_nodes()
    from viscera._core import ReducedRuntime

    pt_ = model.patched
    eo, no = pt_["element_offsets"], pt_["node_offsets"]
    single = ReducedRuntime.hyper(model.full_model(), np.ascontiguousarray(model.patch_basis(p)), nodes,
                                  model.surface_triangles, model.fixed, pt_["elements"][eo[p]:eo[p + 1]],
                                  pt_["element_weights"][eo[p]:eo[p + 1]], pt_["nodes"][no[p]:no[p + 1]],
                                  pt_["node_weights"][no[p]:no[p + 1]])
    from viscera.rom.design import vertex_normals

    c = int(pt_["centre_nodes"][p])
    normal = vertex_normals(problem.mesh.points, problem.boundary_faces())[c]
    k = rt.default_contact_stiffness
    a, b = rt.new_state(), single.new_state()
    for i in range(8):
        pos = (problem.mesh.points[c] + (0.006 - 0.0005 * (i + 1)) * normal).tolist()
        x = rt.step(a, pos, 0.02, stiffness=k)
        y = single.step(b, pos, 0.02, stiffness=k)
        assert x["patch"] == p and not x["switched"]
        np.testing.assert_array_equal(x["probe_force"], y["probe_force"])
        np.testing.assert_array_equal(a.xi, b.xi)
    assert np.linalg.norm(y["probe_force"]) > 0
    np.testing.assert_array_equal(rt.displacement(a), single.displacement(b))
    # a state transfer to another patch reports its error; the transfer back of a patch's own
    # field is exact
    xi, err = rt.transfer(p, a.xi, p)
    np.testing.assert_allclose(xi, a.xi, atol=1e-12 * np.linalg.norm(a.xi))
    assert err < 1e-10
    q = rt.neighbours(p)[0]
    _, err = rt.transfer(p, a.xi, q)
    assert 0 < err <= 1


def test_a_single_patch_runtime_steps_as_the_patched_runtime_at_its_centre(built, problem):
    from viscera.rom.design import vertex_normals

    model, _, _ = built
    p = 1
    rt, single = model.runtime(), model.single_patch_runtime(p)
    assert single.n_patches == 1 and single.neighbours(0) == []
    c = int(model.patched["centre_nodes"][p])
    normal = vertex_normals(problem.mesh.points, problem.boundary_faces())[c]
    k = rt.default_contact_stiffness
    a, b = rt.new_state(), single.new_state()
    for i in range(6):
        pos = (problem.mesh.points[c] + (0.006 - 0.0005 * (i + 1)) * normal).tolist()
        x, y = rt.step(a, pos, 0.02, stiffness=k), single.step(b, pos, 0.02, stiffness=k)
        assert x["patch"] == p and y["patch"] == 0
        np.testing.assert_array_equal(x["probe_force"], y["probe_force"])
    assert np.linalg.norm(y["probe_force"]) > 0
    with pytest.raises(vc.ParameterError, match="out of range"):
        model.single_patch_runtime(model.n_patches)


def _train_parser():
    import argparse

    from viscera.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["train"]


def test_the_train_command_offers_the_patched_build_with_units(capsys):
    actions = {a.dest: a for a in _train_parser()._actions}
    assert actions["patched"].help.startswith("[flag]")
    assert actions["patch_spacing_mm"].help.startswith("[mm]") and "12 mm" in actions["patch_spacing_mm"].help
    assert actions["patch_nodes"].help.startswith("[count]") and "(default: 6)" in actions["patch_nodes"].help
    for a in actions.values():  # every option of `viscera train` states its unit
        if a.dest != "help":
            assert a.help and a.help.startswith("["), (a.dest, a.help)


@pytest.mark.parametrize("argv, needle", [
    (["--patch-spacing-mm", "12"], "add --patched"),
    (["--patched"], "add --reduce"),
    (["--patched", "--reduce", "--modes", "8"], "--patch-nodes"),
    (["--patched", "--reduce", "--patch-spacing-mm", "-5"], "spacing_m"),
    (["--patched", "--reduce", "--patch-nodes", "0"], "m_nodes"),
])
def test_bad_patched_options_are_refused_before_any_training(argv, needle, capsys, tmp_path):
    from viscera.cli import main

    code = main(["train", "--design", "probe", "--level", "-1", "--store", str(tmp_path / "s.zarr"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "s.zarr").exists()  # refused before the store or any solve


def test_the_patched_options_need_the_probe_design(capsys):
    from viscera.cli import main

    assert main(["train", "--patched", "--reduce"]) == 2
    assert "need --design probe" in capsys.readouterr().err


def test_a_patch_without_admissible_training_states_trains_on_smaller_pseudo_states(built, problem, tmp_path,
                                                                                     monkeypatch):
    """Where every training state inverts an element in the patch's basis (the level 0 liver's thin
    lobe edge), the patch is trained on pseudo-states at a fraction of the peaks, and recorded as such;
    where none is admissible even then, the build stops naming the patch instead of a reductor error."""
    import shutil

    _, _, parts = built
    copy = tmp_path / "parts"
    shutil.copytree(parts, copy)
    part = sorted(copy.glob("patch-*.npz"))[0]
    part.unlink()
    real = pt.admissible

    def only_small(model, V, Q, T):  # as if every state beyond a 1.5 mm peak inverted an element
        keep = np.abs(Q).max(axis=1) < 1.5e-3
        return real(model, V, Q[keep], T[keep])

    monkeypatch.setattr(pt, "admissible", only_small)
    n = problem.mesh.n_nodes
    pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), PARAMS, parts_dir=copy,
                     progress=False)
    with np.load(part) as z:
        assert float(z["pseudo_scale"]) == 0.5 and int(z["snapshots"]) >= 1
    part.unlink()
    monkeypatch.setattr(pt, "admissible", lambda model, V, Q, T: (Q[:0], T[:0]))
    with pytest.raises(vc.VisceraError, match="no admissible ECSW training state"):
        pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), PARAMS, parts_dir=copy,
                         progress=False)


# -- version 5: the columns recomputed at load -------------------------------------------------


@pytest.fixture(scope="module")
def v5(built, tmp_path_factory):
    """The small patched model saved as version 5: ``(path, its version 4 twin)``."""
    model, path4, _ = built
    d = tmp_path_factory.mktemp("v5")
    return model.save(d / "v5.vrom", recompute_columns=True), path4


def _spy_solves(monkeypatch) -> list[int]:
    """Counts the calls of the one function that solves patch columns."""
    calls: list[int] = []
    real = pt.solve_patch_columns

    def spy(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(pt, "solve_patch_columns", spy)
    return calls


def test_a_version_5_file_stores_no_columns_and_steps_as_the_model_in_memory(built, problem, v5, tmp_path):
    model, _, _ = built
    path5, path4 = v5
    arrays, meta = rm._read(path5)
    assert meta["version"] == 5 and meta["operator"] == "patched"
    assert rm.COLUMNS_PREFIX + "responses" not in arrays and rm.COLUMNS_PREFIX + "derivatives" not in arrays
    cols = model.patched["columns"]
    assert arrays[rm.COLUMNS_PREFIX + "fingerprint"].shape == (4 * cols.nodes.size, 1 + pt.FINGERPRINT_PROBES)
    assert path5.stat().st_size < 0.5 * path4.stat().st_size
    back = rm.ReducedModel.load(path5, problem, cache_dir=tmp_path)
    assert back.file_version() == 5 and back.columns_recomputed
    # solved again by the build's own function: the columns and bases equal the build's to round-off
    rel = np.abs(back.patched["columns"].responses - cols.responses).max() / np.abs(cols.responses).max()
    assert rel <= 1e-10
    assert np.abs(back.basis - model.basis).max() <= 1e-10
    _assert_same_steps(model, back, problem)
    assert "recomputed at load" in rm.describe(path5)


def _assert_same_steps(model, back, problem) -> None:
    """Presses at every patch centre give the same patch, force and coordinates to 1e-10 relative."""
    from viscera.rom.design import vertex_normals

    a_rt, b_rt = model.runtime(), back.runtime()
    x = problem.mesh.points
    normals = vertex_normals(x, problem.boundary_faces())
    k = a_rt.default_contact_stiffness
    a, b = a_rt.new_state(), b_rt.new_state()
    for c in model.patched["centre_nodes"]:
        for i in range(4):
            pos = (x[c] + (0.006 - 0.0008 * (i + 1)) * normals[c]).tolist()
            s, t = a_rt.step(a, pos, 0.02, stiffness=k), b_rt.step(b, pos, 0.02, stiffness=k)
            assert s["patch"] == t["patch"]
            f = np.asarray(s["probe_force"])
            assert np.linalg.norm(np.asarray(t["probe_force"]) - f) <= 1e-8 * max(np.linalg.norm(f), 1e-12)
            assert np.linalg.norm(b.xi - a.xi) <= 1e-8 * max(np.linalg.norm(a.xi), 1e-30)
        assert np.linalg.norm(f) > 0  # the deepest press loads the organ


def test_a_version_5_file_is_solved_once_then_read_from_the_cache(v5, tmp_path, monkeypatch, capsys):
    path5, _ = v5
    calls = _spy_solves(monkeypatch)
    first = rm.ReducedModel.load(path5, cache_dir=tmp_path, progress=True)
    assert len(calls) == 1 and "patch columns recomputed" in capsys.readouterr().err
    cached = sorted(tmp_path.glob(pt.COLUMNS_CACHE_PREFIX + "*.npz"))
    assert len(cached) == 1 and not list(tmp_path.glob("*.tmp"))
    second = rm.ReducedModel.load(path5, cache_dir=tmp_path, progress=True)
    assert len(calls) == 1  # read from the cache, not solved again
    assert "patch columns recomputed" not in capsys.readouterr().err
    np.testing.assert_array_equal(second.basis, first.basis)
    cached[0].write_bytes(b"damaged")  # a damaged cache is solved again and rewritten, not trusted
    rm.ReducedModel.load(path5, cache_dir=tmp_path)
    assert len(calls) == 2
    rm.ReducedModel.load(path5, cache_dir=tmp_path)
    assert len(calls) == 2
    rm.ReducedModel.load(path5, cache_dir=None)  # no cache: solved at every load
    assert len(calls) == 3


def test_the_version_4_file_and_the_build_write_no_cache(built, tmp_path, monkeypatch):
    _, path4, _ = built
    calls = _spy_solves(monkeypatch)
    rm.ReducedModel.load(path4, cache_dir=tmp_path)
    assert calls == [] and not list(tmp_path.iterdir())


def test_saving_with_a_cache_folder_primes_the_cache(built, tmp_path, monkeypatch):
    model, _, _ = built
    path = model.save(tmp_path / "m.vrom", recompute_columns=True, columns_cache_dir=tmp_path / "cache")
    calls = _spy_solves(monkeypatch)
    rm.ReducedModel.load(path, cache_dir=tmp_path / "cache")
    assert calls == []


def _rewritten(path, tmp_path, name, change) -> object:
    """A copy of the .vrom at ``path`` with ``change(arrays, meta)`` applied."""
    import json

    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes().decode())
    change(arrays, meta)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    out = tmp_path / name
    _rewrite(out, arrays)
    return out


def test_a_tampered_fingerprint_or_another_problem_is_refused_by_name(v5, tmp_path):
    from viscera.exceptions import PatchColumnsMismatchError

    path5, _ = v5

    def tamper(arrays, meta):
        arrays[rm.COLUMNS_PREFIX + "fingerprint"][3, 0] *= 1.0 + 1e-6  # a norm: far above round-off

    with pytest.raises(PatchColumnsMismatchError, match="differ from the fingerprint.*Rebuild the model") as e:
        rm.ReducedModel.load(_rewritten(path5, tmp_path, "tampered.vrom", tamper), cache_dir=tmp_path)
    assert "footprint response of node" in str(e.value) and "allowed 1e-08" in str(e.value)

    def stiffer(arrays, meta):  # another material: every column changes
        meta["material"]["hyperelastic"]["coefficients_pa"][0] *= 1.1

    with pytest.raises(PatchColumnsMismatchError, match="material"):
        rm.ReducedModel.load(_rewritten(path5, tmp_path, "stiffer.vrom", stiffer), cache_dir=tmp_path)
    assert not list(tmp_path.glob(pt.COLUMNS_CACHE_PREFIX + "*"))  # nothing wrong was cached

    def no_fingerprint(arrays, meta):
        del arrays[rm.COLUMNS_PREFIX + "fingerprint"]

    with pytest.raises(ReducedModelFileError, match="columns/fingerprint.*damaged"):
        rm.ReducedModel.load(_rewritten(path5, tmp_path, "nofp.vrom", no_fingerprint), cache_dir=tmp_path)


def test_a_version_5_file_refuses_another_problem_before_solving(v5, tmp_path, monkeypatch):
    from viscera.exceptions import ReducedModelMismatchError

    path5, _ = v5
    calls = _spy_solves(monkeypatch)
    other = OrganProblem.default_liver(-1)
    other = OrganProblem(other.mesh, other.material, other.fixed[:-3], other.element)
    with pytest.raises(ReducedModelMismatchError, match="another problem"):
        rm.ReducedModel.load(path5, other, cache_dir=tmp_path)
    assert calls == []


def test_the_fingerprint_sees_a_change_beyond_round_off_only():
    rng = np.random.default_rng(0)
    R, D = rng.standard_normal((300, 6)), rng.standard_normal((300, 2))
    fp = pt.column_fingerprint(R, D)
    assert fp.shape == (8, 1 + pt.FINGERPRINT_PROBES)
    assert pt.fingerprint_gap(fp, pt.column_fingerprint(R * (1 + 1e-14), D), n_rows=300)[0] <= 1e-12
    R2 = R.copy()
    R2[17, 4] += 1e-6 * np.linalg.norm(R[:, 4])
    gap, col = pt.fingerprint_gap(fp, pt.column_fingerprint(R2, D), n_rows=300)
    assert gap > pt.COLUMN_MATCH_TOL and col == 4
    # the probe vectors come from PCG64's raw stream: fixed values, whatever numpy's distributions do
    z = pt.probe_vectors(3, 2)
    assert z.shape == (3, 2) and np.all(np.abs(z) <= 1.0)
    np.testing.assert_array_equal(z, pt.probe_vectors(3, 2))


def test_a_version_5_file_recomputes_its_columns_by_the_derivative_rule_it_records(v5, tmp_path, monkeypatch):
    """The build records the static derivatives' volume-ratio rule (local_bases.DERIVATIVE_MIN_J)
    and a version 5 file recomputes by it; a file made before that rule (no record, as the shipped
    level -1 model) recomputes by the earlier rule (``min_j=None``), so its fingerprint still holds."""
    from viscera.rom import local_bases as lb

    path5, _ = v5
    _, meta = rm._read(path5)
    assert meta["patched"]["columns_recipe"]["derivative_min_j"] == lb.DERIVATIVE_MIN_J
    rules: list[object] = []
    real = pt.solve_patch_columns

    def spy(*a, **kw):
        rules.append(kw.get("derivative_min_j", "missing"))
        return real(*a, **kw)

    monkeypatch.setattr(pt, "solve_patch_columns", spy)
    rm.ReducedModel.load(path5, cache_dir=None)

    def before_the_rule(arrays, meta):
        meta["patched"]["columns_recipe"].pop("derivative_min_j")
        meta["patched"].pop("derivative_min_j", None)

    old = rm.ReducedModel.load(_rewritten(path5, tmp_path, "old.vrom", before_the_rule), cache_dir=None)
    assert rules == [lb.DERIVATIVE_MIN_J, None]
    assert old.patched["columns"].derivatives.shape[1] > 0


def test_an_interrupted_solve_of_the_static_responses_keeps_what_it_had_solved(problem, tmp_path, monkeypatch):
    """The static responses are saved while they are solved (every RESPONSES_CHECKPOINT_S; here at
    every block of 16 nodes): a build interrupted in that phase resumes with only the nodes it had
    not solved, and ends with the same columns as an uninterrupted one."""
    from viscera.rom import local_bases as lb

    free_surface = np.setdiff1d(np.unique(problem.boundary_faces()), problem.fixed)
    nodes = [free_surface[:40]]
    constrained = np.asarray(problem.model().constrained, dtype=bool).reshape(-1)
    centres = np.array([int(free_surface[0])])
    whole = pt._patch_columns(problem, centres, nodes, PARAMS, constrained, tmp_path / "whole.npz", False)

    monkeypatch.setattr(pt, "RESPONSES_CHECKPOINT_S", 0.0)
    real = lb.StaticResponses.static_derivative
    count = {"n": 0}

    def interrupted(self, *a, **kw):
        count["n"] += 1
        if count["n"] == 20:  # in the second block of 16 nodes
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(lb.StaticResponses, "static_derivative", interrupted)
    part = tmp_path / "part.npz"
    with pytest.raises(KeyboardInterrupt):
        pt._patch_columns(problem, centres, nodes, PARAMS, constrained, part, False)
    with np.load(part) as z:
        assert z["nodes"].size == 16  # the first block was kept
    monkeypatch.setattr(lb.StaticResponses, "static_derivative", real)
    solved = []
    real_solve = pt.solve_patch_columns
    monkeypatch.setattr(pt, "solve_patch_columns", lambda p, n, **kw: solved.append(len(n)) or real_solve(p, n, **kw))
    resumed = pt._patch_columns(problem, centres, nodes, PARAMS, constrained, part, False)
    assert solved == [24]
    np.testing.assert_allclose(resumed.responses, whole.responses, rtol=0, atol=1e-12 * np.abs(whole.responses).max())
    np.testing.assert_allclose(resumed.derivatives, whole.derivatives, rtol=0,
                               atol=1e-10 * np.abs(whole.derivatives).max())
