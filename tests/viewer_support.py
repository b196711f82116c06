"""A stand-in for ``viscera.realtime.RealtimeLoop`` for the viewer tests.

:class:`LinearLoop` has the real loop's methods and snapshot/stats keys and steps a tiny linear,
creeping model on its own thread, so the viewer can be tested before (and independently of) the
Rust loop. The model: a cantilevered box's surface with compliance kernel

    G_ij = c0 w_i w_j exp(-|x_i - x_j|^2 / l^2),  w = x / L  (zero at the fixed end x = 0),

a probe sphere in penalty contact (stiffness k_c) with the surface nodes under it, each pushed in
along its normal and solved on its own (the coupling between contact nodes is ignored), and
creep as a compliance (1 + q) G whose q relaxes towards ``a`` while loaded (time constant tau) and
back to 0 when not. Crude physics, but it deforms, creeps (or relaxes) and pushes back.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

import viscera as vc
from viscera.viewer.picking import vertex_normals
from viscera.viewer.sources import Catalog, Scenario, SurfaceGeometry


def box_surface(cells=(16, 8, 8), lengths=(0.08, 0.04, 0.04)) -> SurfaceGeometry:
    """The surface of a box of linear tetrahedra with its face x = 0 fixed (rows in node order)."""
    mesh = vc.Mesh.box_grid(list(cells), list(lengths))
    faces = mesh.boundary_faces()
    nodes = np.unique(faces)
    fixed = np.flatnonzero(np.abs(mesh.points[:, 0]) < 1e-12)
    return SurfaceGeometry.from_nodes(mesh.points, nodes, faces, fixed)


class LinearLoop:
    """The real loop's interface over the linear creeping model above (SI units)."""

    def __init__(self, geometry: SurfaceGeometry, rate_hz: float = 500.0, probe_radius: float = 0.006,
                 c0: float = 0.02, length: float = 0.02, contact_stiffness: float = 2000.0,
                 creep: float = 1.0, tau: float = 0.5):
        x = geometry.reference
        self.x = x
        self.normals = vertex_normals(x, geometry.triangles)
        w = (x[:, 0] - x[:, 0].min()) / np.ptp(x[:, 0])
        d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
        self.G = c0 * w[:, None] * w[None, :] * np.exp(-d2 / length**2)
        self.rate_hz, self.dt = float(rate_hz), 1.0 / rate_hz
        self.k_c, self.a, self.tau = contact_stiffness, creep, tau
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.calls: list[tuple[str, Any]] = []
        """Every setter call (name, value), for the tests to check what the viewer sent."""
        self._radius, self._scale = float(probe_radius), 1.0
        self._probe: np.ndarray | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        self._q = 0.0
        self._u = np.zeros_like(self.x)
        self._f = np.zeros(3)
        self._steps, self._t = 0, 0.0
        self._contacts = 0
        self._durations: list[float] = []
        self._wall0 = time.monotonic()

    # -- the RealtimeLoop interface
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("loop already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def reset(self) -> None:
        with self._lock:
            self.calls.append(("reset", None))
            self._reset_state()

    def set_probe(self, position: ArrayLike | None) -> None:
        with self._lock:
            self._probe = None if position is None else np.asarray(position, dtype=float).reshape(3).copy()
            self.calls.append(("set_probe", self._probe))

    def set_probe_radius(self, r: float) -> None:
        if not r > 0:
            raise ValueError("probe radius must be > 0")
        with self._lock:
            self._radius = float(r)
            self.calls.append(("set_probe_radius", r))

    def set_force_scale(self, x: float) -> None:
        with self._lock:
            self._scale = float(x)
            self.calls.append(("set_force_scale", x))

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {"time": self._t, "seq": self._steps, "surface_positions": self.x + self._u,
                    "displacement": self._u.copy(), "probe_force": self._f.copy(), "contacts": self._contacts}

    def stats(self) -> dict[str, Any]:
        with self._lock:
            d = np.asarray(self._durations[-2000:]) if self._durations else np.zeros(1)
            wall = max(time.monotonic() - self._wall0, 1e-9)
            return {"rate_hz": self._steps / wall, "target_hz": self.rate_hz, "step_median_s": float(np.median(d)),
                    "step_p999_s": float(np.quantile(d, 0.999)), "deadline_misses": 0, "steps": self._steps,
                    "udp": None}

    # -- the model
    def _step(self) -> None:
        # Contact of the sphere with each node's tangent plane (reference position x_i, outward
        # normal n_i): nodes within the probe's radius of its axis are pushed in by the sphere's
        # penetration p_i = r - (c - x_i) . n_i, against a compliance (1 + q) G_ii, so
        # F_i = k p_i / (1 + k (1 + q) G_ii) exactly (one node at a time; coupling ignored). This
        # stays monotone however deep the probe goes, as tissue that moves ahead of it would.
        f_vec = np.zeros(3)
        u = np.zeros_like(self.x)
        self._contacts = 0
        soft = 1.0 + self._q
        if self._probe is not None:
            rel = self._probe - self.x
            height = np.einsum("ij,ij->i", rel, self.normals)
            lateral = np.linalg.norm(rel - height[:, None] * self.normals, axis=1)
            pen = self._radius - height
            inside = np.flatnonzero((pen > 0) & (lateral < self._radius) & (height > -3 * self._radius))
            if inside.size:
                k_s = self._scale * self.k_c
                force = k_s * pen[inside] / (1.0 + k_s * soft * self.G[inside, inside])
                push = -force[:, None] * self.normals[inside]  # on the tissue: inwards
                u = soft * (self.G[:, inside] @ push)
                f_vec = -push.sum(axis=0)  # reaction on the probe
                self._contacts = int(inside.size)
        # creep: the compliance grows by up to a factor 1 + a while loaded, recovers when not
        target = self.a if self._contacts else 0.0
        self._q += (target - self._q) * (1.0 - np.exp(-self.dt / self.tau))
        self._u, self._f = u, f_vec
        self._steps += 1
        self._t = self._steps * self.dt

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            with self._lock:
                self._step()
                self._durations.append(time.perf_counter() - t0)
                if len(self._durations) > 4000:
                    del self._durations[:2000]
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


def linear_catalog(rate_hz: float = 500.0) -> tuple[Catalog, list[LinearLoop]]:
    """A catalog of the linear box for presets "liver" and "soft"; returns it and the list the
    opened loops are appended to (so a test can inspect them). "full" is offered but unavailable."""
    geometry = box_surface()
    opened: list[LinearLoop] = []

    def open_scenario(kind: str, preset: str) -> Scenario:
        if kind != "reduced":
            raise ValueError("Full model unavailable in tests.")
        loop = LinearLoop(geometry, rate_hz=rate_hz, c0=0.02 if preset == "liver" else 0.04)
        opened.append(loop)
        return Scenario(label="linear test box", geometry=geometry, loop=loop, material=preset)

    return (Catalog(open=open_scenario, kinds={"reduced": None, "full": "Full model unavailable in tests."},
                    presets={"liver": None, "soft": None, "liver-elastic": "no cached model"}), opened)
