"""Plain-array geometry, one job per function (shapes and units in each docstring).

Modules: ``frames`` (axis conventions and the two named rotation conventions),
``triangles`` (face normals, areas, vertex normals, orientation), ``topology``
(components, boundary loops, manifoldness, ``mesh_summary``), ``align`` (similarity /
Umeyama), ``sampling`` (bilinear image lookup), ``tps`` (thin-plate-spline warps), ``surface`` (closest surface points: libigl's AABB tree, the
surface's border), ``surface_lines`` (lines walked on a surface, values sampled along them). Arrays in, arrays out (``surface.SurfaceQuery`` keeps its
tree between queries): no mesh classes, no files; lengths are in whatever unit the caller's points are in (mm in this project).
"""
