"""Stage synth_scans: one simulated raw laser scan with landmarks and ground truth per item."""

from __future__ import annotations

from facepipe.synth import scans
from facepipe.synth.scanner import ScannerConfig


def items(params: dict) -> list[str]:
    return scans.items(params["n_expressions"], params["n_identities"])


def scanner_config(params: dict) -> ScannerConfig:
    """The scanner of the stage's params (``image_scale`` scales the 640x480 range image)."""
    return ScannerConfig().scaled(params["image_scale"])


def run(ctx):
    result = scans.generate(ctx.inputs["model"], ctx.inputs["albedo"], ctx.item, ctx.params["seed"],
                            scanner_config(ctx.params))
    scans.write_scan(result, ctx.outputs["mesh"], ctx.outputs["landmarks"], ctx.outputs["truth"],
                     mesh_name=ctx.final_outputs["mesh"].name)
    t = result.truth
    return {"vertices": int(len(result.mesh.vertices)), "faces": int(len(result.mesh.faces)),
            "outliers": int(t["outlier"].sum()), "noise_sigma_mm": float(t["noise_sigma"]),
            "expression": str(t["expression_label"])}
