"""Whole-surface probe design: where, how deep or how hard, and how long a 6 mm probe pushes the organ.

A :class:`ProbeCase` is one push of a rigid sphere of radius ``R`` (default 6 mm) along the inward
normal of the reference surface at a point ``x`` (outward unit normal ``n``), in one of two controls:

* **depth**: the sphere's centre moves to ``p(d) = x + (R - d) n``, so that it would sink ``d`` into
  the undeformed surface; the organ answers through the penalty contact of the full model
  (``FullRuntime``, ``viscera.interaction``), and the probe force is the reaction on the sphere;
* **force**: a total force ``F`` along ``-n`` spread over the free surface nodes within ``R`` of
  ``x`` with the weights of a sphere's indentation profile, ``A_a (1 - (d_a / R)^2)`` normalised to
  sum 1 (``A_a`` the lumped surface area; the containing triangle's barycentric weights when no
  node lies within ``R``): a haptic device in force control. The probe-point displacement is the
  same weighted mean of the patch's nodal displacements.

Every case follows one time protocol (:class:`ProbeProtocol`): a linear ramp of the depth or force
from 0 to the target over ``ramp_s`` in ``n_ramp`` equal increments (each one a snapshot), then, for
a held case, the target held for ``hold_s`` with records at ``hold_fractions * hold_s`` after the
ramp (creep under a held force, relaxation at a held depth). The same protocol steps the reference,
the reduced models and the baselines, so every record is compared at the same time.

The design (:func:`design_probe_cases`) is over the **eligible surface**: free surface nodes at least
``end_clearance_m`` (default ``R``) from every fixed node, so that no push lands on a support.
Positions come from farthest-point sampling on it (a seeded random start, then greedily the node
farthest from all chosen; Euclidean distance in the reference configuration), which bounds the
coverage radius (the largest distance from an eligible node to its nearest design position); the
load of each case (control, target, hold) comes from a scrambled Sobol sequence with the same seed.
The first ``n_train`` positions are the training set, the next ``n_select`` the selection set
(continuing the same farthest-point sequence, so disjoint and spread), and held-out test positions
(:func:`test_positions`) are random points on the eligible triangles drawn with another seed and
kept at least ``min_distance_m`` from every training and selection position.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc
from viscera.rom.design import LoadCase, nodal_areas, vertex_normals

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem

__all__ = ["ProbeCase", "ProbeProtocol", "ProbeDesign", "design_probe_cases", "eligible_nodes", "test_positions",
           "coverage_radius", "design_coverage", "farthest_point_order", "patch_weights", "solve_probe_case", "probe_store", "store_cases",
           "write_probe_case", "train_probe_design", "load_factors", "default_probe_design", "PROBE_RADIUS_M",
           "CONTROLS", "ROLES", "CONTACT_MODEL"]

#: radius of the default probe sphere [m] (the viewer's, a 12 mm laparoscopic tip)
PROBE_RADIUS_M = 0.006
#: how a push is prescribed
CONTROLS = ("depth", "force")
#: the disjoint sets of a design
ROLES = ("train", "select", "test")
#: the full model's probe contact (``contact/``: the sphere against the surface triangles); part of
#: a protocol's identity, so snapshots and references of an older contact are never reused
CONTACT_MODEL = "surface-triangle"


@dataclass(frozen=True)
class ProbeProtocol:
    """The time protocol of every probe case (module docstring). SI units.

    Attributes:
        radius_m: probe sphere radius [m] (default 0.006).
        ramp_s: duration of the linear ramp to the target [s] (default 0.1).
        n_ramp: ramp increments (default 5), each recorded.
        hold_fractions: record times of a hold as fractions of ``hold_s`` after the ramp (increasing,
            the last 1).
        stiffness_n_m: penalty stiffness of the probe contact [N/m]; ``None`` for the full model's
            default (``FullRuntime.default_contact_stiffness``), which every model then shares.
        max_depth_step_m: the full model's depth-controlled steps advance the probe by at most this
            much [m] (unrecorded substeps within a record; default 0.002: Newton with the penalty
            contact fails on larger jumps).
        max_hold_step_s: unrecorded substeps of at most this long [s] between the hold records;
            ``None`` (default) for one step per record interval. The QLV recurrence is exact for an
            elastic stress linear over a step, which a creeping or relaxing hold is not: one step
            per record (intervals up to 10 s) is off by up to about 1 % in the creep ratio of the
            liver's Prony series, 0.5 s substeps by 0.3 % (the benchmark's reference uses 0.5 s).
        contact: the full model's probe contact a depth-controlled case was solved with
            (:data:`CONTACT_MODEL` for new designs; ``"node"`` for stores and caches written before
            the surface-triangle contact, which read without this field), so a snapshot store or a
            cached reference of another contact is not resumed or reused.
    """

    radius_m: float = PROBE_RADIUS_M
    ramp_s: float = 0.1
    n_ramp: int = 5
    hold_fractions: tuple[float, ...] = (0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
    stiffness_n_m: float | None = None
    max_depth_step_m: float = 0.002
    max_hold_step_s: float | None = None
    contact: str = "surface-triangle"

    def __post_init__(self) -> None:
        if self.contact != CONTACT_MODEL:
            raise vc.ParameterError(f"probe contact {self.contact!r}: this viscera solves probe cases with the "
                                    f"{CONTACT_MODEL!r} contact only; recompute the store or cache with it")
        if not (self.radius_m > 0 and self.ramp_s > 0 and math.isfinite(self.radius_m + self.ramp_s)):
            raise vc.ParameterError(f"probe radius {self.radius_m} m and ramp {self.ramp_s} s must be positive")
        if int(self.n_ramp) != self.n_ramp or self.n_ramp < 1:
            raise vc.ParameterError(f"n_ramp = {self.n_ramp} must be a positive integer (ramp increments)")
        h = np.asarray(self.hold_fractions, dtype=np.float64)
        if h.size == 0 or np.any(np.diff(h) <= 0) or h[0] <= 0 or abs(h[-1] - 1.0) > 1e-12:
            raise vc.ParameterError(f"hold_fractions {self.hold_fractions} must increase from > 0 to 1")
        if self.max_hold_step_s is not None and not self.max_hold_step_s > 0:
            raise vc.ParameterError(f"max_hold_step_s = {self.max_hold_step_s} must be a positive duration [s] or None")
        if not self.max_depth_step_m > 0:
            raise vc.ParameterError(f"max_depth_step_m = {self.max_depth_step_m} must be a positive length [m]")
        if self.stiffness_n_m is not None and not self.stiffness_n_m > 0:
            raise vc.ParameterError(f"stiffness_n_m = {self.stiffness_n_m} must be a positive stiffness [N/m] or None")

    def schedule(self, case: ProbeCase) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(times [s], values)`` of the records of ``case``: the depth [m] or force [N] at each
        record time (the ramp increments, then the hold records)."""
        k = np.arange(1, self.n_ramp + 1, dtype=np.float64) / self.n_ramp
        t, v = list(k * self.ramp_s), list(k * case.target)
        if case.hold_s > 0:
            t += [self.ramp_s + f * case.hold_s for f in self.hold_fractions]
            v += [case.target] * len(self.hold_fractions)
        return np.asarray(t), np.asarray(v)

    def steps(self, case: ProbeCase) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``(times [s], values, recorded)`` of every step of ``case``: the records of
        :meth:`schedule` with the hold's substeps (``max_hold_step_s``) between them; ``recorded``
        marks the records."""
        times, values = self.schedule(case)
        if self.max_hold_step_s is None:
            return times, values, np.ones(times.size, dtype=bool)
        t_out, v_out, rec = [], [], []
        t_prev = 0.0
        for j, (t, v) in enumerate(zip(times, values)):
            m = 1 if j < self.n_ramp else max(1, math.ceil((t - t_prev) / self.max_hold_step_s - 1e-9))
            for s in range(1, m + 1):
                t_out.append(t_prev + (t - t_prev) * s / m)
                v_out.append(v)
                rec.append(s == m)
            t_prev = float(t)
        return np.asarray(t_out), np.asarray(v_out), np.asarray(rec)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types."""
        d = asdict(self)
        d["hold_fractions"] = list(self.hold_fractions)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProbeProtocol:
        """Inverse of :meth:`to_dict`."""
        return cls(float(d["radius_m"]), float(d["ramp_s"]), int(d["n_ramp"]),
                   tuple(float(x) for x in d["hold_fractions"]),
                   None if d.get("stiffness_n_m") is None else float(d["stiffness_n_m"]),
                   float(d.get("max_depth_step_m", 0.002)),
                   None if d.get("max_hold_step_s") is None else float(d["max_hold_step_s"]),
                   str(d.get("contact", "node")))


