"""Measured data for :mod:`viscera.fitting`: uniaxial curves, relaxation and creep tests, and their CSVs.

CSV files have a header row whose column names carry their units; lines starting with ``#`` are
comments. Columns (any order, extra columns are an error so that a typo is not ignored):

* uniaxial: ``stretch`` or ``strain`` (engineering, lambda - 1), one of ``nominal_stress_pa``,
  ``nominal_stress_kpa``, ``cauchy_stress_pa``, ``cauchy_stress_kpa``; optionally ``time_s`` (the
  curve is then modelled with its loading history through QLV, instead of as an instantaneous or
  fully relaxed curve).
* relaxation: ``time_s``, one stress column as above or ``normalised_stress`` (sigma(t)/sigma(0+)
  under an ideal step, dimensionless), and optionally the stretch history ``stretch``/``strain`` (else
  the held stretch comes from the caller: ``--stretch`` on the command line).
* creep: ``time_s``, ``stretch``/``strain``, and optionally the load history
  ``nominal_stress_pa``/``..._kpa`` (else a constant ``--nominal-stress-pa``).

Data are converted to SI: stretch (dimensionless), nominal stress [Pa], time [s]. Cauchy stress is
converted with P = sigma / lambda (incompressible uniaxial).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from viscera.exceptions import DataError

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "DataError",
    "UniaxialData",
    "RelaxationData",
    "CreepData",
    "read_uniaxial_csv",
    "read_relaxation_csv",
    "read_creep_csv",
]

UniaxialLimit = Literal["instantaneous", "long_term"]


def _rows(rows: npt.NDArray[np.int64] | None, i: int) -> str:
    """'row N' in the user's numbering (the CSV line number when read from a file, else 1-based)."""
    return f"line {int(rows[i])}" if rows is not None else f"row {i + 1}"


def _check_finite(name: str, what: str, values: FloatArray, rows: npt.NDArray[np.int64] | None) -> None:
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise DataError(f"{name}: {what} is not a finite number at {_rows(rows, bad[0])}",
                        hint="remove or fix the row (empty cells and NaN are not allowed)")


def _check_stretch(name: str, stretch: FloatArray, rows: npt.NDArray[np.int64] | None) -> None:
    _check_finite(name, "stretch", stretch, rows)
    bad = np.flatnonzero(stretch <= 0)
    if bad.size:
        raise DataError(f"{name}: stretch {stretch[bad[0]]:g} <= 0 at {_rows(rows, bad[0])}",
                        hint="stretch is current/initial length (> 0); a 'strain' column is stretch - 1")


def _check_time(name: str, time_s: FloatArray, rows: npt.NDArray[np.int64] | None) -> None:
    _check_finite(name, "time_s", time_s, rows)
    bad = np.flatnonzero(np.diff(time_s) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise DataError(f"{name}: time_s is not increasing at {_rows(rows, i)} ({time_s[i - 1]:g} s then {time_s[i]:g} s)",
                        hint="sort the rows by time and remove duplicate times")
    if time_s[0] < 0:
        raise DataError(f"{name}: time_s starts at {time_s[0]:g} s < 0",
                        hint="time is measured from the start of loading (t = 0)")


def _array(x: npt.ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=float).ravel()


def _same_length(name: str, **arrays: FloatArray) -> None:
    sizes = {k: v.size for k, v in arrays.items()}
    if len(set(sizes.values())) > 1:
        raise DataError(f"{name}: arrays of different lengths {sizes}")


@dataclass(frozen=True)
class UniaxialData:
    """A uniaxial stress-stretch curve (incompressible bar).

    ``limit`` says what the curve measures when there is no ``time_s``: ``"instantaneous"`` (loaded
    much faster than the shortest tau_k: the elastic law with the C_i0 as they are) or ``"long_term"``
    (fully relaxed, quasi-static: g_inf times it). With ``time_s`` the curve is the QLV response to
    the recorded stretch history.
    """

    stretch: FloatArray
    nominal_stress_pa: FloatArray
    time_s: FloatArray | None = None
    limit: UniaxialLimit = "instantaneous"
    name: str = "uniaxial"
    rows: npt.NDArray[np.int64] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "stretch", _array(self.stretch))
        object.__setattr__(self, "nominal_stress_pa", _array(self.nominal_stress_pa))
        _same_length(self.name, stretch=self.stretch, nominal_stress_pa=self.nominal_stress_pa)
        _check_stretch(self.name, self.stretch, self.rows)
        _check_finite(self.name, "stress", self.nominal_stress_pa, self.rows)
        if self.time_s is not None:
            object.__setattr__(self, "time_s", _array(self.time_s))
            _same_length(self.name, stretch=self.stretch, time_s=self.time_s)
            _check_time(self.name, self.time_s, self.rows)
        if self.limit not in ("instantaneous", "long_term"):
            raise DataError(f"{self.name}: limit {self.limit!r} is not 'instantaneous' or 'long_term'")

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.stretch.size)


