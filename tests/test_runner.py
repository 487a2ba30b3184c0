"""The stage runner: reruns, quarantine, reduce with left-out items, atomicity, locking, errors.

Every test builds a small project in a temporary directory: a ``pipeline.toml``, two
or three stage files and a stage module whose items record each execution in
``runs.log``, so "a rerun does no work" is checked by counting executions.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from facepipe.config import load_pipeline
from facepipe.errors import ConfigError, FacepipeError
from facepipe.runner import EXIT_FAILED_ITEMS, BuildLock, Runner

STAGE_MODULE = '''
"""Stages for the runner tests."""
import os, time
from pathlib import Path

def _record(ctx):
    with open(Path(__file__).parent / "runs.log", "a") as fh:
        fh.write(f"{ctx.stage}/{ctx.item}\\n")

def upper(ctx):
    _record(ctx)
    text = ctx.inputs["text"].read_text()
    if "FAIL" in text:
        raise ValueError(f"cannot process {ctx.item}")
    time.sleep(ctx.params["delay"])
    ctx.outputs["out"].write_text(text.upper() + ctx.params["suffix"])
    return {"chars": len(text)}

def slow_write(ctx):
    _record(ctx)
    body = (ctx.item + "\\n") * 20000
    with open(ctx.outputs["out"], "w") as fh:
        fh.write("BEGIN\\n")
        for i in range(0, len(body), 4096):
            fh.write(body[i:i + 4096]); fh.flush(); time.sleep(0.005)
        fh.write("END\\n")

def combine(ctx):
    _record(ctx)
    parts = [f"{k}:{v.read_text()}" for k, v in sorted(ctx.inputs["parts"].items())]
    ctx.outputs["all"].write_text("\\n".join(parts) + f"\\nleft out: {ctx.left_out}")

def items(params):
    return [f"gen{i}" for i in range(params["count"])]

def generated(ctx):
    _record(ctx)
    ctx.outputs["out"].write_text(ctx.item)

def forgetful(ctx):
    _record(ctx)

def helped(ctx):
    _record(ctx)
    import testhelper  # inside the function: the code hash must still see it
    ctx.outputs["out"].write_text(testhelper.shout(ctx.inputs["text"].read_text()))

def mortal(ctx):
    """Dies (SIGKILL, as the OOM killer does) on "DIE"; on "DIE ONCE" only the first time."""
    _record(ctx)
    text = ctx.inputs["text"].read_text()
    flag = Path(__file__).parent / f"died-{ctx.item}"
    if "DIE" in text and not ("ONCE" in text and flag.exists()):
        flag.touch()
        ctx.outputs["out"].write_text("half")
        os.kill(os.getpid(), 9)
    time.sleep(ctx.params["delay"])
    ctx.outputs["out"].write_text(text.upper())

def pocl_env(ctx):
    _record(ctx)
    ctx.outputs["out"].write_text(os.environ.get("POCL_MAX_PTHREAD_COUNT", "unset"))

def pick(ctx):
    _record(ctx)
    ctx.outputs["out"].write_text(f"{ctx.inputs['text'].read_text()} other={ctx.inputs['other']}")

def disk_full(ctx):
    import errno
    _record(ctx)
    if "FULL" in ctx.inputs["text"].read_text():
        with open(ctx.outputs["out"], "w") as fh:
            fh.write("partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(ctx.outputs["out"]))
    ctx.outputs["out"].write_text("ok")
'''

HELPER_MODULE = '''
def shout(text):
    return text.upper()
'''

UPPER_TOML = '''
name = "upper"
doc = "Upper-case each text file"
per = "item"
entry = "teststages:upper"
[items]
dataset = "texts"
[inputs]
text = { dataset = "texts" }
[outputs]
out = "build/upper/{item}.txt"
[params.suffix]
type = "str"
default = "!"
doc = "appended to each output"
[params.delay]
type = "float"
default = 0.0
doc = "seconds to sleep per item"
'''

COMBINE_TOML = '''
name = "combine"
doc = "Concatenate all upper-cased files"
per = "all"
entry = "teststages:combine"
min_items = 2
[inputs]
parts = { stage = "upper", output = "out" }
[outputs]
all = "build/combine/all.txt"
'''


def make_project(tmp: Path, n_items: int = 4, stages=("upper", "combine"), extra: str = "") -> Path:
    (tmp / "stages").mkdir(parents=True, exist_ok=True)
    (tmp / "inputs").mkdir(exist_ok=True)
    (tmp / "teststages.py").write_text(STAGE_MODULE)
    (tmp / "stages" / "upper.toml").write_text(UPPER_TOML)
    (tmp / "stages" / "combine.toml").write_text(COMBINE_TOML)
    for i in range(n_items):
        (tmp / "inputs" / f"t{i}.txt").write_text(f"text number {i}")
    chain = ", ".join(f'"{s}"' for s in stages)
    (tmp / "pipeline.toml").write_text(textwrap.dedent(f'''
        [dataset]
        name = "test"
        [dataset.texts]
        glob = "inputs/*.txt"
        [pipeline]
        stages = [{chain}]
        ''') + extra)
    return tmp / "pipeline.toml"


PICK_TOML = '''
name = "pick"
doc = "Items of upper or of lower (a stage of another chain), reading whichever has it"
per = "item"
entry = "teststages:pick"
[items]
stage = ["upper", "lower"]
[inputs]
text = { stage = "upper", output = "out", optional = true }
other = { stage = "lower", output = "out", optional = true }
[outputs]
out = "build/pick/{item}.txt"
'''


def runs(tmp: Path) -> list[str]:
    log = tmp / "runs.log"
    return log.read_text().split() if log.exists() else []


def run(tmp: Path, *targets, jobs=1, force=False) -> int:
    if str(tmp) not in sys.path:
        sys.path.insert(0, str(tmp))
    import importlib

    if "teststages" in sys.modules:  # each test has its own module file
        importlib.reload(sys.modules["teststages"])
    return Runner(load_pipeline(tmp / "pipeline.toml"), jobs=jobs).run(list(targets) or None, force=force)


@pytest.fixture(autouse=True)
def _isolated_module(tmp_path):
    sys.modules.pop("teststages", None)
    yield
    sys.modules.pop("teststages", None)
    if str(tmp_path) in sys.path:
        sys.path.remove(str(tmp_path))


def test_rerun_does_no_work_and_changes_rerun_exactly_the_affected_items(tmp_path):
    make_project(tmp_path)
    assert run(tmp_path) == 0
    assert sorted(runs(tmp_path)) == sorted([f"upper/t{i}" for i in range(4)] + ["combine/None"])
    assert (tmp_path / "build/upper/t2.txt").read_text() == "TEXT NUMBER 2!"
    n = len(runs(tmp_path))

    assert run(tmp_path) == 0
    assert len(runs(tmp_path)) == n, "a rerun with nothing changed must do no work"

    (tmp_path / "inputs/t1.txt").write_text("changed")
    assert run(tmp_path) == 0
    assert runs(tmp_path)[n:] == ["upper/t1", "combine/None"]
    assert "t1:CHANGED!" in (tmp_path / "build/combine/all.txt").read_text()

    # touching a file without changing its content reruns nothing (content hashes)
    n = len(runs(tmp_path))
    os.utime(tmp_path / "inputs/t0.txt", (time.time() + 5, time.time() + 5))
    assert run(tmp_path) == 0
    assert len(runs(tmp_path)) == n

    # a param change reruns the stage's items and, as their outputs change, the reduce
    (tmp_path / "pipeline.toml").write_text((tmp_path / "pipeline.toml").read_text() + '\n[params.upper]\nsuffix = "?"\n')
    assert run(tmp_path) == 0
    assert sorted(runs(tmp_path)[n:]) == sorted([f"upper/t{i}" for i in range(4)] + ["combine/None"])


def test_code_change_reruns_the_stage(tmp_path):
    make_project(tmp_path)
    run(tmp_path)
    n = len(runs(tmp_path))
    (tmp_path / "teststages.py").write_text(STAGE_MODULE + "\n# a comment changes the code hash\n")
    run(tmp_path)
    assert len(runs(tmp_path)) - n == 5


def test_new_input_item_runs_only_that_item_and_the_reduce(tmp_path):
    make_project(tmp_path)
    run(tmp_path)
    n = len(runs(tmp_path))
    (tmp_path / "inputs/t9.txt").write_text("new one")
    run(tmp_path)
    assert runs(tmp_path)[n:] == ["upper/t9", "combine/None"]


def test_failing_item_is_quarantined_and_the_reduce_runs_without_it(tmp_path):
    make_project(tmp_path)
    (tmp_path / "inputs/t2.txt").write_text("please FAIL")
    assert run(tmp_path) == EXIT_FAILED_ITEMS
    record = json.loads((tmp_path / "build/.facepipe/failed/upper/t2.json").read_text())
    assert "cannot process t2" in record["error"]
    assert "Traceback" in record["traceback"] and record["digest"]
    combined = (tmp_path / "build/combine/all.txt").read_text()
    assert "t2:" not in combined and "left out: ['t2']" in combined
    for i in (0, 1, 3):
        assert (tmp_path / f"build/upper/t{i}.txt").is_file()

    runner = Runner(load_pipeline(tmp_path / "pipeline.toml"))
    rows = {r["stage"]: r for r in runner.status()}
    assert rows["upper"]["done"] == 3 and rows["upper"]["failed"] == 1
    assert "cannot process t2" in [i for i in rows["upper"]["items"] if i["item"] == "t2"][0]["reason"]

    # a rerun retries the failed item only; fixing its input makes everything done
    n = len(runs(tmp_path))
    assert run(tmp_path) == EXIT_FAILED_ITEMS
    assert runs(tmp_path)[n:] == ["upper/t2"], "only the failed item is retried; the reduce is current"
    (tmp_path / "inputs/t2.txt").write_text("fixed")
    assert run(tmp_path) == 0
    assert not (tmp_path / "build/.facepipe/failed/upper/t2.json").exists()
    assert "t2:FIXED!" in (tmp_path / "build/combine/all.txt").read_text()


def test_reduce_waits_when_too_few_items_succeeded(tmp_path):
    make_project(tmp_path, n_items=2)
    (tmp_path / "inputs/t0.txt").write_text("FAIL")
    assert run(tmp_path) == EXIT_FAILED_ITEMS
    assert not (tmp_path / "build/combine/all.txt").exists()
    rows = {r["stage"]: r for r in Runner(load_pipeline(tmp_path / "pipeline.toml")).status()}
    assert rows["combine"]["waiting"] == 1
    assert "min_items = 2" in rows["combine"]["items"][0]["reason"]


def test_stage_that_forgets_an_output_fails_cleanly(tmp_path):
    make_project(tmp_path, stages=("upper", "forgetful"))
    (tmp_path / "stages/forgetful.toml").write_text(UPPER_TOML.replace('"upper"', '"forgetful"').replace(
        "teststages:upper", "teststages:forgetful").replace("build/upper/", "build/forgetful/"))
    assert run(tmp_path) == EXIT_FAILED_ITEMS
    err = json.loads((tmp_path / "build/.facepipe/failed/forgetful/t0.json").read_text())["error"]
    assert "did not write its declared output(s): out" in err
    assert not list((tmp_path / "build").rglob(".tmp-*"))


def test_generated_items_and_force(tmp_path):
    make_project(tmp_path, stages=("generated",), extra="\n[params.generated]\ncount = 3\n")
    (tmp_path / "stages/generated.toml").write_text('''
name = "generated"
doc = "items from a function"
per = "item"
entry = "teststages:generated"
[items]
function = "teststages:items"
[outputs]
out = "build/gen/{item}.txt"
[params.count]
type = "int"
default = 1
doc = "how many items"
''')
    run(tmp_path)
    assert sorted(runs(tmp_path)) == ["generated/gen0", "generated/gen1", "generated/gen2"]
    run(tmp_path, force=True)
    assert len(runs(tmp_path)) == 6


def test_parallel_run_matches_serial(tmp_path):
    serial, parallel = tmp_path / "s", tmp_path / "p"
    for d in (serial, parallel):
        make_project(d, n_items=6)
    sys.path.insert(0, str(serial))
    assert run(serial, jobs=1) == 0
    sys.path.remove(str(serial))
    sys.modules.pop("teststages", None)
    assert run(parallel, jobs=2) == 0
    for f in sorted((serial / "build/upper").glob("*.txt")):
        assert f.read_text() == (parallel / "build/upper" / f.name).read_text()
    assert (serial / "build/combine/all.txt").read_text() == (parallel / "build/combine/all.txt").read_text()
    assert (parallel / "build/logs/upper/t3.log").read_text().count("done in") == 1


@pytest.mark.parametrize(
    "patch, key",
    [
        (("UPPER", 'per = "item"', 'per = "item"\ncolour = "red"'), "colour"),
        (("UPPER", 'default = "!"', "default = 3"), "params.suffix.default"),
        (("PIPE", "", '\n[params.upper]\nsufix = "x"\n'), "params.upper.sufix"),
        (("PIPE", "", '\n[params.upper]\ndelay = "slow"\n'), "params.upper.delay"),
        (("COMBINE", 'output = "out"', 'output = "nope"'), "inputs.parts.output"),
        (("PIPE", 'glob = "inputs/*.txt"', 'glob = "nothing/*.txt"'), "dataset.texts.glob"),
        (("UPPER", 'dataset = "texts" }', 'stage = "combine", output = "all" }'), "pipeline.stages"),
    ],
    ids=["unknown-key", "param-type", "unknown-override", "override-type", "bad-output-ref", "empty-glob", "cycle"],
)
def test_config_errors_name_the_file_and_key(tmp_path, patch, key):
    make_project(tmp_path)
    which, old, new = patch
    target = {"UPPER": tmp_path / "stages/upper.toml", "COMBINE": tmp_path / "stages/combine.toml",
              "PIPE": tmp_path / "pipeline.toml"}[which]
    text = target.read_text()
    target.write_text(text.replace(old, new, 1) if old else text + new)
    with pytest.raises(ConfigError) as err:
        load_pipeline(tmp_path / "pipeline.toml")
    message = str(err.value)
    assert key in message, message
    assert (".toml" in message), message


def _cli(tmp: Path, *args, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(tmp)}
    return subprocess.Popen([sys.executable, "-m", "facepipe", "--pipeline", str(tmp / "pipeline.toml"), *args],
                            cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_second_run_is_refused_while_the_lock_is_held(tmp_path):
    make_project(tmp_path)
    with BuildLock(tmp_path / "build/.facepipe/lock"):
        proc = _cli(tmp_path, "run")
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "in use by pid" in out and str(os.getpid()) in out
    assert not (tmp_path / "build/upper").exists()


SLOW_TOML = '''
name = "slow"
doc = "writes big files slowly"
per = "item"
entry = "teststages:slow_write"
[items]
dataset = "texts"
[outputs]
out = "build/slow/{item}.txt"
'''


def _start_slow_run(tmp_path: Path, min_done: int) -> tuple[subprocess.Popen, Path]:
    """A `facepipe run -j 2` of 12 slow items in its own process group, once ``min_done`` are written."""
    make_project(tmp_path, n_items=12, stages=("slow",))
    (tmp_path / "stages/slow.toml").write_text(SLOW_TOML)
    proc = _cli(tmp_path, "run", "-j", "2", start_new_session=True)
    out_dir = tmp_path / "build/slow"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out_dir.glob("t*.txt"))) < min_done:
        time.sleep(0.05)
    return proc, out_dir


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_interrupted_run_leaves_no_partial_files_and_rerun_redoes_only_the_rest(tmp_path, sig):
    proc, out_dir = _start_slow_run(tmp_path, 3)
    assert len(list(out_dir.glob("t*.txt"))) >= 3, "the run did not get going"
    os.killpg(proc.pid, sig)  # the whole process group, as a terminal or CI timeout does
    proc.communicate(timeout=60)
    if sig == signal.SIGINT:
        assert proc.returncode == 130
        assert not list(out_dir.glob(".tmp-*")), "SIGINT must clean up temporary files"
    done = sorted(out_dir.glob("t*.txt"))
    assert 3 <= len(done) < 12, "the run should have been stopped part-way"
    for f in done:
        text = f.read_text()
        assert text.startswith("BEGIN\n") and text.endswith("END\n"), f"{f.name} is half-written"
    # an item whose file was renamed but whose manifest was not yet written when the run was
    # stopped is redone too (the manifests are looked at now: the rerun writes its own)
    manifests = {p.stem for p in (tmp_path / "build/.facepipe/manifest/slow").glob("*.json")}
    n_before = len(runs(tmp_path))
    proc = _cli(tmp_path, "run")
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    rerun = runs(tmp_path)[n_before:]
    expected = {f"slow/t{i}" for i in range(12)} - {f"slow/{f.stem}" for f in done}
    assert expected <= set(rerun) <= expected | {f"slow/{f.stem}" for f in done if f.stem not in manifests}
    assert len(list(out_dir.glob("t*.txt"))) == 12
    assert not list(out_dir.glob(".tmp-*"))


def test_dry_run_does_nothing(tmp_path):
    make_project(tmp_path)
    proc = _cli(tmp_path, "run", "--dry-run")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert "upper: 4 to run" in out and "not built yet" in out
    assert runs(tmp_path) == []
    run(tmp_path)
    (tmp_path / "inputs/t1.txt").write_text("changed")
    proc = _cli(tmp_path, "run", "--dry-run")
    out, _ = proc.communicate(timeout=60)
    assert "upper: 1 to run" in out and "t1: inputs changed: text" in out
    # a stale upstream item is not done, so the reduce already sees its inputs change
    assert "combine: 1 to run" in out and "_all: inputs changed: parts" in out
    n = len(runs(tmp_path))
    assert run(tmp_path) == 0 and runs(tmp_path)[n:] == ["upper/t1", "combine/None"]


def test_stage_errors_are_facepipe_errors(tmp_path):
    make_project(tmp_path)
    with pytest.raises(FacepipeError, match="unknown stage 'nope'"):
        run(tmp_path, "nope")


# ---------------------------------------------------------------- Foundation 2 (issue 7)


def stage_like_upper(tmp: Path, name: str, func: str) -> None:
    """A per-item stage over the texts, like ``upper``, named ``name``, running ``teststages:func``."""
    (tmp / f"stages/{name}.toml").write_text(UPPER_TOML.replace('"upper"', f'"{name}"').replace(
        "teststages:upper", f"teststages:{func}").replace("build/upper/", f"build/{name}/"))


def test_helper_module_change_reruns_the_stage_without_a_code_entry(tmp_path):
    make_project(tmp_path, stages=("helped",))
    stage_like_upper(tmp_path, "helped", "helped")
    assert "code" not in (tmp_path / "stages/helped.toml").read_text()
    (tmp_path / "testhelper.py").write_text(HELPER_MODULE)
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == 4
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == 4, "nothing changed: no work"
    (tmp_path / "testhelper.py").write_text(HELPER_MODULE + "\n# the helper changed\n")
    sys.modules.pop("testhelper", None)
    proc = _cli(tmp_path, "run", "--dry-run")
    out, _ = proc.communicate(timeout=60)
    assert "helped: 4 to run" in out and "code changed: testhelper.py" in out, out
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == 8


def test_project_stage_code_covers_its_transitive_imports_and_kernels():
    from facepipe import PROJECT_ROOT
    from facepipe.runner import code_files

    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    # report draws the gallery (facepipe.synth.gallery), which imports facepipe.atomic inside a function;
    # the renderer's modules bring the kernels and facepipe.device; no hand-written list had all of these
    for stage, reached in [("report", {"facepipe/synth/gallery.py", "facepipe/report.py"}),
                           ("synth_scans", {"facepipe/synth/scans.py", "facepipe/synth/scanner.py"})]:
        files = {str(f.relative_to(PROJECT_ROOT)) for f in code_files(pipeline.stages[stage], PROJECT_ROOT)}
        assert reached | {"facepipe/__init__.py", "facepipe/errors.py", "facepipe/atomic.py", "facepipe/device.py",
                          "kernels/raster.cl", f"stages/{stage}.toml", f"facepipe/stages/{stage}.py"} <= files, files
        assert "facepipe/runner.py" not in files and "facepipe/cli.py" not in files


def test_cleanup_code_does_not_cover_the_registration():
    """The cleanup stage shares the colour cues and surface queries with the registration
    (facepipe.cues, facepipe.geom), not the register package: a change to the registration
    must not rerun every scan's cleanup."""
    from facepipe import PROJECT_ROOT
    from facepipe.runner import code_files

    pipeline = load_pipeline(PROJECT_ROOT / "pipeline.toml")
    files = {str(f.relative_to(PROJECT_ROOT)) for f in code_files(pipeline.stages["cleanup"], PROJECT_ROOT)}
    assert {"facepipe/cues/brows.py", "facepipe/geom/surface.py", "facepipe/cleanup/region.py"} <= files, files
    assert not [f for f in files if f.startswith(("facepipe/register/", "facepipe/pdm/", "facepipe/fit/"))], files


