"""Stage synth_images: synthetic photographs with known pose, light, shape and texture."""

from __future__ import annotations

from facepipe.io import write_image, write_json, write_landmarks
from facepipe.synth import images


def items(params: dict) -> list[str]:
    return images.items(params["n_images"])


def run(ctx):
    p = ctx.params
    img, pts, truth = images.synth_image(ctx.inputs["model"], ctx.inputs["albedo"], ctx.item, p["seed"],
                                         p["size"], p["n_shape"])
    truth["jpeg_quality"] = p["quality"]
    write_image(ctx.outputs["image"], img, quality=p["quality"])
    write_landmarks(ctx.outputs["landmarks"], pts)
    write_json(ctx.outputs["truth"], truth)
    return {"visible_landmarks": int(sum(truth["landmarks_visible"]))}
