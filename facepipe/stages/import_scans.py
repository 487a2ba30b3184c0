"""Stage import_scans: a real scan (OBJ/PLY, texture) to PLY with per-vertex colour + .pp landmarks.

All checks (landmark names, units, landmarks against the mesh) run before anything is
written; warnings about usable but suspicious landmarks go into the item's manifest
(``numbers.warnings``) and its log."""

from __future__ import annotations

from facepipe.io import write_landmarks, write_mesh
from facepipe.real import import_scan


def run(ctx):
    meta = ctx.item_meta
    scan = import_scan(ctx.inputs["mesh"], ctx.inputs["landmarks"], meta.get("landmark_names"),
                       meta.get("units", ctx.dataset.get("units", "auto")), ctx.item)
    for w in scan.warnings:
        ctx.log.warning("%s", w)
    write_mesh(ctx.outputs["mesh"], scan.mesh, binary=True)
    write_landmarks(ctx.outputs["landmarks"], scan.landmarks, mesh_name=ctx.final_outputs["mesh"].name)
    return {"vertices": len(scan.mesh.vertices), "faces": len(scan.mesh.faces), "landmarks": len(scan.landmarks),
            "unit_scale": scan.scale, "coloured": scan.mesh.colors is not None, "warnings": scan.warnings}