@dataclass(frozen=True)
class RelaxationData:
    """A stress relaxation test: a stretch history (usually ramp and hold) and the measured stress.

    ``stretch`` is lambda at each ``time_s`` (piecewise linear between; the bar starts undeformed and
    is stepped to ``stretch[0]`` at ``time_s[0]``). ``history_time_s``/``history_stretch`` optionally
    give the stretch history as separate knots (e.g. a ramp from 1 at t = 0 to the held stretch at
    the ramp time) when it is not sampled with the stress. ``nominal_stress_pa`` is the measured
    stress, or with ``normalised=True`` the dimensionless sigma(t)/sigma(0+) of an ideal step.
    """

    time_s: FloatArray
    nominal_stress_pa: FloatArray
    stretch: FloatArray
    normalised: bool = False
    history_time_s: FloatArray | None = None
    history_stretch: FloatArray | None = None
    name: str = "relaxation"
    rows: npt.NDArray[np.int64] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for k in ("time_s", "nominal_stress_pa", "stretch"):
            object.__setattr__(self, k, _array(getattr(self, k)))
        _same_length(self.name, time_s=self.time_s, stress=self.nominal_stress_pa, stretch=self.stretch)
        _check_time(self.name, self.time_s, self.rows)
        _check_stretch(self.name, self.stretch, self.rows)
        _check_finite(self.name, "stress", self.nominal_stress_pa, self.rows)
        if (self.history_time_s is None) != (self.history_stretch is None):
            raise DataError(f"{self.name}: give both history_time_s and history_stretch, or neither")
        if self.history_time_s is not None:
            object.__setattr__(self, "history_time_s", _array(self.history_time_s))
            object.__setattr__(self, "history_stretch", _array(self.history_stretch))
            _check_time(self.name + " stretch history", self.history_time_s, None)
            _check_stretch(self.name + " stretch history", self.history_stretch, None)
            if self.history_time_s[0] > self.time_s[0]:
                raise DataError(f"{self.name}: the stretch history starts at {self.history_time_s[0]:g} s, "
                                f"after the first sample at {self.time_s[0]:g} s")
        if self.normalised and np.any(np.diff(self.stretch) != 0):
            raise DataError(f"{self.name}: normalised stress sigma(t)/sigma(0+) needs an ideal step (constant stretch)",
                            hint="give the stress in Pa or kPa to model a ramp")

    @classmethod
    def ramp_hold(cls, time_s: npt.ArrayLike, nominal_stress_pa: npt.ArrayLike, stretch: float,
                  ramp_time_s: float = 0.0, *, normalised: bool = False, name: str = "relaxation",
                  rows: npt.NDArray[np.int64] | None = None) -> RelaxationData:
        """A test held at ``stretch`` after a linear ramp from 1 over [0, ``ramp_time_s``] (0: ideal step at t = 0)."""
        t = _array(time_s)
        if not (np.isfinite(stretch) and stretch > 0):
            raise DataError(f"{name}: held stretch {stretch!r} must be a positive number", hint="e.g. --stretch 1.2")
        if not (np.isfinite(ramp_time_s) and ramp_time_s >= 0):
            raise DataError(f"{name}: ramp time {ramp_time_s!r} s must be >= 0")
        if ramp_time_s > 0:
            lam = 1.0 + (stretch - 1.0) * np.clip(t / ramp_time_s, 0.0, 1.0)
            ht, hl = np.array([0.0, ramp_time_s]), np.array([1.0, stretch])
        else:
            lam = np.full(t.size, float(stretch))
            ht, hl = np.array([0.0]), np.array([float(stretch)])
        return cls(t, nominal_stress_pa, lam, normalised=normalised, history_time_s=ht, history_stretch=hl,
                   name=name, rows=rows)

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.time_s.size)

    def grid(self) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
        """(times, stretches, sample indices) on which to integrate: samples plus history knots."""
        if self.history_time_s is None:
            return self.time_s, self.stretch, np.arange(self.n)
        return _merge(self.time_s, self.history_time_s, self.history_stretch)


