"""Benchmark of the sample dataset's generation (``benchmarks(quick)`` as ``facepipe.bench`` expects)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from facepipe import DATA_DIR
from facepipe.synth import scans
from facepipe.synth.albedo import albedo_from_james, save_albedo
from facepipe.io.ict import load_ict
from facepipe.synth.scanner import ScannerConfig

ICT = DATA_DIR / "ict-face" / "ict_face_lite.npz"


def benchmarks(quick: bool = False) -> list[dict]:
    """``synth_scans_s``: seconds to generate the whole sample dataset in one process, serially:
    the albedo transfer (512² texture, 6 modes) and 35 + 24 scans at 640x480, written as
    PLY + .pp + truth .npz (the default ``make`` workload). Quick: the albedo and 6 scans,
    the total extrapolated to 59 scans (said in the context)."""
    ids = scans.items(35, 24)
    chosen = ids[::10] if quick else ids
    cfg = ScannerConfig()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        mean, modes, numbers = albedo_from_james(load_ict(ICT), DATA_DIR / "scans/james/james.obj",
                                                 DATA_DIR / "scans/james/james.ljson", 512, 6, 7)
        save_albedo(tmp / "albedo.npz", mean, modes, numbers)
        t_albedo = time.perf_counter() - t0
        vertices = 0
        t1 = time.perf_counter()
        for item in chosen:
            r = scans.generate(ICT, tmp / "albedo.npz", item, 7, cfg)
            scans.write_scan(r, tmp / f"{item}.ply", tmp / f"{item}.pp", tmp / f"{item}.truth.npz")
            vertices += len(r.mesh.vertices)
        t_scans = time.perf_counter() - t1
    per_scan = t_scans / len(chosen)
    total = t_albedo + per_scan * len(ids)
    ctx = {"scans_timed": len(chosen), "scans_in_dataset": len(ids), "range_image": f"{cfg.width}x{cfg.height}",
           "mean_vertices": vertices // len(chosen), "albedo_s": round(t_albedo, 3), "serial": True,
           "extrapolated": len(chosen) != len(ids)}
    return [{"name": "synth_scans_s", "value": total, "unit": "s", "better": "lower", "context": ctx},
            {"name": "synth_scan_per_item_s", "value": per_scan, "unit": "s", "better": "lower", "context": ctx}]
