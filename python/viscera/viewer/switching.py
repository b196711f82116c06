"""Model switching: which (model kind, material preset) scenario of the catalog is shown, and its
loop's life (started from rest when shown, stopped when left)."""

from __future__ import annotations

from viscera.viewer.sources import Catalog, Scenario


class ModelSwitcher:
    """The current scenario of ``catalog``, first ``kind`` and ``preset`` (default: the first
    available of each; ``ValueError`` naming the available ones if either cannot be opened)."""

    def __init__(self, catalog: Catalog, kind: str | None = None, preset: str | None = None):
        kinds, presets = catalog.available(catalog.kinds), catalog.available(catalog.presets)
        if not kinds or not presets:
            raise ValueError("the catalog offers no model that can be opened: "
                             + "; ".join(w for w in [*catalog.kinds.values(), *catalog.presets.values()] if w))
        self.catalog = catalog
        self.kind = kind or kinds[0]
        self.preset = preset or presets[0]
        for name, options, what in ((self.kind, kinds, "model kind"), (self.preset, presets, "material preset")):
            if name not in options:
                raise ValueError(f"{what} {name!r} is not available; available: {', '.join(options)}")
        self.scenario: Scenario | None = None

    def open(self, kind: str, preset: str, *, probe_radius: float, force_scale: float) -> Scenario:
        """Replaces the current scenario by ``catalog.open(kind, preset)`` and starts its loop from
        rest (a loop the catalog kept from an earlier visit is reset first). If the catalog
        refuses, its error propagates and the current scenario keeps running."""
        scenario = self.catalog.open(kind, preset)
        self.close_current()
        self.scenario, self.kind, self.preset = scenario, kind, preset
        loop = scenario.loop
        loop.set_probe(None)
        loop.reset()
        loop.set_probe_radius(probe_radius)
        loop.set_force_scale(force_scale)
        loop.start()
        return scenario

    def close_current(self) -> None:
        """Stops the current scenario's loop and releases what it holds."""
        if self.scenario is None:
            return
        scenario, self.scenario = self.scenario, None
        try:
            scenario.loop.stop()
        finally:
            if scenario.close is not None:
                scenario.close()

    def close(self) -> None:
        """Stops the current scenario and closes the catalog."""
        self.close_current()
        if self.catalog.close is not None:
            self.catalog.close()