@dataclass(frozen=True)
class ProbeCase:
    """One probe push (module docstring).

    Attributes:
        index: number in its design (0-based).
        node: the surface node nearest the contact point (the store's key node).
        point: contact point on the reference surface ``(3,)`` [m].
        normal: outward unit surface normal there ``(3,)``.
        control: ``"depth"`` or ``"force"``.
        target: the final depth [m] or force [N].
        hold_s: hold duration after the ramp [s] (0: not held).
        role: ``"train"``, ``"select"`` or ``"test"``.
    """

    index: int
    node: int
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    control: str
    target: float
    hold_s: float = 0.0
    role: str = "train"

    def __post_init__(self) -> None:
        if self.control not in CONTROLS:
            raise vc.ParameterError(f"probe control {self.control!r}: use one of {', '.join(CONTROLS)}")
        if self.role not in ROLES:
            raise vc.ParameterError(f"probe case role {self.role!r}: use one of {', '.join(ROLES)}")
        if not (self.target > 0 and math.isfinite(self.target)):
            raise vc.ParameterError(f"probe case {self.index}: target {self.target} must be a positive depth [m] "
                                    "or force [N]")
        if not (self.hold_s >= 0 and math.isfinite(self.hold_s)):
            raise vc.ParameterError(f"probe case {self.index}: hold {self.hold_s} s must be >= 0")

    def probe_centre(self, depth_m: float, radius_m: float) -> NDArray[np.float64]:
        """Sphere centre ``x + (R - d) n`` [m] at depth ``depth_m``."""
        return np.asarray(self.point) + (radius_m - depth_m) * np.asarray(self.normal)

    def label(self) -> str:
        """Short text such as ``depth 5 mm`` or ``force 0.5 N`` (+ ``held 20 s``)."""
        base = f"depth {self.target * 1e3:.3g} mm" if self.control == "depth" else f"force {self.target:.3g} N"
        return base + (f" held {self.hold_s:.3g} s" if self.hold_s > 0 else "")

    def load_case(self) -> LoadCase:
        """The snapshot store's single-node record of this case: its node, the inward normal and the
        prescribed force magnitude [N] (0 for a depth-controlled case, whose force is an output)."""
        inward = tuple(-float(c) for c in self.normal)
        return LoadCase(self.index, self.node, inward, float(self.target) if self.control == "force" else 0.0)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types."""
        d = asdict(self)
        d["point"], d["normal"] = list(self.point), list(self.normal)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProbeCase:
        """Inverse of :meth:`to_dict`."""
        return cls(int(d["index"]), int(d["node"]), tuple(float(x) for x in d["point"]),  # type: ignore[arg-type]
                   tuple(float(x) for x in d["normal"]), str(d["control"]), float(d["target"]),  # type: ignore[arg-type]
                   float(d.get("hold_s", 0.0)), str(d.get("role", "train")))


@dataclass(frozen=True)
class ProbeDesign:
    """Settings of :func:`design_probe_cases` (SI units).

    Attributes:
        n_train: training positions (one case each).
        n_select: selection positions (held out of the snapshots; for choosing basis size or tolerances).
        max_depth_m: largest depth target [m] (default 0.012); depth targets are uniform in
            ``[max_depth_m / 2, max_depth_m]`` (the ramp records the shallower depths on the way).
        max_force_n: largest force target [N] (default 1.2), targets uniform in ``[max/2, max]``.
        force_fraction: share of force-controlled cases (default 1/3).
        hold_fraction: share of held cases (default 1/4).
        hold_s: hold duration [s] of a held case (default 20).
        end_clearance_m: least distance from a fixed node to a design position [m]; ``None``: the
            probe radius.
        seed: seed of the farthest-point start and of the Sobol scrambling.
    """

    n_train: int = 96
    n_select: int = 8
    max_depth_m: float = 0.012
    max_force_n: float = 1.2
    force_fraction: float = 1.0 / 3.0
    hold_fraction: float = 0.25
    hold_s: float = 20.0
    end_clearance_m: float | None = None
    seed: int = 0
    protocol: ProbeProtocol = field(default_factory=ProbeProtocol)

    def __post_init__(self) -> None:
        if self.n_train < 1 or self.n_select < 0:
            raise vc.ParameterError(f"n_train = {self.n_train} must be >= 1 and n_select = {self.n_select} >= 0")
        if not (self.max_depth_m > 0 and self.max_force_n > 0 and self.hold_s >= 0):
            raise vc.ParameterError("max_depth_m [m], max_force_n [N] must be positive and hold_s [s] >= 0")
        if not (0 <= self.force_fraction <= 1 and 0 <= self.hold_fraction <= 1):
            raise vc.ParameterError("force_fraction and hold_fraction must lie in [0, 1]")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (the protocol nested)."""
        d = asdict(self)
        d["protocol"] = self.protocol.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProbeDesign:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["protocol"] = ProbeProtocol.from_dict(d["protocol"])
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# where


