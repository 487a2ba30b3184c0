"""Stage import_scans: a real scan (OBJ/PLY, texture) to PLY with per-vertex colour + .pp landmarks."""

from __future__ import annotations

from facepipe.io import write_landmarks, write_mesh
from facepipe.synth.real import import_scan


def run(ctx):
    meta = ctx.item_meta
    mesh, lm, scale = import_scan(ctx.inputs["mesh"], ctx.inputs["landmarks"], meta.get("landmark_names"),
                                  meta.get("units", ctx.dataset.get("units", "auto")), ctx.item)
    write_mesh(ctx.outputs["mesh"], mesh, binary=True)
    write_landmarks(ctx.outputs["landmarks"], lm, mesh_name=ctx.final_outputs["mesh"].name)
    return {"vertices": len(mesh.vertices), "faces": len(mesh.faces), "landmarks": len(lm),
            "unit_scale": scale, "coloured": mesh.colors is not None}
