"""Stage synth_albedo: the James scan's texture on the ICT UV layout, plus per-person modes."""

from __future__ import annotations

from facepipe.io import write_image
from facepipe.synth.albedo import albedo_from_james, save_albedo
from facepipe.io.ict import load_ict


def run(ctx):
    p = ctx.params
    mean, modes, numbers = albedo_from_james(load_ict(ctx.inputs["model"]), ctx.inputs["james_mesh"],
                                             ctx.inputs["james_landmarks"], p["texture_size"],
                                             p["n_texture_modes"], p["seed"])
    save_albedo(ctx.outputs["albedo"], mean, modes, numbers)
    write_image(ctx.outputs["preview"], mean)
    ctx.log.info("albedo: %s", numbers)
    return numbers