def eligible_nodes(problem: OrganProblem, clearance_m: float) -> NDArray[np.int64]:
    """Free surface nodes at least ``clearance_m`` [m] from every fixed node, sorted."""
    x = problem.mesh.points
    surf = problem.surface_nodes()
    fixed = x[problem.fixed]
    d = np.full(surf.size, np.inf)
    for chunk in np.array_split(np.arange(fixed.shape[0]), max(1, fixed.shape[0] // 256)):
        d = np.minimum(d, np.linalg.norm(x[surf][:, None, :] - fixed[chunk][None, :, :], axis=2).min(axis=1))
    out = surf[d >= clearance_m]
    if out.size == 0:
        raise vc.BoundaryConditionError(f"no free surface node lies {clearance_m * 1e3:.3g} mm from the fixed ends; "
                                        "lower the end clearance")
    return out.astype(np.int64)


def farthest_point_order(points: NDArray[np.float64], nodes: NDArray[np.int64], m: int, seed: int) -> NDArray[np.int64]:
    """The first ``m`` of ``nodes`` in farthest-point order: a start drawn with ``seed``, then each
    next node the farthest (Euclidean) from all chosen so far."""
    nodes = np.asarray(nodes, dtype=np.int64)
    m = min(int(m), nodes.size)
    x = points[nodes]
    first = int(np.random.default_rng(seed).integers(nodes.size))
    chosen = [first]
    d = np.linalg.norm(x - x[first], axis=1)
    for _ in range(m - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(x - x[k], axis=1))
    return nodes[chosen]


def coverage_radius(points: NDArray[np.float64], nodes: NDArray[np.int64], positions: NDArray[np.float64]) -> float:
    """Largest distance [m] from a node of ``nodes`` to its nearest position in ``positions`` ``(k, 3)``."""
    x = points[np.asarray(nodes, dtype=np.int64)]
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    d = np.full(x.shape[0], np.inf)
    for chunk in np.array_split(np.arange(p.shape[0]), max(1, p.shape[0] // 128)):
        d = np.minimum(d, np.linalg.norm(x[:, None, :] - p[chunk][None, :, :], axis=2).min(axis=1))
    return float(d.max())


def design_coverage(store: Any) -> dict[str, Any]:
    """What the online error indicator (``rom/coverage.rs``, ``ReducedRuntime.with_coverage``) needs
    from a solved probe-design store: the trained contact ``points`` ``(p, 3)`` [m] (the completed
    training cases' positions), the coverage ``radius`` [m] (:func:`coverage_radius` over the
    eligible surface), the deepest trained depth ``max_depth`` [m] and the largest probe force
    ``max_force`` [N] any training record reached (the reaction of a depth-controlled push, the
    applied force of a force-controlled one)."""
    design = ProbeDesign.from_dict(store.meta["probe_design"])
    done = set(store.completed())
    train = [c for c in store_cases(store) if c.role == "train" and c.index in done]
    if not train:
        raise vc.ParameterError(f"the probe-design store {store.path} has no completed training case; train it first")
    points = np.array([c.point for c in train])
    nodes = eligible_nodes(store.problem, _clearance(design.end_clearance_m, design.protocol.radius_m))
    depths = [c.target for c in train if c.control == "depth"]
    forces = [float(np.linalg.norm(np.asarray(store.case(c.index).stats["probe_force_n"]), axis=1).max())
              for c in train]
    return {"points": points, "radius": coverage_radius(store.problem.mesh.points, nodes, points),
            "max_depth": float(max(depths)) if depths else design.max_depth_m, "max_force": float(max(forces))}


def _clearance(design_clearance: float | None, radius_m: float) -> float:
    return float(radius_m if design_clearance is None else design_clearance)


def design_probe_cases(problem: OrganProblem, design: ProbeDesign) -> list[ProbeCase]:
    """The training and selection cases of ``design`` over the eligible surface of ``problem``
    (module docstring): ``n_train`` cases with role ``"train"`` then ``n_select`` with ``"select"``."""
    from scipy.stats import qmc

    x = problem.mesh.points
    radius = design.protocol.radius_m
    nodes = eligible_nodes(problem, _clearance(design.end_clearance_m, radius))
    n = design.n_train + design.n_select
    if n > nodes.size:
        raise vc.ParameterError(f"{n} design positions asked for but only {nodes.size} eligible surface nodes; "
                                "use fewer cases or a finer mesh")
    order = farthest_point_order(x, nodes, n, design.seed)
    normals = vertex_normals(x, problem.boundary_faces())
    m = max(0, math.ceil(math.log2(max(n, 1))))
    u = qmc.Sobol(d=3, scramble=True, rng=np.random.default_rng(design.seed)).random_base2(m)[:n]
    cases = []
    for i, (a, (u0, u1, u2)) in enumerate(zip(order.tolist(), u)):
        control = "force" if u0 < design.force_fraction else "depth"
        top = design.max_force_n if control == "force" else design.max_depth_m
        target = top * (0.5 + 0.5 * u1)
        hold = design.hold_s if u2 < design.hold_fraction else 0.0
        cases.append(ProbeCase(i, int(a), tuple(float(c) for c in x[a]), tuple(float(c) for c in normals[a]),  # type: ignore[arg-type]
                               control, float(target), float(hold), "train" if i < design.n_train else "select"))
    return cases


def test_positions(problem: OrganProblem, n: int, seed: int, *, exclude: NDArray[np.float64] | None = None,
                   min_distance_m: float = 1e-3, radius_m: float = PROBE_RADIUS_M,
                   end_clearance_m: float | None = None
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """``n`` held-out probe positions: area-weighted random points on the triangles whose three
    nodes are eligible, drawn with ``seed``, each at least ``min_distance_m`` [m] from every row of
    ``exclude`` ``(k, 3)`` (the training and selection positions) and from each other.

    Returns ``(points (n, 3) [m], outward normals (n, 3) (vertex normals interpolated, unit),
    nearest nodes (n,))``.
    """
    x = problem.mesh.points
    ok = np.zeros(problem.mesh.n_nodes, dtype=bool)
    ok[eligible_nodes(problem, _clearance(end_clearance_m, radius_m))] = True
    faces = problem.boundary_faces()
    faces = faces[ok[faces].all(axis=1)]
    if faces.shape[0] == 0:
        raise vc.BoundaryConditionError("no surface triangle lies away from the fixed ends")
    vn = vertex_normals(x, problem.boundary_faces())
    area = 0.5 * np.linalg.norm(np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]), axis=1)
    rng = np.random.default_rng(seed)
    ex = np.zeros((0, 3)) if exclude is None else np.asarray(exclude, dtype=np.float64).reshape(-1, 3)
    pts: list[NDArray] = []
    nrm: list[NDArray] = []
    for _ in range(200 * max(n, 1)):
        if len(pts) == n:
            break
        f = faces[rng.choice(faces.shape[0], p=area / area.sum())]
        r1, r2 = rng.random(2)
        s = math.sqrt(r1)
        b = np.array([1 - s, s * (1 - r2), s * r2])  # uniform on the triangle
        p = b @ x[f]
        near = np.vstack([ex] + pts) if pts else ex
        if near.shape[0] and np.linalg.norm(near - p, axis=1).min() < min_distance_m:
            continue
        nv = b @ vn[f]
        pts.append(p[None, :])
        nrm.append(nv / np.linalg.norm(nv))
    if len(pts) < n:
        raise vc.ParameterError(f"found only {len(pts)} of {n} test positions {min_distance_m * 1e3:.3g} mm apart from "
                                "each other and the design; lower min_distance_m or the count")
    P = np.vstack(pts)
    surf = problem.surface_nodes()
    nearest = surf[np.argmin(np.linalg.norm(x[surf][None, :, :] - P[:, None, :], axis=2), axis=1)]
    return P, np.vstack(nrm), nearest.astype(np.int64)


def patch_weights(problem: OrganProblem, point: NDArray[np.float64],
                  radius_m: float) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """How a force-controlled push at ``point`` spreads its force (module docstring): ``(nodes,
    weights)`` over free surface nodes, weights summing to 1."""
    x = problem.mesh.points
    p = np.asarray(point, dtype=np.float64)
    surf = problem.surface_nodes()
    d = np.linalg.norm(x[surf] - p, axis=1)
    inside = d < radius_m
    if inside.any():
        nodes = surf[inside]
        w = nodal_areas(x, problem.boundary_faces())[nodes] * (1.0 - (d[inside] / radius_m) ** 2)
    else:  # the sphere's footprint holds no node: the nearest triangle's barycentric weights
        faces = problem.boundary_faces()
        c = x[faces].mean(axis=1)
        f = faces[int(np.argmin(np.linalg.norm(c - p, axis=1)))]
        A = np.column_stack([x[f[0]] - x[f[2]], x[f[1]] - x[f[2]]])
        lam = np.linalg.lstsq(A, p - x[f[2]], rcond=None)[0]
        b = np.clip(np.r_[lam, 1.0 - lam.sum()], 0.0, None)
        free = np.isin(f, surf)
        nodes, w = f[free], b[free]
        if w.sum() <= 0:
            nodes, w = f[free], np.ones(int(free.sum()))
    if nodes.size == 0:
        raise vc.BoundaryConditionError(f"the probe point {p.tolist()} m is on the fixed ends: no free node to push")
    order = np.argsort(nodes)
    return nodes[order].astype(np.int64), (w / w.sum())[order]


# ----------------------------------------------------------------------------------------------
# one case, full model


#: contact rounds allowed per step of a reference (depth-controlled) solve: enough for the damped
#: rounds to reach the 1 % consistency of every step measured (at most 26 on the level -1 liver)
REFERENCE_CONTACT_ROUNDS = 60
#: wall-time budget per step of a reference solve [s]: the engine's largest, so that the rounds,
#: not the machine's load, decide where a step ends
REFERENCE_TIME_BUDGET_S = 60.0


def probe_stiffness(problem: OrganProblem, protocol: ProbeProtocol) -> float:
    """The probe's penalty stiffness [N/m] under ``protocol`` on ``problem``: its
    ``stiffness_n_m``, or the full model's default (``FullRuntime.default_contact_stiffness`` on
    every boundary node), which the references and every model replaying them then share."""
    if protocol.stiffness_n_m is not None:
        return float(protocol.stiffness_n_m)
    from viscera.realtime import FullRuntime

    return float(FullRuntime(problem.model(viscoelastic=True), np.unique(problem.boundary_faces()))
                 .default_contact_stiffness)


def solve_probe_case(problem: OrganProblem, case: ProbeCase, protocol: ProbeProtocol) -> dict[str, Any]:
    """The full nonlinear viscoelastic model under ``case`` (module docstring), recorded at the
    protocol's times.

    Depth control steps ``FullRuntime`` (Newton with the probe's penalty contact in the residual)
    through the records; force control ramps and holds the patch force in ``Solver.quasi_static``
    (one engine call per record interval, the viscoelastic history carried in the state).

    Returns ``times (k,)`` [s], ``values (k,)`` (depth [m] or force [N]), ``displacements (k, 3n)``
    [m], ``probe_force (k, 3)`` [N] (reaction on the probe; for force control the applied force
    with the opposite sign), ``probe_displacement (k, 3)`` [m] (patch-weighted mean displacement;
    for depth control the nearest node's), ``patch_nodes``, ``patch_weights`` and ``stats``.
    Raises ``viscera.NotConvergedError`` if a step does not converge.
    """
    import time as _time

    t0, c0 = _time.perf_counter(), _time.process_time()
    times, values = protocol.schedule(case)
    n = problem.mesh.n_nodes
    nodes, w = patch_weights(problem, np.asarray(case.point), protocol.radius_m)
    inward = -np.asarray(case.normal)
    U = np.zeros((times.size, 3 * n))
    F = np.zeros((times.size, 3))
    iterations = 0
    if case.control == "depth":
        from viscera.realtime import FullRuntime

        rows = np.unique(problem.boundary_faces())
        # Offline: the contact rounds run until each step's contact is its own (not cut by the
        # real-time loop's wall-time budget, which on a loaded machine ended every step after one
        # round, 20-66 % off its own contact: docs/local-bases.md, "The reference's contact rounds").
        rt = FullRuntime(problem.model(viscoelastic=True), rows, time_budget_s=REFERENCE_TIME_BUDGET_S,
                         contact_rounds=REFERENCE_CONTACT_ROUNDS)
        k = rt.default_contact_stiffness if protocol.stiffness_n_m is None else protocol.stiffness_n_m
        state = rt.new_state()
        t_prev, d_prev, j = 0.0, 0.0, 0
        rounds: list[int] = []
        mismatch = 0.0
        for t, d, recorded in zip(*protocol.steps(case)):
            m = max(1, math.ceil(abs(float(d) - d_prev) / protocol.max_depth_step_m - 1e-9))
            for s in range(1, m + 1):  # substeps: the probe and the time advance linearly
                out = rt.step(state, case.probe_centre(d_prev + (float(d) - d_prev) * s / m, protocol.radius_m).tolist(),
                              float(t - t_prev) / m, radius=protocol.radius_m, stiffness=k)
                if not out["converged"]:
                    raise vc.NotConvergedError(f"probe case {case.index} ({case.label()}): the full model did not "
                                               f"converge at t = {t:.4g} s")
                iterations += int(out["iterations"])
                rounds.append(int(out["rounds"]))
                mismatch = max(mismatch, float(out["contact_mismatch"]))
            if recorded:
                U[j] = np.asarray(rt.displacement(state)).ravel()
                F[j] = out["probe_force"]
                j += 1
            t_prev, d_prev = float(t), float(d)
    else:
        tt = np.r_[0.0, times, times[-1] + 1.0]
        vv = np.r_[0.0, values, values[-1]] / case.target
        fn = vc.TimeFunction.table(tt.tolist(), vv.tolist())
        loads = [vc.Load.nodal_force([int(a)], (wa * case.target * inward).tolist(), fn) for a, wa in zip(nodes, w)]
        model = problem.model(loads, viscoelastic=True)
        state = model.new_state()
        solver = vc.Solver()
        t_prev, j = 0.0, 0
        for t, _, recorded in zip(*protocol.steps(case)):
            rec = solver.quasi_static(model, state, float(t), float(t - t_prev), ramp_steps=1, record_nodes=[0])
            iterations += int(np.asarray(rec["iterations"]).sum())
            if abs(state.time - t) > 1e-9 * max(1.0, t):
                raise vc.NotConvergedError(f"probe case {case.index} ({case.label()}): stopped at t = {state.time:.4g} s")
            if recorded:
                U[j] = np.asarray(state.displacement).ravel()
                F[j] = -values[j] * inward
                j += 1
            t_prev = float(t)
        k = protocol.stiffness_n_m
    Un = U.reshape(times.size, n, 3)
    probe_u = np.einsum("a,kai->ki", w, Un[:, nodes, :])
    # cpu_seconds: this process's CPU time, what the case costs an idle core (the wall time depends
    # on the machine's load)
    stats = {"seconds": _time.perf_counter() - t0, "cpu_seconds": _time.process_time() - c0,
             "iterations": iterations, "records": int(times.size),
             "contact_stiffness_n_m": None if k is None else float(k),
             # depth control: contact rounds per step and the largest end mismatch of a step's
             # reaction with its own contact's (<= 1 % when every step's rounds converged)
             **({"contact_rounds": rounds, "contact_mismatch": mismatch} if case.control == "depth" else {}),
             "max_displacement_m": float(np.linalg.norm(Un[-1], axis=1).max())}
    return {"times": times, "values": values, "displacements": U, "probe_force": F, "probe_displacement": probe_u,
            "patch_nodes": nodes, "patch_weights": w, "stats": stats}


def load_factors(case: ProbeCase, protocol: ProbeProtocol) -> NDArray[np.float64]:
    """The store's load factor of each record: the prescribed depth or force over the target
    (the ramp's ``k / n_ramp``, then 1 during a hold)."""
    _, values = protocol.schedule(case)
    return values / case.target


def as_cases(rows: Sequence[dict[str, Any]]) -> list[ProbeCase]:
    """Probe cases from their dicts (as stored in a snapshot store's ``meta``)."""
    return [ProbeCase.from_dict(r) for r in rows]


# ----------------------------------------------------------------------------------------------
# snapshot store


def probe_store(path: Any, problem: OrganProblem, design: ProbeDesign, cases: Sequence[ProbeCase] | None = None,
                meta: dict[str, Any] | None = None) -> Any:
    """The snapshot store of a probe design at ``path``: created, or reopened to resume (then it
    must hold the same problem, design and protocol: ``StoreMismatchError`` otherwise).

    The store's case ``i`` is the single-node record of probe case ``i``
    (:meth:`ProbeCase.load_case`); its increments are the protocol's records, with load factors
    :func:`load_factors` and the record times, probe forces and probe-point displacements in the
    case's ``stats`` (``times_s``, ``probe_force_n``, ``probe_displacement_m``). The design itself is
    in the store's ``meta`` (``design_kind = "probe"``, ``probe_design``, ``probe_cases``), which is
    how :func:`viscera.rom.train.train` knows to solve the cases with :func:`solve_probe_case`.
    """
    from viscera.rom.store import SnapshotStore, StoreMismatchError

    cases = list(design_probe_cases(problem, design) if cases is None else cases)
    full_meta = {**dict(meta or {}), "design_kind": "probe", "probe_design": design.to_dict(),
                 "probe_cases": [c.to_dict() for c in cases]}
    store = SnapshotStore.open_or_create(path, problem, [c.load_case() for c in cases],
                                         n_increments=design.protocol.n_ramp, tangents="none", meta=full_meta)
    from viscera.jsonvalue import to_json_value

    for key in ("design_kind", "probe_design", "probe_cases"):
        if to_json_value(store.meta.get(key)) != to_json_value(full_meta[key]):
            raise StoreMismatchError(f"the snapshot store {path} holds another probe design ({key} differs); "
                                     "rerun with the store's settings to resume it, or use a new store path")
    return store


def store_cases(store: Any) -> list[ProbeCase]:
    """The probe cases of a probe-design store (:func:`probe_store`)."""
    if store.meta.get("design_kind") != "probe":
        raise vc.ParameterError(f"the snapshot store {store.path} does not hold a probe design")
    return as_cases(store.meta["probe_cases"])


def write_probe_case(store: Any, index: int) -> dict[str, Any]:
    """Solves probe case ``index`` of a probe-design store and writes it there; returns its stats."""
    import os
    import socket

    design = ProbeDesign.from_dict(store.meta["probe_design"])
    case = store_cases(store)[int(index)]
    out = solve_probe_case(store.problem, case, design.protocol)
    stats = {**out["stats"], "times_s": out["times"].tolist(), "probe_force_n": out["probe_force"].tolist(),
             "probe_displacement_m": out["probe_displacement"].tolist(), "pid": os.getpid(),
             "host": socket.gethostname()}
    store.write_case(int(index), load_factors(case, design.protocol), out["displacements"], None, stats)
    return out["stats"]


def train_probe_design(problem: OrganProblem, store_path: Any, design: ProbeDesign, *, scheduler: str | None = None,
                       n_workers: int | None = None, progress: bool = True, meta: dict[str, Any] | None = None):
    """Creates or resumes the probe-design store at ``store_path`` and solves its pending cases
    (:func:`viscera.rom.train.train`: a local Dask cluster by default, ``scheduler`` an address of a
    running one, ``"serial"`` in this process). Returns ``(store, TrainSummary)``; failed cases are
    recorded in the store and left out of its snapshots."""
    from viscera.rom.train import train

    store = probe_store(store_path, problem, design, meta=meta)
    return store, train(store, scheduler=scheduler, n_workers=n_workers, progress=progress)


#: training positions of the default design per phantom level, sized for the 15 min build budget
#: on an idle 2-core machine: measured CPU time per probe case (one core, the protocol's 5 ramp
#: records, a quarter held 20 s) 0.8 s mean at level -1 and about 3-12 s at level 0 (force pushes
#: 3 s, deep held depth pushes 12 s), so 96 + 8 cases at level 0 take about 4-5 min of the budget
#: on two workers, leaving the rest to the basis, the hyper-reduction and the creep checks.
DEFAULT_TRAIN_POSITIONS = {-1: 48, 0: 96}


def default_probe_design(level: int = 0, seed: int = 0) -> ProbeDesign:
    """The whole-surface probe design of the default liver at phantom ``level``
    (:data:`DEFAULT_TRAIN_POSITIONS`; 96 above level 0, where it is not budgeted), 8 selection
    positions, depths to 12 mm, forces to 1.2 N, a quarter held 20 s."""
    return ProbeDesign(n_train=DEFAULT_TRAIN_POSITIONS.get(int(level), 96), n_select=8, seed=seed)
