"""End to end: the project's own pipeline.toml on a reduced sample, through the CLI.

Every stage of the chain runs together on a few scans and small images; a rerun does
no work; a changed parameter reruns exactly the stages it affects.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from facepipe import PROJECT_ROOT
from facepipe.bench.pipeline import reduced_sample_flags, run_cli
from facepipe.config import load_pipeline


def facepipe(build, *args, extra_sets=()) -> subprocess.CompletedProcess:
    return run_cli(build, *args, flags=reduced_sample_flags() + list(extra_sets), timeout=900)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    build = tmp_path_factory.mktemp("e2e") / "build"
    first = facepipe(build, "run", "-j", "2")
    assert first.returncode == 0, first.stdout + first.stderr
    return build, first


def test_every_stage_of_the_chain_is_done(built):
    build, _ = built
    status = facepipe(build, "status")
    assert status.returncode == 0, status.stderr
    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    lines = {ln.split()[0]: ln.split() for ln in status.stdout.splitlines()[1:] if ln and not ln.startswith(" ")}
    for stage in pipeline.stages:
        done, stale, failed, missing, waiting = map(int, lines[stage][2:7])
        assert done >= 1 and stale == failed == missing == waiting == 0, status.stdout
        for manifest in (build / ".facepipe/manifest" / stage).glob("*.json"):
            for path in json.loads(manifest.read_text())["outputs"].values():
                assert not Path(path).is_absolute() and (build / path).is_file(), path  # relative: movable
    report = (build / "report/index.html").read_text()
    for title in ("Simulated raw scans", "Synthetic photographs", "Real scans", "Real photographs", "Scan cleanup",
                  "Registration (stage register", "Fits to the real photographs", "PDM and face models"):
        assert title in report


def test_rerun_does_no_work(built):
    build, _ = built
    again = facepipe(build, "run", "-j", "2")
    assert again.returncode == 0, again.stderr
    assert " ran " not in again.stderr, again.stderr
    assert "up to date" in again.stderr


def test_forced_rerun_of_one_scan_changes_nothing_downstream(built):
    """Cleanup and registration are deterministic and their records hold no times or paths:
    rerunning one scan through both writes the same bytes, so the reduce stages stay up to date."""
    build, _ = built
    item = sorted(p.stem for p in (build / ".facepipe/manifest/register").glob("*.json"))[0]
    before = {p: p.read_bytes() for p in (build / "clean").glob(f"{item}.*")} | \
             {p: p.read_bytes() for p in (build / "register").glob(f"{item}.*")}
    forced = facepipe(build, "run", "cleanup", "register", "--items", item, "--force")
    assert forced.returncode == 0, forced.stderr
    assert "cleanup: ran 1," in forced.stderr and "register: ran 1," in forced.stderr, forced.stderr
    assert {p: p.read_bytes() for p in before} == before, "a rerun of the same scan wrote other bytes"
    again = facepipe(build, "run", "-j", "2")
    assert again.returncode == 0, again.stderr
    assert " ran " not in again.stderr, again.stderr


def test_changed_param_reruns_only_what_it_affects(built):
    build, _ = built
    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    changed = facepipe(build, "run", "-j", "2", extra_sets=["--set", "synth_gallery.columns=2"])
    assert changed.returncode == 0, changed.stderr
    ran = {ln.split(":")[0] for ln in changed.stderr.splitlines() if ": ran " in ln}
    assert ran == {"synth_gallery"} | set(pipeline.downstream("synth_gallery")), changed.stderr


def test_model_based_reregistration_uses_the_registrations_params(built):
    """pdm's model-based re-registration (model_rest_mix > 0) re-registers with the params the
    register stage ran with, pipeline overrides included: every registration record carries them."""
    build, _ = built
    sets = ["--set", "pdm.model_rest_mix=0.5", "--set", "register.arap_stretch_limit=0.3"]
    run = facepipe(build, "run", "pdm", extra_sets=sets)
    assert run.returncode == 0, run.stderr
    assert "register: ran " in run.stderr and "pdm: ran 1," in run.stderr, run.stderr
    records = [json.loads(p.read_text()) for p in sorted((build / "register").glob("*.json"))]
    assert records and all(r["params"]["arap_stretch_limit"] == 0.3 for r in records)
    summary = json.loads((build / "pdm" / "summary.json").read_text())
    assert summary["model_rest_mix"] == 0.5 and len(summary["earlier_passes"]) == 1
    restored = facepipe(build, "run", "-j", "2")                 # back to the defaults for any later use
    assert restored.returncode == 0, restored.stderr
