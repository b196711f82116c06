"""The browser viewer (viser): the organ coloured by |u| [mm], the probe, live plots, controls.

Serving a saved reduced model (what ``viscera serve liver.vrom`` does)::

    from viscera.viewer import ViewerApp, reduced_model_catalog, run_viewer

    app = ViewerApp(reduced_model_catalog({"liver": "liver.vrom"}), host="127.0.0.1", port=8080)
    run_viewer(app)   # prints the URL and the loop's rate; Ctrl-C stops

The physics is passed in (a :class:`Catalog` of :class:`Scenario` objects, each holding a loop with
the methods of ``viscera.realtime.RealtimeLoop``), so the viewer runs on any such loop. See
docs/viewer.md.
"""

from __future__ import annotations

from viscera.viewer.app import Readout, ViewerApp, run_viewer
from viscera.viewer.sources import (
    Catalog,
    PhysicsLoop,
    Scenario,
    SurfaceGeometry,
    reduced_model_catalog,
    require_realtime,
)

__all__ = [
    "Catalog",
    "PhysicsLoop",
    "Readout",
    "Scenario",
    "SurfaceGeometry",
    "ViewerApp",
    "reduced_model_catalog",
    "require_realtime",
    "run_viewer",
]
