"""Organ geometry: the built-in liver phantom, mesh import/export, quality checks and repairs.

Everything works on :class:`MeshData` (plain arrays in metres) so that a bad mesh can be reported
and repaired before the engine's ``viscera.Mesh`` refuses it (``MeshData.to_core()``)::

    from viscera.meshing import liver_phantom, read_mesh, quality_report

    mesh = liver_phantom()                      # 0.20 x 0.15 x 0.10 m, paper-sized
    print(quality_report(mesh).format("mm"))
    organ = read_mesh("liver.stl", units="mm", target_size=5.0)   # tetrahedralised by netgen

See docs/meshing.md.
"""

from viscera.meshing.data import MeshData
from viscera.meshing.io import read_mesh, read_surface, write_mesh
from viscera.meshing.phantom import LiverShape, liver_inside, liver_phantom, liver_surface
from viscera.meshing.quality import (
    REPAIRS,
    SLIVER_DEG,
    MeshCheckError,
    Problem,
    QualityReport,
    check_mesh,
    dihedral_angles,
    quality_report,
    radius_ratios,
    tet_volumes,
)
from viscera.meshing.repair import repair_mesh
from viscera.meshing.surface import boundary_triangles, check_surface, enclosed_volume, orient_surface
from viscera.meshing.tetrahedralise import tetrahedralise

__all__ = [
    "MeshData",
    "LiverShape",
    "liver_phantom",
    "liver_surface",
    "liver_inside",
    "read_mesh",
    "read_surface",
    "write_mesh",
    "tetrahedralise",
    "check_mesh",
    "check_surface",
    "repair_mesh",
    "quality_report",
    "QualityReport",
    "Problem",
    "MeshCheckError",
    "boundary_triangles",
    "orient_surface",
    "enclosed_volume",
    "tet_volumes",
    "dihedral_angles",
    "radius_ratios",
    "REPAIRS",
    "SLIVER_DEG",
]