def test_code_globs_are_for_non_python_files_only(tmp_path):
    make_project(tmp_path)
    upper = tmp_path / "stages/upper.toml"
    upper.write_text(upper.read_text().replace('per = "item"', 'per = "item"\ncode = ["*.py"]'))
    with pytest.raises(ConfigError, match=r"upper.toml: \[code\].*non-Python"):
        load_pipeline(tmp_path / "pipeline.toml")


def mortal_project(tmp: Path, retries: int, texts: dict[str, str]) -> None:
    make_project(tmp, n_items=0, stages=("mortal",), extra=f"\n[params.mortal]\ndelay = 0.3\n")
    pipeline = tmp / "pipeline.toml"
    pipeline.write_text(pipeline.read_text().replace("[pipeline]", f"[pipeline]\nworker_retries = {retries}"))
    stage_like_upper(tmp, "mortal", "mortal")
    for name, text in texts.items():
        (tmp / f"inputs/{name}.txt").write_text(text)


def test_killed_worker_quarantines_its_item_and_the_others_go_on(tmp_path):
    texts = {f"t{i}": f"text {i}" for i in range(6)} | {"t2": "DIE"}
    mortal_project(tmp_path, 0, texts)
    assert run(tmp_path, jobs=2) == EXIT_FAILED_ITEMS
    record = json.loads((tmp_path / "build/.facepipe/failed/mortal/t2.json").read_text())
    assert "worker died" in record["error"] and "SIGKILL" in record["error"], record
    for i in (0, 1, 3, 4, 5):
        assert (tmp_path / f"build/mortal/t{i}.txt").read_text() == f"TEXT {i}"
    assert not (tmp_path / "build/mortal/t2.txt").exists()
    assert not list((tmp_path / "build").rglob(".tmp-*")), "the dead worker's half file must be removed"
    assert not list((tmp_path / "build/.facepipe/running").rglob("*.json"))
    # the rerun retries the quarantined item (and only it)
    n = len(runs(tmp_path))
    (tmp_path / "inputs/t2.txt").write_text("fine now")
    assert run(tmp_path, jobs=2) == 0
    assert runs(tmp_path)[n:] == ["mortal/t2"]
    assert not (tmp_path / "build/.facepipe/failed/mortal/t2.json").exists()


