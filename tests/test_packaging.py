"""Packaging smoke tests: the extension imports, matches the metadata, and its boundary works."""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

import viscera
import viscera.exceptions
from viscera import _core

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent

EXCEPTION_NAMES = [
    "MeshError",
    "BadElementsError",
    "MaterialError",
    "BoundaryConditionError",
    "ParameterError",
    "SingularError",
    "InvertedError",
    "NotConvergedError",
    "StateMismatchError",
    "ReducedModelError",
]
VALUE_ERRORS = {"MeshError", "MaterialError", "BoundaryConditionError", "ParameterError", "ReducedModelError"}
# viscera_core::Error variant -> class it must map to (one class per variant).
VARIANTS = {name.removesuffix("Error"): name for name in EXCEPTION_NAMES}


def test_version_matches_pyproject():
    with open(ROOT / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    assert viscera.__version__ == version
    assert _core.__version__ == version


def test_extension_is_inside_the_package():
    assert _core.__name__ == "viscera._core"
    assert pathlib.Path(_core.__file__).parent == pathlib.Path(viscera.__file__).parent


def test_shipped_phantoms_are_package_data_tracked_by_git():
    """The phantom levels live inside the package (maturin puts everything under python/viscera
    into the wheel), and every file the manifest names is committed."""
    import importlib.resources
    import json
    import subprocess

    folder = importlib.resources.files("viscera.meshing") / "phantoms"
    manifest = json.loads((folder / "manifest.json").read_text())
    names = ["manifest.json"] + [e["file"] for e in manifest["levels"].values()]
    for name in names:
        assert (folder / name).is_file(), name
    tracked = subprocess.run(["git", "ls-files", "python/viscera/meshing/phantoms"], cwd=ROOT,
                             capture_output=True, text=True, check=False)
    if tracked.returncode == 0 and tracked.stdout:  # inside a git checkout
        assert sorted(pathlib.Path(p).name for p in tracked.stdout.split()) == sorted(names)


def test_all_is_explicit_and_importable():
    for name in viscera.__all__:
        assert hasattr(viscera, name), name
    names = set(viscera.exceptions.__all__)
    assert names >= {"VisceraError", *EXCEPTION_NAMES}
    # The Python layer's own exceptions are defined in viscera.exceptions and nowhere else.
    for name in names - {"VisceraError", *EXCEPTION_NAMES}:
        cls = getattr(viscera.exceptions, name)
        assert issubclass(cls, Exception) and cls.__module__ == "viscera.exceptions", name


def test_exceptions_are_defined_only_in_viscera_exceptions():
    import pathlib
    import re

    root = pathlib.Path(viscera.__file__).parent
    pattern = re.compile(r"^class \w+\((?:[\w.]*(?:Error|Exception)\b[^)]*)\):", re.M)
    defined = {str(p.relative_to(root)): pattern.findall(p.read_text()) for p in root.rglob("*.py")}
    assert {p: c for p, c in defined.items() if c and p != "exceptions.py"} == {}


@pytest.mark.parametrize("name", EXCEPTION_NAMES)
def test_exception_hierarchy(name):
    cls = getattr(viscera, name)
    assert cls is getattr(viscera.exceptions, name) is getattr(_core, name)
    assert issubclass(cls, viscera.VisceraError)
    assert issubclass(cls, Exception)
    assert issubclass(cls, ValueError) == (name in VALUE_ERRORS)
    assert cls.__module__ == "viscera._core"
    assert cls.__doc__ and "Raised" in cls.__doc__


def test_base_exception():
    assert viscera.VisceraError.__bases__ == (Exception,)
    assert viscera.VisceraError.__module__ == "viscera._core"


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_each_core_error_maps_to_its_class(variant):
    cls = getattr(viscera, VARIANTS[variant])
    with pytest.raises(cls) as info:
        _core._selftest_raise(variant)
    assert type(info.value) is cls
    assert str(info.value)


def test_error_attributes():
    with pytest.raises(viscera.BadElementsError) as info:
        _core._selftest_raise("BadElements")
    e = info.value
    assert (e.kind, e.count, e.elements) == ("inverted", 2, [3, 7])
    assert "inverted tetrahedra" in str(e)

    with pytest.raises(viscera.InvertedError) as info:
        _core._selftest_raise("Inverted")
    assert (info.value.element, info.value.jacobian, info.value.time) == (5, -0.25, 0.5)

    with pytest.raises(viscera.NotConvergedError) as info:
        _core._selftest_raise("NotConverged")
    e = info.value
    assert (e.time, e.cutbacks, e.dt, e.reason) == (1.5, 4, 1e-3, "selftest NotConverged")

    with pytest.raises(viscera.MeshError, match=r"^invalid mesh: selftest Mesh$"):
        _core._selftest_raise("Mesh")


def test_selftest_sum_contiguous_and_not():
    rng = np.random.default_rng(0)
    base = rng.standard_normal((40, 6))
    views = {
        "c": np.ascontiguousarray(base[:, :3]),
        "fortran": np.asfortranarray(base[:, :3]),
        "strided rows": base[::2, 3:],
        "strided cols": base[:, ::2],
        "reversed": base[::-3, 2::-1],
        "transposed": np.ascontiguousarray(base[:, :3].T).T,
        "empty": np.empty((0, 3)),
    }
    for label, a in views.items():
        assert a.shape[1] == 3
        assert _core._selftest_sum(a) == pytest.approx(np.sum(a), rel=1e-13, abs=1e-12), label
    assert not views["strided rows"].flags.c_contiguous


@pytest.mark.parametrize(
    ("value", "exc", "message"),
    [
        (np.zeros((4, 2)), ValueError, r"points must have shape \(n, 3\), got \(4, 2\)"),
        (np.zeros((3, 4)), ValueError, r"shape \(n, 3\), got \(3, 4\)"),
        (np.zeros(6), ValueError, r"got \(6,\)"),
        (np.zeros((2, 3, 1)), ValueError, r"got \(2, 3, 1\)"),
        (np.zeros((4, 3), dtype=np.float32), ValueError, r"dtype float64, got float32"),
        (np.zeros((4, 3), dtype=np.int64), ValueError, r"dtype float64, got int64"),
        ([[0.0, 0.0, 0.0]], TypeError, r"numpy.ndarray .* got list"),
    ],
)
def test_selftest_sum_rejects_bad_input(value, exc, message):
    with pytest.raises(exc, match=message):
        _core._selftest_sum(value)


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_roundtrip_nodes_and_tets(dtype):
    nodes = np.arange(24, dtype=np.float64).reshape(8, 3)
    tets = np.arange(40, dtype=dtype).reshape(5, 8)[:, ::2]  # non-contiguous (5, 4)
    out_nodes, out_tets = _core._selftest_roundtrip(nodes[::-1], tets)
    assert out_nodes.dtype == np.float64 and out_nodes.shape == (8, 3)
    assert out_nodes.flags.c_contiguous and out_nodes.flags.writeable
    np.testing.assert_array_equal(out_nodes, nodes[::-1])
    assert out_tets.dtype == np.float64 and out_tets.shape == (20,)
    np.testing.assert_array_equal(out_tets, tets.ravel())


@pytest.mark.parametrize(
    ("tets", "message"),
    [
        (np.array([[0, 1, 2, -1]]), r"non-negative node indices, got -1 in row 0"),
        (np.array([[0, 1, 2, 3], [0, -7, 2, 3]], dtype=np.int32), r"got -7 in row 1"),
        (np.zeros((2, 3), dtype=np.int64), r"tets must have shape \(m, 4\), got \(2, 3\)"),
        (np.zeros((2, 4), dtype=np.float64), r"integer dtype \(int32 or int64\), got float64"),
        (np.zeros((2, 4), dtype=np.uint8), r"got uint8"),
    ],
)
def test_roundtrip_rejects_bad_tets(tets, message):
    with pytest.raises(ValueError, match=message):
        _core._selftest_roundtrip(np.zeros((4, 3)), tets)
