"""What the viewer shows and where the motion comes from.

The viewer never builds physics itself: it is handed a :class:`Catalog` whose ``open`` returns a
:class:`Scenario` (a surface and a not-yet-started :class:`PhysicsLoop`) for a (model, material)
choice. The shipped catalog, :func:`reduced_model_catalog`, serves saved reduced models through
:class:`viscera.realtime.RealtimeLoop` (and a full model, when the build has ``FullRuntime``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray


class PhysicsLoop(Protocol):
    """The part of ``viscera.realtime.RealtimeLoop`` the viewer uses (SI units throughout).

    ``snapshot()`` returns ``time`` [s], ``seq``, ``surface_positions`` ``(s, 3)`` [m],
    ``displacement`` ``(s, 3)`` [m] (rows in the order of the scenario's surface), ``probe_force``
    ``(3,)`` [N] and ``contacts``; ``stats()`` returns ``rate_hz``, ``target_hz``,
    ``step_median_s``, ``step_p999_s``, ``deadline_misses`` and ``steps``. Every method must be
    safe to call from another thread than the one stepping the physics, and must not block it.
    """

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def reset(self) -> None: ...
    def set_probe(self, position: ArrayLike | None) -> None: ...
    def set_probe_radius(self, r: float) -> None: ...
    def set_force_scale(self, x: float) -> None: ...
    def snapshot(self) -> dict[str, Any]: ...
    def stats(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class SurfaceGeometry:
    """The organ's surface in the reference configuration.

    ``reference`` ``(s + e, 3)`` [m]: first the ``s = n_moving`` rows in the order of the loop's
    ``surface_positions``, then ``e`` boundary nodes the loop does not report because they never
    move (fixed nodes on the surface); ``triangles`` ``(k, 3)`` rows of ``reference``, outward
    oriented; ``fixed`` ``(f, 3)`` [m], the positions of the fixed nodes (drawn as markers);
    ``trained`` ``(t, 3)`` [m], the surface nodes of the region the reduced model was trained on
    (drawn as markers: outside it the reduced model's error is large). ``n_moving`` defaults to
    every row.
    """

    reference: NDArray[np.float64]
    triangles: NDArray[np.int64]
    fixed: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 3)))
    n_moving: int = -1
    trained: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 3)))

    def __post_init__(self) -> None:
        x = np.ascontiguousarray(self.reference, dtype=np.float64)
        t = np.ascontiguousarray(self.triangles, dtype=np.int64)
        f = np.ascontiguousarray(self.fixed, dtype=np.float64).reshape(-1, 3)
        if x.ndim != 2 or x.shape[1] != 3 or len(x) < 3:
            raise ValueError(f"surface positions must be (s >= 3, 3), got shape {x.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise ValueError(f"surface triangles must be (k >= 1, 3), got shape {t.shape}")
        if t.min() < 0 or t.max() >= len(x):
            raise ValueError(f"surface triangles index rows 0..{len(x) - 1}, found {t.min()}..{t.max()}")
        object.__setattr__(self, "reference", x)
        object.__setattr__(self, "triangles", _outward(x, t))
        object.__setattr__(self, "fixed", f)
        object.__setattr__(self, "trained", np.ascontiguousarray(self.trained, dtype=np.float64).reshape(-1, 3))
        n_moving = len(x) if self.n_moving < 0 else int(self.n_moving)
        if not 0 < n_moving <= len(x):
            raise ValueError(f"n_moving = {self.n_moving} must be in 1..{len(x)}")
        object.__setattr__(self, "n_moving", n_moving)

    def full_field(self, live: ArrayLike, static: ArrayLike | None = None) -> NDArray[np.float64]:
        """A field on every row from the loop's ``(s, 3)`` rows ``live``; the static rows take
        ``static`` (default: zero), e.g. ``full_field(positions, geometry.reference)``."""
        v = np.asarray(live, dtype=np.float64)
        if v.shape != (self.n_moving, 3):
            raise ValueError(f"the loop reported {v.shape} surface rows, the model has ({self.n_moving}, 3)")
        if self.n_moving == len(self.reference):
            return v.copy()
        out = np.zeros_like(self.reference) if static is None else np.array(static, dtype=np.float64)
        out[: self.n_moving] = v
        return out

    @classmethod
    def from_nodes(
        cls, points: ArrayLike, surface_nodes: ArrayLike, surface_triangles: ArrayLike, fixed: ArrayLike = ()
    ) -> SurfaceGeometry:
        """From a volume mesh's view of its surface: ``points`` ``(n, 3)`` [m], ``surface_nodes``
        ``(s,)`` (the loop's row order: the free boundary nodes), ``surface_triangles`` ``(k, 3)``
        and ``fixed`` ``(f,)`` as node indices into ``points``. Triangle corners that are not
        surface nodes must be fixed nodes; they become the static rows after the ``s`` live ones."""
        p = np.asarray(points, dtype=np.float64)
        nodes = np.asarray(surface_nodes, dtype=np.int64).reshape(-1)
        tri = np.asarray(surface_triangles, dtype=np.int64)
        fixed_idx = np.asarray(fixed, dtype=np.int64).reshape(-1)
        static = np.setdiff1d(np.unique(tri), nodes)
        loose = np.setdiff1d(static, fixed_idx)
        if loose.size:
            raise ValueError(f"surface triangles use nodes that are neither surface nodes nor fixed (e.g. "
                             f"{loose[:5].tolist()}); the reduced model's surface_nodes, surface_triangles and "
                             "fixed disagree")
        order = np.concatenate([nodes, static])
        row = np.full(len(p), -1, dtype=np.int64)
        row[order] = np.arange(len(order))
        return cls(p[order], row[tri], p[fixed_idx] if fixed_idx.size else np.empty((0, 3)), n_moving=len(nodes))

    @property
    def size(self) -> float:
        """The diagonal of the bounding box [m]."""
        return float(np.linalg.norm(self.reference.max(axis=0) - self.reference.min(axis=0)))


def _outward(x: NDArray[np.float64], t: NDArray[np.int64]) -> NDArray[np.int64]:
    """The triangles, flipped if their signed enclosed volume is negative (inward oriented): the
    probe is pushed along the inverse normal, so an inward surface would pull it inside."""
    a, b, c = x[t[:, 0]], x[t[:, 1]], x[t[:, 2]]
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    return t[:, [0, 2, 1]].copy() if volume < 0.0 else t


@dataclass
class Scenario:
    """One thing to look at: a ``label`` for the screen, the ``geometry``, the ``loop`` (not yet
    started), the ``material`` preset's name, and ``close`` to release anything else it holds."""

    label: str
    geometry: SurfaceGeometry
    loop: PhysicsLoop
    material: str
    close: Callable[[], None] | None = None


@dataclass(frozen=True)
class Catalog:
    """The choices the viewer offers and how to open them.

    ``kinds`` and ``presets`` map each model kind ("reduced", "full") and material preset to
    ``None`` if it can be opened, else to the reason it cannot (shown as the control's hint);
    ``open(kind, preset)`` returns a :class:`Scenario` (the same one again for the same choice if
    the catalog keeps them; the viewer stops a scenario's loop when it leaves it and resets and
    starts it when it comes back); ``close()``, if given, releases everything at the end.
    """

    open: Callable[[str, str], Scenario]
    kinds: Mapping[str, str | None]
    presets: Mapping[str, str | None]
    close: Callable[[], None] | None = None

    def available(self, mapping: Mapping[str, str | None]) -> list[str]:
        """The keys of ``mapping`` that can be opened."""
        return [k for k, why in mapping.items() if why is None]


def full_model_unavailable_reason() -> str | None:
    """Why the viewer offers no full (unreduced) model in this build, or ``None`` if it does
    (``viscera._core.FullRuntime`` exists)."""
    import viscera._core as core

    if not hasattr(core, "FullRuntime"):
        return "Full model unavailable: this build of viscera._core has no FullRuntime."
    return None


def reduced_runtime(model: Any) -> Any:
    """``viscera._core.ReducedRuntime`` of a loaded ``ReducedModel`` (``ReducedModel.runtime()``:
    on every surface-triangle node, free and fixed, with each node's creep terms from the nearest
    recorded creep node); for a patched model (``operator == "patched"``) its
    ``viscera._core.PatchedRuntime``, which the loop steps the same way (built with a bar and
    the time left: a minute or more for a patched model)."""
    return model.runtime(progress=True)


def full_problem(model: Any) -> Any:
    """The ``OrganProblem`` a reduced model was built from: its points, tetrahedra, fixed nodes,
    material and element (the ``.vrom`` holds them all)."""
    from viscera.materials import from_dict
    from viscera.meshing.data import MeshData
    from viscera.rom.problem import OrganProblem

    prov = model.provenance or {}
    element = prov.get("element") or (prov.get("fingerprint") or {}).get("element") or "tet4anp"
    return OrganProblem(MeshData(model.points, model.tets), from_dict(model.material, "<reduced model>"),
                        model.fixed, element=str(element))


def full_runtime(model: Any, surface_nodes: NDArray[np.int64]) -> Any:
    """``viscera._core.FullRuntime`` of the full viscoelastic model behind a reduced model, with
    the same surface rows as the reduced loop (so both draw on one :class:`SurfaceGeometry`)."""
    import viscera._core as core

    return core.FullRuntime(full_problem(model).model(viscoelastic=True), surface_nodes)


def error_check_for(model: Any, runtime: Any) -> tuple[Any, float | None, str]:
    """The asynchronous error check for a reduced model's loop: ``(check, threshold, why)``.

    A hyper-reduced or patched model's file holds its full model (mesh, material, element,
    supports), so ``viscera._core.ErrorCheck`` is built from it on the runtime's surface (one
    factorisation of the initial tangent, about one full solve; a patched loop checks the state
    of its active patch); ``threshold`` is the calibrated one the file records
    (``ReducedModel.error_calibration``) or ``None`` (the loop's default, 0.05).
    Otherwise ``check`` is ``None`` and ``why`` says why (the viewer falls back to the runtime's
    coverage indicator, or to none)."""
    import viscera._core as core

    if getattr(model, "operator", None) not in ("hyper", "patched"):
        return None, None, "the paper-way linear model carries no error check"
    if not hasattr(core, "ErrorCheck"):
        return None, None, "this build of viscera._core has no ErrorCheck"
    from viscera.exceptions import VisceraError

    try:
        check = core.ErrorCheck(model.full_model(), runtime.surface_nodes)
    except (VisceraError, ValueError) as e:  # e.g. supports that leave a rigid motion (singular K_0)
        return None, None, f"no error check can be built for this model ({e})"
    recorded = (model.error_calibration or {}).get("threshold")
    return check, None if recorded is None else float(recorded), ""


def make_loop(runtime: Any, **options: Any) -> PhysicsLoop:
    """``viscera.realtime.RealtimeLoop`` over either runtime (``ReducedRuntime`` at a fixed rate,
    ``FullRuntime`` free-running unless ``rate_hz`` is given); ``rate_hz=None`` takes the loop's
    default for that runtime."""
    from viscera.realtime import RealtimeLoop

    if options.get("rate_hz", 0) is None:
        options.pop("rate_hz")
    return RealtimeLoop(runtime, **options)


def reduced_model_catalog(
    models: Mapping[str, Path],
    *,
    rate_hz: float = 1000.0,
    full_rate_hz: float | None = None,
    probe_radius: float = 0.006,
    udp_bind: str | None = None,
    missing: Mapping[str, str] | None = None,
    error_check: bool = True,
    cache_dir: str | Path | None = None,
) -> Catalog:
    """A :class:`Catalog` of saved reduced models: ``models`` maps a material preset's name to its
    reduced-model file; ``missing`` maps presets without a model to the reason (shown as a hint).

    The "reduced" kind runs ``viscera.realtime.RealtimeLoop`` at ``rate_hz`` [Hz] with a probe of
    radius ``probe_radius`` [m]; ``udp_bind`` ("HOST:PORT") also serves it to a haptic device over
    UDP. The "full" kind, offered when ``viscera._core.FullRuntime`` exists, runs a second loop at
    ``full_rate_hz`` (default: the loop's own, free-running for a full model) on the full
    viscoelastic model rebuilt from the same file
    (no UDP: a port serves one loop, and the haptic device stays on the reduced one), with the
    reduced model stepped beside it so that a device would get its force while a full step is
    busy (snapshot ``force_source``).

    With ``error_check`` (default) a hyper-reduced model's loop runs the Newton-step error check
    beside it (:func:`error_check_for`); otherwise, or where none can be built, the runtime's
    coverage indicator is shown, and the scenario's label says which.

    Each (kind, preset) is loaded once and its loop kept: switching back and forth swaps which
    loop the viewer drives (the viewer stops the other one). Call ``catalog.close()`` at the end
    (:class:`ViewerApp` does). ``cache_dir``: where a version 5 patched file's recomputed columns
    are cached (default: :meth:`ReducedModel.load`'s).
    """
    if not models:
        raise ValueError("reduced_model_catalog needs at least one model file")
    presets: dict[str, str | None] = {name: None for name in models}
    presets.update({name: why for name, why in (missing or {}).items() if name not in models})
    loaded: dict[str, tuple[Any, Any]] = {}  # preset => (ReducedModel, ReducedRuntime)
    opened: dict[tuple[str, str], Scenario] = {}

    def reduced(preset_name: str) -> tuple[Any, Any]:
        if preset_name not in loaded:
            from viscera.rom.reduced_model import ReducedModel

            model = ReducedModel.load(Path(models[preset_name]),
                                      **({} if cache_dir is None else {"cache_dir": cache_dir}))
            loaded[preset_name] = (model, reduced_runtime(model))
        return loaded[preset_name]

    def open_scenario(kind: str, preset_name: str) -> Scenario:
        if kind not in ("reduced", "full"):
            raise ValueError(f"unknown model kind {kind!r}; use 'reduced' or 'full'")
        if kind == "full" and (why := full_model_unavailable_reason()) is not None:
            raise ValueError(why)
        if preset_name not in models:
            raise ValueError(presets.get(preset_name) or f"no reduced model for material {preset_name!r}")
        if (kind, preset_name) in opened:
            return opened[(kind, preset_name)]
        path = Path(models[preset_name])
        model, runtime = reduced(preset_name)
        nodes = np.asarray(runtime.surface_nodes, dtype=np.int64)
        geometry = SurfaceGeometry.from_nodes(model.points, nodes, model.surface_triangles, model.fixed)
        region = ((model.provenance or {}).get("region") or {}).get("nodes")
        if region:  # the training region recorded by the build (viscera.rom.build, BuildConfig.region)
            geometry = replace(geometry, trained=model.points[np.asarray(region, dtype=np.int64)])
        if kind == "reduced":
            check, threshold, why = error_check_for(model, runtime) if error_check else (None, None, "off")
            extra = {} if check is None else {"error_check": check, "error_threshold": threshold}
            loop = make_loop(runtime, rate_hz=rate_hz, probe_radius=probe_radius, udp_bind=udp_bind, **extra)
            indicator = ("error check: Newton step on the full model" if check is not None
                         else f"error indicator: {getattr(loop, 'error_indicator', 'none')} ({why})")
            size = (f"{model.n_patches} patches" if getattr(model, "operator", None) == "patched"
                    else f"{model.n_modes} modes")
            label = f"reduced model {path.name} ({size}; {indicator})"
        else:
            loop = make_loop(full_runtime(model, nodes), rate_hz=full_rate_hz, probe_radius=probe_radius,
                             fallback=runtime)
            label = f"full model of {path.name} ({model.n_nodes} nodes)"
        scenario = Scenario(label=label, geometry=geometry, loop=loop, material=preset_name)
        opened[(kind, preset_name)] = scenario
        return scenario

    def close() -> None:
        for scenario in opened.values():
            scenario.loop.stop()
        opened.clear()
        loaded.clear()

    return Catalog(open=open_scenario, kinds={"reduced": None, "full": full_model_unavailable_reason()},
                   presets=presets, close=close)


def material_name(material: Mapping[str, Any] | None, fallback: str) -> str:
    """The preset name recorded in a reduced model's ``material`` dict, else ``fallback``."""
    if material and isinstance(material.get("name"), str) and material["name"]:
        return str(material["name"])
    return fallback


def require_realtime() -> None:
    """Raises ``RuntimeError`` saying what is missing if this build cannot run the real-time loop
    (checked before anything slow, such as building a reduced model, is started)."""
    import viscera._core as core

    missing = [name for name in ("ReducedRuntime", "RealtimeLoop") if not hasattr(core, name)]
    try:
        from viscera.realtime import RealtimeLoop  # noqa: F401
    except ImportError:
        missing.append("viscera.realtime.RealtimeLoop")
    if missing:
        raise RuntimeError(f"this build has no real-time loop ({', '.join(missing)} missing); rebuild the "
                           "extension from a source tree that has it (make build)")