def test_killed_worker_item_is_retried_once_by_default(tmp_path):
    texts = {f"t{i}": f"text {i}" for i in range(4)} | {"t1": "DIE ONCE"}
    mortal_project(tmp_path, 1, texts)
    assert run(tmp_path, jobs=2) == 0
    assert (tmp_path / "build/mortal/t1.txt").read_text() == "DIE ONCE"
    assert runs(tmp_path).count("mortal/t1") == 2
    assert not (tmp_path / "build/.facepipe/failed/mortal/t1.json").exists()


def test_disk_full_stops_the_run_with_one_line_naming_the_file(tmp_path):
    make_project(tmp_path, stages=("disk",))
    stage_like_upper(tmp_path, "disk", "disk_full")
    (tmp_path / "inputs/t1.txt").write_text("FULL")
    proc = _cli(tmp_path, "run")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    final = tmp_path / "build/disk/t1.txt"
    assert f"facepipe: error: {final}: No space left on device" in out, out
    assert "Traceback" not in out and "the run stopped" in out
    assert "disk/t2" not in runs(tmp_path), "no more items after the disk is full"
    assert not final.exists() and not list((tmp_path / "build").rglob(".tmp-*"))
    assert not (tmp_path / "build/.facepipe/failed/disk/t1.json").exists(), "not the item's fault"


