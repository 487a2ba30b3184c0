"""Stage cleanup: one raw scan (simulated or real) -> clean face surface, landmarks, record."""

from __future__ import annotations

from facepipe.cleanup import CleanupParams, clean_scan
from facepipe.cleanup.region import load_prototype
from facepipe.io import read_landmarks, read_mesh, write_json, write_landmarks, write_mesh

# Times in the cleanup's report: they go to the item's manifest (``numbers``), not into the record
# that later stages and the report read, so that a rerun that cleans to the same surface writes
# the same record and nothing downstream reruns.
TIMING_KEYS = ("seconds", "cpu_seconds", "step_seconds")


def run(ctx):
    mesh_path = ctx.inputs["scan"] or ctx.inputs["real"]
    lm_path = ctx.inputs["scan_landmarks"] or ctx.inputs["real_landmarks"]
    result = clean_scan(read_mesh(mesh_path), read_landmarks(lm_path), CleanupParams.from_dict(ctx.params),
                        load_prototype(ctx.inputs["prototype"]), path=mesh_path, item=ctx.item)
    write_mesh(ctx.outputs["mesh"], result.mesh, binary=True)
    write_landmarks(ctx.outputs["landmarks"], result.landmarks, mesh_name=ctx.final_outputs["mesh"].name)
    record = dict(result.report)
    timing = {k: record.pop(k) for k in TIMING_KEYS}
    write_json(ctx.outputs["record"], record)  # what the scan gave; the same bytes on every rerun
    numbers = {k: record[k] for k in ("vertices_in", "vertices_out", "components", "boundary_loops", "mouth",
                                      "lip_cut_length_mm", "filled_area_mm2")}
    return {**numbers, **timing}  # the item's manifest keeps the times
