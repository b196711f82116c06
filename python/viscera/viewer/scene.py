"""The 3-D scene: the organ as colour-band meshes, the fixed and trained-region markers, the probe
(a sphere with a shaft, so it stays visible when pushed under the surface), and the camera.

Everything is drawn in millimetres (:data:`MM` per metre); the arguments are SI.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from viscera.viewer.colormap import BandScale
from viscera.viewer.picking import pick, vertex_normals
from viscera.viewer.sources import SurfaceGeometry

#: scene units (mm) per metre
MM = 1000.0
#: directions (from the target, before normalising) the initial camera may look from, best first:
#: in front of and above the organ, then more and more overhead
VIEW_DIRECTIONS = ((0.2, -0.75, 0.55), (0.1, -0.5, 0.85), (0.0, -0.2, 1.0), (0.0, 0.0, 1.0))
#: camera distance from its target, in bounding-box diagonals
VIEW_DISTANCE = 0.75
#: the probe's shaft, drawn from the sphere's centre outward along the push normal, in probe radii
SHAFT_RADII = 6.0


def view_target(geometry: SurfaceGeometry) -> NDArray[np.float64]:
    """The surface point [m] the initial camera looks at, so that a first press at the centre of
    the view lands on the organ's free top surface, away from the fixed ends.

    Candidates are the live surface rows facing up (outward normal z > 0.5); among them the ones
    at least 60 % as far from the nearest fixed node as the farthest candidate (the middle of the
    free span); of those, the one nearest to their centroid. A trained region, when the model has
    one, is preferred: the reduced model is accurate there.
    """
    x = geometry.reference
    n = vertex_normals(x, geometry.triangles)
    live = np.arange(geometry.n_moving)
    up = live[n[live, 2] > 0.5]
    if up.size == 0:
        up = live
    if len(geometry.trained):
        d_trained = np.min(np.linalg.norm(x[up, None, :] - geometry.trained[None, :, :], axis=2), axis=1)
        near = up[d_trained < 1e-9 + 1e-6 * geometry.size]
        if near.size:
            up = near
    if len(geometry.fixed):
        clearance = np.min(np.linalg.norm(x[up, None, :] - geometry.fixed[None, :, :], axis=2), axis=1)
        up = up[clearance >= 0.6 * clearance.max()]
    centroid = x[up].mean(axis=0)
    return x[up[int(np.argmin(np.linalg.norm(x[up] - centroid, axis=1)))]].copy()


def view_from(geometry: SurfaceGeometry, target: NDArray[np.float64]) -> NDArray[np.float64]:
    """The camera position [m] looking at ``target`` from the first of :data:`VIEW_DIRECTIONS`
    whose line of sight reaches it unobstructed (the ray through the view's centre hits the
    surface at ``target``)."""
    x, tri = geometry.reference, geometry.triangles
    tol = 1e-3 * geometry.size
    for direction in VIEW_DIRECTIONS:
        d = np.asarray(direction, dtype=np.float64)
        eye = target + d / np.linalg.norm(d) * VIEW_DISTANCE * geometry.size
        hit = pick(eye, target - eye, x, tri)
        if hit is not None and float(np.linalg.norm(hit.point - target)) <= tol:
            return eye
    d = np.asarray(VIEW_DIRECTIONS[-1], dtype=np.float64)
    return target + d * VIEW_DISTANCE * geometry.size


#: colour of the faces the error indicator flags (the contact region, or the organ)
FLAG_RGB = (230, 30, 140)


class OrganScene:
    """The scene objects of one scenario, drawn on ``server``'s scene: one mesh per colour band,
    and after them one more, band ``n_bands``, for the faces the error indicator flags (drawn in
    :data:`FLAG_RGB`)."""

    def __init__(self, server: viser.ViserServer, n_bands: int):
        self.server = server
        self.n_bands = int(n_bands)
        self._bands: list[Any] = []
        self._last_drawn: NDArray[np.float64] | None = None
        self._last_bands: NDArray[np.int64] | None = None
        self._last_colors: NDArray[np.uint8] | None = None
        self.probe: Any = None
        self.shaft: Any = None
        self.look_at: NDArray[np.float64] | None = None  # the camera target [m]
        self.eye: NDArray[np.float64] | None = None  # the camera position [m]

    def build(self, geometry: SurfaceGeometry, scale: BandScale, probe_radius: float, on_drag: Any) -> None:
        """(Re)creates the organ's band meshes, the markers, the probe and the camera."""
        scene = self.server.scene
        for h in self._bands:
            h.remove()
        self._bands = []
        x_mm = geometry.reference * MM
        for b in range(self.n_bands + 1):
            name, rgb = ((f"/organ/band_{b:02d}", scale.band_colors[b]) if b < self.n_bands
                         else ("/organ/flagged", FLAG_RGB))
            h = scene.add_mesh_simple(
                name, vertices=x_mm[:3], faces=np.array([[0, 1, 2]]),
                # flat: each band is its own mesh, so smooth normals would break at band edges
                color=tuple(int(c) for c in rgb), side="double", visible=False,
                flat_shading=True, cast_shadow=False, receive_shadow=False,
            )
            h.on_drag("left")(on_drag)
            self._bands.append(h)
        self._last_drawn = self._last_bands = self._last_colors = None
        size_mm = geometry.size * MM
        scene.add_point_cloud("/fixed", points=_points(geometry.fixed), colors=(220, 40, 40),
                              point_size=max(0.004 * size_mm, 0.5), point_shape="circle",
                              visible=len(geometry.fixed) > 0)
        # only a model trained on a region has one to show (a whole-surface model has none)
        scene.add_point_cloud("/trained", points=_points(geometry.trained), colors=(255, 255, 255),
                              point_size=max(0.003 * size_mm, 0.4), point_shape="circle",
                              visible=len(geometry.trained) > 0)
        self.probe = scene.add_icosphere("/probe", radius=probe_radius * MM, color=(245, 130, 40),
                                         subdivisions=3, visible=False, cast_shadow=False)
        self.shaft = scene.add_line_segments("/probe_shaft", points=np.zeros((1, 2, 3), np.float32),
                                             colors=(60, 60, 60), thickness=max(0.5 * probe_radius * MM, 0.5),
                                             visible=False)
        self.look_at = view_target(geometry)
        self.eye = view_from(geometry, self.look_at)
        cam = self.server.initial_camera
        cam.look_at, cam.position = tuple(self.look_at * MM), tuple(self.eye * MM)
        cam.near, cam.far = max(size_mm * 1e-3, 0.1), size_mm * 50.0
        for client in self.server.get_clients().values():
            self.aim(client)

    def aim(self, client: viser.ClientHandle, target: NDArray[np.float64] | None = None) -> None:
        """Points ``client``'s camera at ``target`` [m] (default: the scenario's view target) from
        the initial viewing direction."""
        assert self.look_at is not None and self.eye is not None
        t = self.look_at if target is None else np.asarray(target, dtype=np.float64)
        eye = t + (self.eye - self.look_at)
        with client.atomic():  # position first: setting it shifts look_at along with it
            client.camera.position = tuple(eye * MM)
            client.camera.look_at = tuple(t * MM)

    def draw(self, x: NDArray[np.float64], triangles: NDArray[np.int64], face_bands: NDArray[np.int64],
             colors: NDArray[np.uint8]) -> None:
        """Sends the surface at positions ``x`` [m], triangle ``t`` in band ``face_bands[t]`` of
        the colours ``colors`` (band ``n_bands``: flagged, in :data:`FLAG_RGB`): one mesh per
        band, each with only the vertices its triangles use."""
        moved = self._last_drawn is None or float(np.max(np.abs(x - self._last_drawn))) > 1e-7
        recoloured = self._last_colors is None or not np.array_equal(colors, self._last_colors)
        if (not moved and not recoloured and self._last_bands is not None
                and np.array_equal(face_bands, self._last_bands)):
            return
        x_mm = (x * MM).astype(np.float32)
        with self.server.atomic():
            for b, h in enumerate(self._bands):
                if recoloured and b < len(colors):
                    h.color = tuple(int(c) for c in colors[b])
                faces = triangles[face_bands == b]
                if len(faces) == 0:
                    if h.visible:
                        h.visible = False
                    continue
                nodes, local = np.unique(faces, return_inverse=True)
                h.vertices = x_mm[nodes]
                h.faces = local.reshape(-1, 3).astype(np.uint32)
                if not h.visible:
                    h.visible = True
        self._last_drawn, self._last_bands, self._last_colors = x.copy(), face_bands, colors.copy()

    def show_probe(self, centre: NDArray[np.float64] | None, normal: NDArray[np.float64] | None,
                   radius: float) -> None:
        """Draws the probe sphere at ``centre`` [m] with its shaft along ``normal`` (outward), or
        hides both (``centre`` None)."""
        if centre is None or normal is None:
            for h in (self.probe, self.shaft):
                if h is not None and h.visible:
                    h.visible = False
            return
        c_mm = centre * MM
        self.probe.position = tuple(c_mm)
        self.shaft.points = np.array([[c_mm, c_mm + normal * SHAFT_RADII * radius * MM]], dtype=np.float32)
        for h in (self.probe, self.shaft):
            if not h.visible:
                h.visible = True

    def set_probe_radius(self, radius: float) -> None:
        """Resizes the drawn probe [m]."""
        if self.probe is not None:
            self.probe.radius = radius * MM


def _points(p: NDArray[np.float64]) -> NDArray[np.float32]:
    """Marker positions in mm (one hidden dummy when there are none: viser wants a point)."""
    return (p * MM).astype(np.float32) if len(p) else np.zeros((1, 3), np.float32)