def test_failure_record_that_cannot_be_written_stops_the_run_and_says_why(tmp_path, monkeypatch):
    import errno

    from facepipe import runner as runner_module
    from facepipe.errors import RunStopped

    make_project(tmp_path, stages=("upper",))
    (tmp_path / "inputs/t0.txt").write_text("FAIL")
    real_write = runner_module.write_text

    def full_for_records(path, text):
        if "/failed/" in str(path):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real_write(path, text)

    monkeypatch.setattr(runner_module, "write_text", full_for_records)
    with pytest.raises(RunStopped) as err:
        run(tmp_path)
    msg = str(err.value)
    assert "upper/t0 failed (ValueError: cannot process t0)" in msg
    assert "failure record could not be written" in msg and "failed/upper/t0.json: No space left" in msg


def test_unwritable_or_wrong_build_dir_is_one_clear_line(tmp_path, monkeypatch):
    import errno

    from facepipe.errors import RunStopped

    make_project(tmp_path)
    a_file = tmp_path / "not-a-dir"
    a_file.write_text("x")
    proc = _cli(tmp_path, "--build-dir", str(a_file), "run")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and out.count("\n") == 1, out
    assert f"the build directory {a_file} is not a directory" in out
    proc = _cli(tmp_path, "--build-dir", str(a_file), "status")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "is not a directory" in out and "Traceback" not in out, out

    build = tmp_path / "ro-build"
    real_mkdir = Path.mkdir

    def read_only(self, *a, **kw):  # as a read-only mount answers (tests may run as root: chmod would not do)
        if self == build or build in self.parents:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", read_only)
    runner = Runner(load_pipeline(tmp_path / "pipeline.toml", build_dir=build))
    with pytest.raises(RunStopped, match=f"cannot write to the build directory {build}: .*Read-only file system"):
        runner.run()


