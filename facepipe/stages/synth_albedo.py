"""Stage synth_albedo: the James scan's texture on the ICT UV layout, plus per-person modes."""

from __future__ import annotations

import numpy as np

from facepipe.errors import InputError
from facepipe.io import read_landmarks, read_mesh, write_image
from facepipe.synth.albedo import save_albedo, texture_basis, transfer_texture
from facepipe.synth.ict import load_ict


def run(ctx):
    model = load_ict(ctx.inputs["model"])
    james = read_mesh(ctx.inputs["james_mesh"])
    if james.texture is None or james.uv is None:
        raise InputError(ctx.inputs["james_mesh"], "needs texture coordinates and a texture image")
    lm = read_landmarks(ctx.inputs["james_landmarks"])
    try:
        L = np.array([lm[str(i)] for i in range(68)])
    except KeyError as e:
        raise InputError(ctx.inputs["james_landmarks"], f"needs the 68 iBUG landmarks, lacks {e}") from None
    p = ctx.params
    mean, layout, numbers = transfer_texture(model, james.vertices, james.faces, james.corner_uv(), james.texture,
                                             L, size=p["texture_size"], path=str(ctx.inputs["james_mesh"]))
    modes = texture_basis(mean, layout, p["n_texture_modes"], p["seed"])
    save_albedo(ctx.outputs["albedo"], mean, modes, numbers)
    write_image(ctx.outputs["preview"], mean)
    ctx.log.info("albedo: %s", numbers)
    return {"numbers": numbers}
