"""Executors side by side: scans per minute with the process pool (1, 2 jobs) and Dask (1, 2 workers).

Each configuration runs the heaviest per-item stages that exist — ``synth_scans`` and,
when the chain has it, ``cleanup`` (which also takes the real scans through
``import_scans``) — through the CLI into a fresh copy of one build directory in which
``synth_albedo`` (a reduce every configuration shares) is already done. The wall time
is what a user waits: process start, planning, a Dask local cluster's start and
shutdown included. Each configuration runs :data:`THROUGHPUT_REPEATS` times, in rounds
over all four (so a slow spell of a shared machine hits each alike), and its record is the
fastest run (``wall_s``; ``wall_s_runs`` lists all). ``scans`` counts the items of the last stage, quarantined ones too (the
stage's work was done for them; a reduced-sample scan may fail a cleanup check).

``dask_task_overhead_ms``: the extra wall time per task of Dask (a local cluster started
beforehand, 2 workers) over the process pool (2 jobs), from a stage whose items do no
work: the slope of wall time against item count (``SMALL`` and ``LARGE`` items), so
start-up costs cancel (the fastest of :data:`REPEATS` runs of each).
"""

from __future__ import annotations

import shutil
import tempfile
import textwrap
import time
from pathlib import Path

from facepipe import PROJECT_ROOT
from facepipe.bench.pipeline import REDUCED_SAMPLE, reduced_sample_flags, run_cli
from facepipe.config import load_pipeline
from facepipe.runner import EXIT_FAILED_ITEMS, Runner

SMALL, LARGE = 20, 120  # items of the no-work stage for the per-task overhead
REPEATS = 3  # the fastest of this many runs of each no-work stage
THROUGHPUT_REPEATS = 3  # rounds of the four configurations; each record takes its fastest round
CONFIGS = [  # (record name, CLI flags)
    ("scans_per_min_processes_1", ["-j", "1"]),
    ("scans_per_min_processes_2", ["-j", "2"]),
    ("scans_per_min_dask_1_worker", ["--executor", "dask", "--workers", "1"]),
    ("scans_per_min_dask_2_workers", ["--executor", "dask", "--workers", "2"]),
]


def _flags(quick: bool, stages: list[str]) -> list[str]:
    """Reduced-sample flags of the chain's stages; more scans unless ``quick``."""
    sample = dict(REDUCED_SAMPLE)
    if not quick:
        sample.update({"synth_scans.n_expressions": 6, "synth_scans.n_identities": 4})
    return reduced_sample_flags(sample)


def _throughput(tmp: Path, quick: bool) -> tuple[list[dict], dict]:
    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    stages = ["synth_scans"] + (["cleanup"] if "cleanup" in pipeline.stages and not quick else [])
    flags = _flags(quick, stages)
    base = tmp / "base"
    proc = run_cli(base, "run", "synth_albedo", flags=flags)
    if proc.returncode != 0:
        raise RuntimeError(f"facepipe run synth_albedo failed:\n{proc.stderr}")
    walls: dict[str, list[float]] = {name: [] for name, _ in CONFIGS}
    done: dict[str, tuple[int, int]] = {}
    for _ in range(THROUGHPUT_REPEATS):  # rounds over all configurations: a slow spell hits each alike
        for name, extra in CONFIGS:
            build = tmp / name
            shutil.copytree(base, build)
            start = time.perf_counter()
            proc = run_cli(build, "run", *stages, *extra, flags=flags)
            walls[name].append(time.perf_counter() - start)
            if proc.returncode not in (0, EXIT_FAILED_ITEMS):  # a quarantined scan is work done all the same
                raise RuntimeError(f"facepipe run {' '.join(stages + extra)} failed:\n{proc.stderr}")
            done[name] = (len(list((build / ".facepipe/manifest" / stages[-1]).glob("*.json"))),
                          len(list((build / ".facepipe/failed" / stages[-1]).glob("*.json"))))
            shutil.rmtree(build)
    records, seconds = [], {}
    for name, extra in CONFIGS:
        scans, failed = done[name]
        seconds[name] = min(walls[name])
        records.append({"name": name, "value": 60.0 * (scans + failed) / seconds[name], "unit": "scans/min",
                        "better": "higher", "context": {"stages": "+".join(stages), "scans": scans + failed,
                                                        "quarantined": failed,
                                                        "wall_s": round(seconds[name], 2),
                                                        "wall_s_runs": [round(w, 2) for w in walls[name]],
                                                        "flags": " ".join(extra),
                                                        "sample": "reduced" if quick else "reduced, 10 simulated scans"}})
    return records, seconds


NOOP_MODULE = '''
"""A stage whose items do no work: it copies a few bytes (the runner's per-item cost alone)."""

def run(ctx):
    ctx.outputs["out"].write_bytes(ctx.inputs["src"].read_bytes())
'''

NOOP_STAGE = '''
name = "noop"
doc = "copies its input"
per = "item"
entry = "benchnoop:run"
[items]
dataset = "bits"
[inputs]
src = { dataset = "bits" }
[outputs]
out = "build/noop/{item}.txt"
'''


def _noop_project(root: Path, n: int) -> Path:
    (root / "stages").mkdir(parents=True)
    (root / "in").mkdir()
    (root / "benchnoop.py").write_text(NOOP_MODULE)
    (root / "stages/noop.toml").write_text(NOOP_STAGE)
    for i in range(n):
        (root / f"in/b{i:04d}.txt").write_text(str(i))
    (root / "pipeline.toml").write_text(textwrap.dedent('''
        [dataset.bits]
        glob = "in/*.txt"
        [pipeline]
        stages = ["noop"]
        '''))
    return root / "pipeline.toml"


def _noop_seconds(tmp: Path, n: int, **runner_args) -> float:
    import io

    root = tmp / f"noop-{n}-{runner_args.get('executor', 'processes')}"
    pipeline = load_pipeline(_noop_project(root, n))
    start = time.perf_counter()
    code = Runner(pipeline, jobs=2, out=io.StringIO(), **runner_args).run()
    seconds = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"the no-work stage failed in {root}")
    return seconds


def _overhead(tmp: Path) -> tuple[list[dict], dict]:
    from facepipe.dask_executor import local_cluster

    slope = {}
    pool = [min(_noop_seconds(tmp / f"p{r}", n) for r in range(REPEATS)) for n in (SMALL, LARGE)]
    slope["processes"] = (pool[1] - pool[0]) / (LARGE - SMALL)
    with local_cluster(2) as cluster:
        dask = [min(_noop_seconds(tmp / f"d{r}", n, scheduler=cluster.scheduler_address) for r in range(REPEATS))
                for n in (SMALL, LARGE)]
    slope["dask"] = (dask[1] - dask[0]) / (LARGE - SMALL)
    ctx = {"per_task_ms_processes_2": round(1e3 * slope["processes"], 2),
           "per_task_ms_dask_2_workers": round(1e3 * slope["dask"], 2), "items": f"{SMALL} and {LARGE}"}
    return [{"name": "dask_task_overhead_ms", "value": 1e3 * (slope["dask"] - slope["processes"]), "unit": "ms",
             "better": "lower", "context": ctx}], slope


def benchmarks(quick: bool = False) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        records, _ = _throughput(Path(tmp), quick)
        overhead, _ = _overhead(Path(tmp))
    return records + overhead