def test_status_into_a_closed_pipe_exits_quietly(tmp_path):
    make_project(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "facepipe", "--pipeline", str(tmp_path / "pipeline.toml"),
                             "status", "-v"], cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(tmp_path)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # like `| head -1` exiting before the first line
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert err == "", err
    assert proc.returncode == 141


@pytest.mark.parametrize("whom", ["group", "runner-only"])
def test_sigterm_stops_like_ctrl_c_with_status_143(tmp_path, whom):
    proc, out_dir = _start_slow_run(tmp_path, 2)
    if whom == "group":
        os.killpg(proc.pid, signal.SIGTERM)  # a CI timeout, `kill -- -PGID`
    else:
        os.kill(proc.pid, signal.SIGTERM)  # `kill PID`, systemd, a batch scheduler's first warning
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 143, out
    assert "terminated (SIGTERM)" in out and "Traceback" not in out, out
    assert not list((tmp_path / "build").rglob(".tmp-*")), "SIGTERM must clean up temporary files"
    done = sorted(out_dir.glob("t*.txt"))
    assert 2 <= len(done) < 12
    for f in done:
        assert f.read_text().endswith("END\n"), f"{f.name} is half-written"
    time.sleep(0.5)
    left = subprocess.run(["pgrep", "-f", f"{tmp_path}"], capture_output=True, text=True).stdout.split()
    assert not [pid for pid in left if int(pid) != os.getpid()], "worker processes outlived the run"


