"""Stage synth_gallery: a figure of raw simulated scans (like the paper's Fig. 1a/1b)."""

from __future__ import annotations

from facepipe.errors import InputError
from facepipe.io import read_landmarks, read_mesh
from facepipe.synth.gallery import pick, raw_scans_figure


def run(ctx):
    meshes, landmarks = ctx.inputs["meshes"], ctx.inputs["landmarks"]
    chosen = pick([i for i in meshes if i in landmarks], ctx.params["n_scans"])
    scans = {}
    for item in chosen:
        m = read_mesh(meshes[item])
        lm = read_landmarks(landmarks[item])
        if "30" not in lm:
            raise InputError(landmarks[item], "lacks the nose tip (landmark '30')", item)
        scans[item] = (m.vertices, m.faces, m.colors, lm["30"])
    raw_scans_figure(ctx.outputs["figure"], scans, columns=ctx.params["columns"])
    return {"scans_shown": len(scans)}
