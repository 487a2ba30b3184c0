"""Whole-chain timings through the CLI: a first run of the sample pipeline, and a no-op rerun.

Both run ``facepipe run -j 2`` on the project's ``pipeline.toml`` into a fresh temporary
build directory, as ``make`` does (``quick``: the reduced sample of :data:`REDUCED_SAMPLE`).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from facepipe import PROJECT_ROOT
from facepipe.config import load_pipeline

# A reduced sample (a few scans, small range images and textures): the end-to-end test and quick benchmarks.
REDUCED_SAMPLE = {
    "synth_albedo.texture_size": 128,
    "synth_scans.n_expressions": 3,
    "synth_scans.n_identities": 2,
    "synth_scans.image_scale": 0.5,
    "synth_gallery.n_scans": 4,
    "synth_images.n_images": 2,
    "synth_images.size": 96,
    "cleanup.grid_mm": 2.0,
    "cleanup.target_vertices": 2500,
    "cleanup.remesh_iterations": 2,
    "fit.size": 64,
    "fit.levels": 2,
    "fit_photos.size": 64,
    "fit_photos.levels": 2,
    "pdm.max_iterations": 2,
    "model.texture_size": 64,
}


def reduced_sample_flags(sample: dict | None = None) -> list[str]:
    """``--set`` flags for ``sample`` ({"stage.param": value}; None: :data:`REDUCED_SAMPLE`),
    for the stages and params the chain has."""
    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    flags = []
    for key, value in (REDUCED_SAMPLE if sample is None else sample).items():
        stage, param = key.split(".")
        if stage in pipeline.stages and param in pipeline.stages[stage].params:
            flags += ["--set", f"{key}={value}"]
    return flags


def run_cli(build: Path, *args: str, flags: list[str] = (), timeout: float = 1800) -> subprocess.CompletedProcess:
    """``python -m facepipe --build-dir BUILD FLAGS ARGS`` in the project root."""
    cmd = [sys.executable, "-m", "facepipe", "--build-dir", str(build), *flags, *args]
    return subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=timeout)


def benchmarks(quick: bool = False) -> list[dict]:
    flags = reduced_sample_flags() if quick else []
    ctx = {"jobs": 2, "sample": "reduced" if quick else "full (59 scans)"}
    with tempfile.TemporaryDirectory() as tmp:
        times = []
        for _ in range(2):
            start = time.perf_counter()
            proc = run_cli(Path(tmp) / "build", "run", "-j", "2", flags=flags)
            times.append(time.perf_counter() - start)
            if proc.returncode != 0:
                raise RuntimeError(f"facepipe run failed:\n{proc.stderr}")
    return [
        {"name": "pipeline_first_run_s", "value": times[0], "unit": "s", "better": "lower", "context": ctx},
        {"name": "pipeline_noop_rerun_s", "value": times[1], "unit": "s", "better": "lower",
         "context": {**ctx, "note": "nothing changed: no stage work"}},
    ]