def test_moved_build_dir_stays_up_to_date(tmp_path):
    import shutil

    make_project(tmp_path)
    assert run(tmp_path) == 0
    n = len(runs(tmp_path))
    manifest = json.loads((tmp_path / "build/.facepipe/manifest/upper/t0.json").read_text())
    assert manifest["outputs"] == {"out": "upper/t0.txt"}
    shutil.copytree(tmp_path / "build", tmp_path / "copy")
    shutil.move(tmp_path / "build", tmp_path / "moved")
    for build in ("copy", "moved"):
        runner = Runner(load_pipeline(tmp_path / "pipeline.toml", build_dir=tmp_path / build))
        assert runner.run() == 0
        assert len(runs(tmp_path)) == n, f"a {build} build directory must stay current"
        assert "TEXT NUMBER 3!" in (tmp_path / build / "combine/all.txt").read_text()


def test_input_rewritten_with_same_size_and_mtime_is_noticed(tmp_path):
    make_project(tmp_path)
    assert run(tmp_path) == 0
    src = tmp_path / "inputs/t1.txt"
    st = src.stat()
    src.write_text("TEXT NUMBER 1"[::-1].lower()[: st.st_size].ljust(st.st_size, "x"))  # same length
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))  # what `cp -p` does
    assert src.stat().st_size == st.st_size and src.stat().st_mtime_ns == st.st_mtime_ns
    n = len(runs(tmp_path))
    assert run(tmp_path) == 0
    assert runs(tmp_path)[n:] == ["upper/t1", "combine/None"]


