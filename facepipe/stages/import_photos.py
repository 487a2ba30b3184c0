"""Stage import_photos: a real photo to PNG, its iBUG .pts landmarks checked against the image."""

from __future__ import annotations

from facepipe.io import write_image, write_landmarks
from facepipe.real import import_photo


def run(ctx):
    img, lm, numbers = import_photo(ctx.inputs["image"], ctx.inputs["landmarks"], ctx.item)
    if numbers["edge_as_0_based"] > 1.1 * numbers["edge_as_1_based"]:
        ctx.log.warning("%s: landmarks fit the image better read as 0-based (edge %.4f vs %.4f)",
                        ctx.inputs["landmarks"], numbers["edge_as_0_based"], numbers["edge_as_1_based"])
    write_image(ctx.outputs["image"], img)
    write_landmarks(ctx.outputs["landmarks"], lm)
    return numbers
