"""Benchmarks of the file readers (``benchmarks(quick)`` as ``facepipe.bench`` expects)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from facepipe import DATA_DIR
from facepipe.io.mesh import Mesh, read_mesh, write_mesh


def _best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def benchmarks(quick: bool = False) -> list[dict]:
    """Read times (s, best of a few) of a 10^5-vertex PLY (binary and ASCII) and the real OBJs."""
    n = 20_000 if quick else 100_000
    rng = np.random.default_rng(0)
    faces = (np.arange(2 * n - 4)[:, None] // 2 + np.arange(3)).astype(np.int32)
    mesh = Mesh(rng.normal(size=(n, 3)), faces, colors=rng.random((n, 3)).astype(np.float32), uv=rng.random((n, 2)))
    repeats = 2 if quick else 5
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        for binary in (True, False):
            path = Path(tmp) / "bench.ply"
            write_mesh(path, mesh, binary=binary)
            t = _best_of(lambda: read_mesh(path), repeats)
            kind = "binary" if binary else "ascii"
            records.append({"name": f"io.read_ply_{kind}", "value": t, "unit": "s", "better": "lower",
                            "context": {"vertices": n, "faces": len(faces), "colors": True, "uv": True}})
    for rel in ("scans/james/james.obj", "scans/meshmonk-demoface/DemoFace_10K.obj"):
        t = _best_of(lambda: read_mesh(DATA_DIR / rel), repeats)
        records.append({"name": f"io.read_obj_{Path(rel).stem}", "value": t, "unit": "s", "better": "lower",
                        "context": {"file": rel, "includes_texture_decode": rel.endswith("james.obj")}})
    return records