def test_file_inputs_under_build_are_in_the_build_directory(tmp_path):
    make_project(tmp_path, stages=("upper",))
    upper = tmp_path / "stages/upper.toml"
    upper.write_text(upper.read_text().replace('text = { dataset = "texts" }',
                                               'text = { dataset = "texts" }\nextra = { file = "build/extra.txt", optional = true }'))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "extra.txt").write_text("x")
    runner = Runner(load_pipeline(tmp_path / "pipeline.toml", build_dir=elsewhere))
    job = runner.plan_stage("upper")[0].job
    assert job.inputs["extra"] == elsewhere / "extra.txt"


def test_pool_workers_share_the_cores_among_their_pocl_threads(tmp_path, monkeypatch):
    from facepipe.workers import usable_cores

    monkeypatch.delenv("POCL_MAX_PTHREAD_COUNT", raising=False)
    monkeypatch.delenv("POCL_CPU_MAX_CU_NUM", raising=False)
    make_project(tmp_path, stages=("env",))
    stage_like_upper(tmp_path, "env", "pocl_env")
    assert run(tmp_path, jobs=2) == 0
    seen = {p.read_text() for p in (tmp_path / "build/env").glob("*.txt")}
    assert seen == {str(max(1, usable_cores() // 2))}


def test_one_worker_pool_serves_every_stage_of_a_run(tmp_path):
    import re

    make_project(tmp_path, stages=("upper", "again"))
    (tmp_path / "stages/again.toml").write_text(UPPER_TOML.replace('"upper"', '"again"').replace(
        'dataset = "texts"\n[inputs]\ntext = { dataset = "texts" }',
        'stage = "upper"\n[inputs]\ntext = { stage = "upper", output = "out" }').replace("build/upper/", "build/again/"))
    assert run(tmp_path, jobs=2) == 0
    assert (tmp_path / "build/again/t1.txt").read_text() == "TEXT NUMBER 1!!"

    def pids(stage):
        return {re.search(r"pid (\d+)", p.read_text()).group(1) for p in (tmp_path / f"build/logs/{stage}").glob("*.log")}

    # workers start on demand, so stage one may have used one of the two; stage two reuses them
    assert pids("again") & pids("upper") and len(pids("again") | pids("upper")) <= 2
    assert str(os.getpid()) not in pids("again")


def test_items_restricts_the_per_item_stages_and_force_reruns_just_them(tmp_path):
    make_project(tmp_path)
    run(tmp_path)
    n = len(runs(tmp_path))
    pipeline = load_pipeline(tmp_path / "pipeline.toml")
    out = io.StringIO()
    assert Runner(pipeline, out=out, only_items=["t1", "t3"]).run(force=True) == 0
    assert sorted(runs(tmp_path)[n:]) == ["upper/t1", "upper/t3"], "only the named items rerun; the reduce does not"
    assert 'combine: not run (--items' in out.getvalue()
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == n + 2, "the forced reruns left everything up to date"

    (tmp_path / "inputs/t0.txt").write_text("changed")
    (tmp_path / "inputs/t2.txt").write_text("changed too")
    assert Runner(load_pipeline(tmp_path / "pipeline.toml"), out=io.StringIO(), only_items=["t2"]).run() == 0
    assert runs(tmp_path)[n + 2:] == ["upper/t2"], "a stale item outside --items waits for a full run"
    with pytest.raises(FacepipeError, match=r"--items: .*t7"):
        Runner(load_pipeline(tmp_path / "pipeline.toml"), out=io.StringIO(), only_items=["t7"]).run()


def test_prune_removes_what_items_no_longer_in_the_dataset_left_and_nothing_else(tmp_path):
    make_project(tmp_path)
    (tmp_path / "inputs/t2.txt").write_text("please FAIL")
    assert run(tmp_path) == EXIT_FAILED_ITEMS
    build = tmp_path / "build"
    (tmp_path / "inputs/t2.txt").unlink()
    (tmp_path / "inputs/t3.txt").unlink()
    assert run(tmp_path) == 0
    before = sorted(p for p in build.rglob("*") if p.is_file())
    assert build / "upper/t3.txt" in before, "an output of a removed scan stays until pruned"

    runner = Runner(load_pipeline(tmp_path / "pipeline.toml"), out=io.StringIO())
    listed = {(stage, item): files for stage, item, files in runner.prune(dry_run=True)}
    assert sorted(before) == sorted(p for p in build.rglob("*") if p.is_file()), "--dry-run removes nothing"
    assert set(listed) == {("upper", "t2"), ("upper", "t3")}
    assert build / "upper/t3.txt" in listed[("upper", "t3")]
    assert build / ".facepipe/failed/upper/t2.json" in listed[("upper", "t2")]

    runner.prune()
    after = sorted(p for p in build.rglob("*") if p.is_file())
    removed = set(before) - set(after)
    assert removed == {f for files in listed.values() for f in files}
    assert not (build / "upper/t3.txt").exists() and not (build / ".facepipe/manifest/upper/t3.json").exists()
    assert not (build / "logs/upper/t3.log").exists()
    assert (build / "upper/t0.txt").is_file() and (build / "combine/all.txt").is_file()
    n = len(runs(tmp_path))
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == n, "pruning leaves the current items up to date"
    assert Runner(load_pipeline(tmp_path / "pipeline.toml"), out=io.StringIO()).prune() == []


def test_stage_of_several_item_stages_runs_in_a_chain_without_some_of_them(tmp_path):
    """A chain of one's own scans has no simulated-scan stage: a stage reading the items of
    either runs on those present, and an optional input from the absent one is None."""
    make_project(tmp_path, stages=("upper", "pick"))
    (tmp_path / "stages" / "pick.toml").write_text(PICK_TOML)
    spec = load_pipeline(tmp_path / "pipeline.toml").stages["pick"]
    assert spec.item_stages == ("upper",) and spec.absent == ("other",) and "other" not in spec.inputs
    assert run(tmp_path) == 0
    assert (tmp_path / "build/pick/t2.txt").read_text() == "TEXT NUMBER 2! other=None"
    n = len(runs(tmp_path))
    assert run(tmp_path) == 0 and len(runs(tmp_path)) == n
    make_project(tmp_path / "alone", stages=("pick",))
    (tmp_path / "alone" / "stages" / "pick.toml").write_text(PICK_TOML)
    with pytest.raises(ConfigError, match=r"pick.toml: \[items.stage\]: none of the stages upper, lower is in the pipeline chain"):
        load_pipeline(tmp_path / "alone" / "pipeline.toml")