@dataclass(frozen=True)
class CreepData:
    """A creep test: a nominal stress history [Pa] and the measured stretch.

    ``nominal_stress_pa`` is P at each ``time_s`` (piecewise linear; a step from 0 at ``time_s[0]``),
    or the knots ``history_time_s``/``history_stress_pa`` describe it separately.
    """

    time_s: FloatArray
    stretch: FloatArray
    nominal_stress_pa: FloatArray
    history_time_s: FloatArray | None = None
    history_stress_pa: FloatArray | None = None
    name: str = "creep"
    rows: npt.NDArray[np.int64] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for k in ("time_s", "stretch", "nominal_stress_pa"):
            object.__setattr__(self, k, _array(getattr(self, k)))
        _same_length(self.name, time_s=self.time_s, stretch=self.stretch, stress=self.nominal_stress_pa)
        _check_time(self.name, self.time_s, self.rows)
        _check_stretch(self.name, self.stretch, self.rows)
        _check_finite(self.name, "nominal stress", self.nominal_stress_pa, self.rows)
        if (self.history_time_s is None) != (self.history_stress_pa is None):
            raise DataError(f"{self.name}: give both history_time_s and history_stress_pa, or neither")
        if self.history_time_s is not None:
            object.__setattr__(self, "history_time_s", _array(self.history_time_s))
            object.__setattr__(self, "history_stress_pa", _array(self.history_stress_pa))
            _check_time(self.name + " load history", self.history_time_s, None)
            _check_finite(self.name + " load history", "stress", self.history_stress_pa, None)

    @classmethod
    def ramp_hold(cls, time_s: npt.ArrayLike, stretch: npt.ArrayLike, nominal_stress_pa: float,
                  ramp_time_s: float = 0.0, *, name: str = "creep",
                  rows: npt.NDArray[np.int64] | None = None) -> CreepData:
        """A test under ``nominal_stress_pa`` reached by a linear ramp over [0, ``ramp_time_s``] (0: step at t = 0)."""
        t = _array(time_s)
        if not np.isfinite(nominal_stress_pa) or nominal_stress_pa == 0:
            raise DataError(f"{name}: creep stress {nominal_stress_pa!r} Pa must be a non-zero number",
                            hint="e.g. --nominal-stress-pa 1000")
        if not (np.isfinite(ramp_time_s) and ramp_time_s >= 0):
            raise DataError(f"{name}: ramp time {ramp_time_s!r} s must be >= 0")
        if ramp_time_s > 0:
            p = nominal_stress_pa * np.clip(t / ramp_time_s, 0.0, 1.0)
            ht, hp = np.array([0.0, ramp_time_s]), np.array([0.0, nominal_stress_pa])
        else:
            p = np.full(t.size, float(nominal_stress_pa))
            ht, hp = np.array([0.0]), np.array([float(nominal_stress_pa)])
        return cls(t, stretch, p, history_time_s=ht, history_stress_pa=hp, name=name, rows=rows)

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.time_s.size)

    def grid(self) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
        """(times, nominal stresses, sample indices) on which to integrate: samples plus history knots."""
        if self.history_time_s is None:
            return self.time_s, self.nominal_stress_pa, np.arange(self.n)
        return _merge(self.time_s, self.history_time_s, self.history_stress_pa)


