"""Stage register: one cleaned scan -> the prototype registered onto it (facepipe.register, paper §3.1 step 1)."""

from __future__ import annotations

from facepipe.io import write_json, write_landmarks, write_mesh
from facepipe.register import load_prototype, params_from_dict, register_scan


def run(ctx):
    params = params_from_dict(ctx.params)
    proto = load_prototype(ctx.inputs["prototype"], ctx.inputs["prototype_landmarks"], ctx.inputs["prototype_npz"],
                           max_loop_mm=params.max_loop_mm)
    mesh, landmarks, record, reg = register_scan(ctx.inputs["scan"], ctx.inputs["landmarks"], proto, params,
                                                 item=ctx.item)
    for note in reg.notes:
        ctx.log.info(note)
    write_mesh(ctx.outputs["mesh"], mesh, binary=True)
    write_landmarks(ctx.outputs["landmarks"], landmarks, mesh_name=ctx.final_outputs["mesh"].name)
    record = dict(record)
    seconds = record.pop("seconds")  # into the manifest: the record (read by pdm) is the same on every rerun
    write_json(ctx.outputs["record"], record)
    return {"seconds": seconds, "n_missing": record["n_missing"], "n_disagree": record["n_disagree"],
            "landmarks_missing": len(reg.missing)}
