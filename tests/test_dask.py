"""The Dask executor with real worker processes on loopback (issue 12).

A ``LocalCluster`` of 2 worker processes runs part of the project's own chain (the
simulated dataset: synth_albedo, synth_scans, reduced) and must give the bytes of the
process executor; a rerun submits no task. On the runner-test project: a worker killed
with SIGKILL during an item leads to a retry (worker_retries = 1) or a quarantine record
(0), with every output complete; a scheduler that goes away stops the run with one line
and the next run redoes only what is missing. Each test is bounded in time.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from facepipe import PROJECT_ROOT
from facepipe.bench.pipeline import REDUCED_SAMPLE
from facepipe.config import load_pipeline, parse_overrides
from facepipe.runner import EXIT_FAILED_ITEMS, Runner
from tests.test_runner import SLOW_TOML, make_project, mortal_project, runs

pytestmark = pytest.mark.timeout(240)

SIM_STAGES = ("synth_albedo", "synth_scans")
CHAIN_STAGES = ("synth_albedo", "synth_scans", "import_scans", "cleanup")  # cleanup: BLAS-heavy on real scans
FEWER = {"synth_scans.n_expressions": 1, "synth_scans.n_identities": 1}  # 2 simulated + 2 real scans


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client

    from facepipe.dask_executor import local_cluster

    with local_cluster(2) as lc, Client(lc) as client:
        yield lc, client


def targets() -> list[str]:
    """The simulated dataset and, once the chain has it, cleanup (of simulated and real scans)."""
    chain = load_pipeline(PROJECT_ROOT / "pipeline.toml").stages
    return [s for s in CHAIN_STAGES if s in chain]


def sim_pipeline(build: Path):
    chain = load_pipeline(PROJECT_ROOT / "pipeline.toml").stages
    sample = {**REDUCED_SAMPLE, **FEWER}
    overrides = parse_overrides([f"{k}={v}" for k, v in sample.items()
                                 if k.split(".")[0] in targets() and k.split(".")[1] in chain[k.split(".")[0]].params])
    return load_pipeline(PROJECT_ROOT / "pipeline.toml", build_dir=build, overrides=overrides)


def tree_digest(build: Path) -> dict[str, str]:
    """sha256 of every result file (not the runner's state or logs)."""
    return {str(p.relative_to(build)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(build.rglob("*")) if p.is_file() and not {".facepipe", "logs"} & set(p.relative_to(build).parts)}


def _without_times_and_paths(obj, build: Path):
    """``obj`` with timing entries dropped and its build directory's path replaced by a placeholder."""
    if isinstance(obj, dict):
        return {k: _without_times_and_paths(v, build) for k, v in obj.items()
                if not any(w in k for w in ("seconds", "timing", "time"))}
    if isinstance(obj, list):
        return [_without_times_and_paths(v, build) for v in obj]
    if isinstance(obj, str):
        return obj.replace(str(build), "BUILD")
    return obj


def test_dask_cluster_gives_the_bytes_of_the_process_executor_and_a_rerun_submits_nothing(tmp_path, cluster):
    lc, client = cluster
    serial = Runner(sim_pipeline(tmp_path / "processes"), jobs=2)
    assert serial.run(targets()) == 0
    runner = Runner(sim_pipeline(tmp_path / "dask"), scheduler=lc.scheduler_address)
    assert runner.executor == "dask"
    assert runner.run(targets()) == 0
    assert runner.submitted == serial.submitted >= 1 + 2
    a, b = tree_digest(tmp_path / "processes"), tree_digest(tmp_path / "dask")
    assert len(a) >= 8
    differ = sorted(f for f in a if a[f] != b.get(f))
    assert not differ or all(f.endswith(".json") for f in differ), differ
    for f in differ:  # item records may hold timings and their own build directory's paths, nothing else
        ja, jb = json.loads((tmp_path / "processes" / f).read_text()), json.loads((tmp_path / "dask" / f).read_text())
        assert _without_times_and_paths(ja, tmp_path / "processes") == _without_times_and_paths(jb, tmp_path / "dask"), f
    # the workers wrote the manifests (relative paths) and logs; they ran in the cluster's processes
    log = (tmp_path / "dask/logs/synth_scans/expr00.log").read_text()
    pids = set(client.run(os.getpid).values())
    assert any(f"pid {pid} " in log for pid in pids), log
    # PoCL threads per worker: the machine's cores shared by its 2 workers
    from facepipe.workers import usable_cores

    threads = client.run(lambda: os.environ.get("POCL_MAX_PTHREAD_COUNT"))
    assert set(threads.values()) == {str(max(1, usable_cores() // 2))}, threads

    again = Runner(sim_pipeline(tmp_path / "dask"), scheduler=lc.scheduler_address)
    assert again.run(targets()) == 0
    assert again.submitted == 0, "a rerun with nothing changed submits no task"


@pytest.mark.parametrize("retries", [1, 0])
def test_worker_killed_during_an_item_is_retried_then_quarantined(tmp_path, retries):
    texts = {f"t{i}": f"text {i}" for i in range(4)} | {"t1": "DIE ONCE", "t2": "DIE"}
    mortal_project(tmp_path, retries, texts)
    sys.path.insert(0, str(tmp_path))
    runner = Runner(load_pipeline(tmp_path / "pipeline.toml"), jobs=2, executor="dask")
    assert runner.run() == EXIT_FAILED_ITEMS
    out = tmp_path / "build/mortal"
    for i in (0, 3):
        assert (out / f"t{i}.txt").read_text() == f"TEXT {i}"
    dead = json.loads((tmp_path / "build/.facepipe/failed/mortal/t2.json").read_text())
    assert "worker died" in dead["error"], dead
    assert runs(tmp_path).count("mortal/t2") == retries + 1
    if retries:
        assert (out / "t1.txt").read_text() == "DIE ONCE", "retried on another worker after its worker died"
        assert not (tmp_path / "build/.facepipe/failed/mortal/t1.json").exists()
    else:
        assert not (out / "t1.txt").exists()
        assert "worker died" in json.loads((tmp_path / "build/.facepipe/failed/mortal/t1.json").read_text())["error"]
    assert not list((tmp_path / "build").rglob(".tmp-*")), "nothing half-written remains"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_scheduler_gone_stops_the_run_and_the_next_run_redoes_only_the_rest(tmp_path):
    make_project(tmp_path, n_items=12, stages=("slow",))
    (tmp_path / "stages/slow.toml").write_text(SLOW_TOML)
    bindir = Path(sys.executable).parent
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    scheduler = subprocess.Popen([bindir / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], env=env, **quiet)
    worker = None
    try:
        worker = subprocess.Popen([bindir / "dask", "worker", address, "--nthreads", "1", "--nworkers", "1",
                                   "--no-dashboard"], env=env, **quiet)
        run = subprocess.Popen([sys.executable, "-m", "facepipe", "--pipeline", str(tmp_path / "pipeline.toml"),
                                "run", "--scheduler", address], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
        out_dir = tmp_path / "build/slow"
        deadline = time.time() + 90
        while time.time() < deadline and len(list(out_dir.glob("t*.txt"))) < 2 and run.poll() is None:
            time.sleep(0.05)
        assert len(list(out_dir.glob("t*.txt"))) >= 2, "the run did not get going"
        os.killpg(scheduler.pid, signal.SIGKILL)
        out, _ = run.communicate(timeout=60)
    finally:
        for proc in (worker, scheduler):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=30)
    assert run.returncode == 2, out
    assert f"facepipe: error: lost the Dask scheduler at {address}" in out and "Traceback" not in out, out
    assert 2 <= len(list(out_dir.glob("t*.txt"))) < 12
    n = len(runs(tmp_path))
    again = subprocess.run([sys.executable, "-m", "facepipe", "--pipeline", str(tmp_path / "pipeline.toml"),
                            "run", "-j", "2"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    manifests = {p.stem for p in (tmp_path / "build/.facepipe/manifest/slow").glob("*.json")}
    assert len(manifests) == 12
    redone = runs(tmp_path)[n:]
    assert 0 < len(redone) <= 10 and len(set(redone)) == len(redone), redone
    for f in out_dir.glob("t*.txt"):
        assert f.read_text().startswith("BEGIN\n") and f.read_text().endswith("END\n")
    assert not list(out_dir.glob(".tmp-*"))


def test_readme_slurm_example_makes_a_job_script(tmp_path, monkeypatch):
    """The README's SLURMCluster example, up to the job script (no SLURM needed to write it)."""
    pytest.importorskip("dask_jobqueue")
    import re

    monkeypatch.chdir(tmp_path)  # its log_directory is relative

    readme = (PROJECT_ROOT / "README.md").read_text()
    block = re.search(r"```python\n(# facepipe on SLURM.*?)```", readme, re.S)
    assert block, "the README's SLURM example is missing"
    code = block.group(1).split("# -- submit")[0]  # the part that needs no queue
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    cluster = namespace["cluster"]
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "#SBATCH --cpus-per-task=32" in script and "#SBATCH -t 02:00:00" in script, script
    assert "--nthreads 1" in script and "--nworkers 32" in script, script