def _merge(t: FloatArray, knot_t: FloatArray, knot_v: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """Samples and knots on one sorted grid; the value is the knots' piecewise-linear interpolant."""
    grid = np.union1d(t, knot_t)
    values = np.interp(grid, knot_t, knot_v)  # constant beyond the last knot: the hold
    return grid, values, np.searchsorted(grid, t)


# ----------------------------------------------------------------------------------------------
# CSV

_STRESS = {"nominal_stress_pa": (1.0, False), "nominal_stress_kpa": (1e3, False),
           "cauchy_stress_pa": (1.0, True), "cauchy_stress_kpa": (1e3, True)}


def _read(path: str | Path, allowed: set[str]) -> tuple[dict[str, FloatArray], npt.NDArray[np.int64], str]:
    """Columns of a CSV (header names lower-cased), the file line of each data row, and the file name."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"data file {path} does not exist") from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path}: no header row", hint="the first non-comment line names the columns, e.g. stretch,nominal_stress_pa")
    reader = list(csv.reader([ln for _, ln in lines]))
    header = [h.strip().lower() for h in reader[0]]
    unknown = [h for h in header if h not in allowed]
    if unknown:
        raise DataError(f"{path}: unknown column {unknown[0]!r}",
                        hint=f"allowed columns (units in the name): {', '.join(sorted(allowed))}")
    if len(set(header)) != len(header):
        raise DataError(f"{path}: a column name appears twice in the header")
    cols: dict[str, list[float]] = {h: [] for h in header}
    rows = []
    for (lineno, _), rec in zip(lines[1:], reader[1:]):
        if len(rec) != len(header):
            raise DataError(f"{path}: line {lineno} has {len(rec)} fields, the header has {len(header)}")
        for h, cell in zip(header, rec):
            try:
                cols[h].append(float(cell))
            except ValueError:
                raise DataError(f"{path}: line {lineno}, column {h}: {cell.strip()!r} is not a number") from None
        rows.append(lineno)
    return {h: np.asarray(v, dtype=float) for h, v in cols.items()}, np.asarray(rows, dtype=np.int64), path.name


def _stretch_of(cols: dict[str, FloatArray], name: str, required: bool) -> FloatArray | None:
    if "stretch" in cols and "strain" in cols:
        raise DataError(f"{name}: give either a stretch or a strain column, not both")
    if "stretch" in cols:
        return cols["stretch"]
    if "strain" in cols:
        return 1.0 + cols["strain"]  # engineering strain
    if required:
        raise DataError(f"{name}: needs a 'stretch' (dimensionless) or 'strain' (engineering) column")
    return None


def _stress_of(cols: dict[str, FloatArray], name: str, stretch: FloatArray | None,
               allow_normalised: bool = False, required: bool = True) -> tuple[FloatArray | None, bool]:
    present = [k for k in (*_STRESS, "normalised_stress") if k in cols]
    if len(present) > 1:
        raise DataError(f"{name}: more than one stress column ({', '.join(present)}); keep one")
    if not present:
        if required:
            raise DataError(f"{name}: needs a stress column",
                            hint="one of " + ", ".join(_STRESS) + (", normalised_stress" if allow_normalised else ""))
        return None, False
    key = present[0]
    if key == "normalised_stress":
        return cols[key], True
    factor, cauchy = _STRESS[key]
    s = cols[key] * factor
    if cauchy:
        if stretch is None:
            raise DataError(f"{name}: Cauchy stress needs the stretch of each row to convert it (P = sigma / lambda)",
                            hint="add a stretch column, or give nominal_stress_pa")
        s = s / stretch
    return s, False


def read_uniaxial_csv(path: str | Path, *, limit: UniaxialLimit = "instantaneous") -> UniaxialData:
    """A :class:`UniaxialData` from a CSV (columns: module docstring)."""
    allowed = {"stretch", "strain", "time_s", *_STRESS}
    cols, rows, name = _read(path, allowed)
    stretch = _stretch_of(cols, name, required=True)
    assert stretch is not None
    stress, _ = _stress_of(cols, name, stretch)
    return UniaxialData(stretch, stress, cols.get("time_s"), limit=limit, name=name, rows=rows)


def read_relaxation_csv(path: str | Path, *, stretch: float | None = None, ramp_time_s: float = 0.0) -> RelaxationData:
    """A :class:`RelaxationData` from a CSV; ``stretch`` (held, dimensionless) and ``ramp_time_s`` [s]
    describe the stretch history when the file has no stretch column."""
    allowed = {"time_s", "stretch", "strain", "normalised_stress", *_STRESS}
    cols, rows, name = _read(path, allowed)
    if "time_s" not in cols:
        raise DataError(f"{name}: needs a 'time_s' column (time in s)")
    lam = _stretch_of(cols, name, required=False)
    if lam is not None and stretch is not None:
        raise DataError(f"{name}: has a stretch column and a held stretch was also given",
                        hint="drop --stretch (the column is used) or the column")
    if lam is None and stretch is None:
        raise DataError(f"{name}: the stretch of the test is unknown",
                        hint="add a 'stretch' column or give the held stretch (--stretch, dimensionless)")
    if lam is not None and ramp_time_s:
        raise DataError(f"{name}: a ramp time was given but the file has the stretch history as a column",
                        hint="drop --ramp-time-s")
    if lam is None:
        assert stretch is not None
        if not (np.isfinite(stretch) and stretch > 0):
            raise DataError(f"{name}: held stretch {stretch!r} must be a positive number", hint="e.g. --stretch 1.2")
        # lambda at each row, to convert a Cauchy stress column (ideal step: the held stretch)
        frac = np.clip(cols["time_s"] / ramp_time_s, 0.0, 1.0) if ramp_time_s > 0 else 1.0
        lam_rows = 1.0 + (stretch - 1.0) * np.broadcast_to(frac, cols["time_s"].shape)
    else:
        lam_rows = lam
    stress, normalised = _stress_of(cols, name, lam_rows, allow_normalised=True)
    assert stress is not None
    if lam is not None:
        return RelaxationData(cols["time_s"], stress, lam, normalised=normalised, name=name, rows=rows)
    assert stretch is not None
    return RelaxationData.ramp_hold(cols["time_s"], stress, stretch, ramp_time_s, normalised=normalised,
                                    name=name, rows=rows)


def read_creep_csv(path: str | Path, *, nominal_stress_pa: float | None = None, ramp_time_s: float = 0.0) -> CreepData:
    """A :class:`CreepData` from a CSV; ``nominal_stress_pa`` [Pa] (held) and ``ramp_time_s`` [s]
    describe the load when the file has no stress column."""
    allowed = {"time_s", "stretch", "strain", "nominal_stress_pa", "nominal_stress_kpa"}
    cols, rows, name = _read(path, allowed)
    if "time_s" not in cols:
        raise DataError(f"{name}: needs a 'time_s' column (time in s)")
    lam = _stretch_of(cols, name, required=True)
    assert lam is not None
    stress, _ = _stress_of(cols, name, lam, required=False)
    if stress is not None and nominal_stress_pa is not None:
        raise DataError(f"{name}: has a stress column and a creep stress was also given",
                        hint="drop --nominal-stress-pa (the column is used) or the column")
    if stress is None:
        if nominal_stress_pa is None:
            raise DataError(f"{name}: the creep load is unknown",
                            hint="add a nominal_stress_pa column or give --nominal-stress-pa (Pa)")
        return CreepData.ramp_hold(cols["time_s"], lam, nominal_stress_pa, ramp_time_s, name=name, rows=rows)
    if ramp_time_s:
        raise DataError(f"{name}: a ramp time was given but the file has the load history as a column",
                        hint="drop --ramp-time-s")
    return CreepData(cols["time_s"], lam, stress, name=name, rows=rows)
