"""Model order reduction (the founding paper's Karhunen-Loeve method of snapshots).

Offline, full nonlinear solutions are sampled into a snapshot store; a basis is extracted from
them and the equilibrium equations are projected onto it. Modules (import them directly; this
package imports nothing, so that ``import viscera.rom`` stays cheap):

* :mod:`viscera.rom.problem`: :class:`OrganProblem`, the organ's mesh, material, supports and
  element, with a fingerprint that ties stored data to it;
* :mod:`viscera.rom.design`: :func:`design_cases`, training loads (surface node, direction,
  magnitude) from a scrambled Sobol design;
* :mod:`viscera.rom.store`: :class:`SnapshotStore`, the resumable Zarr store of training
  snapshots, tangents and other offline products;
* :mod:`viscera.rom.train`: :func:`train`, the cases as Dask tasks (``viscera train``), and
  :func:`map_tasks`, the generic resumable parallel map;
* :mod:`viscera.rom.pod` and :mod:`viscera.rom.stiffness`: the basis and the reduced solve;
* :mod:`viscera.rom.probe_design`: the whole-surface probe design (depth- and force-controlled
  sphere pushes and holds, full viscoelastic solves) and :mod:`viscera.rom.probe_metrics`, the
  error measures of benchmarks/rom_anywhere.py.

See docs/training.md.
"""
