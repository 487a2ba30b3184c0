"""The command line: `facepipe info`, the no-OpenCL message, `status`, `--set` validation."""

from __future__ import annotations

import pyopencl as cl
import pytest

from facepipe import cli
from facepipe.device import ENV_VAR


def test_info_lists_the_device_in_use(capsys):
    assert cli.main(["info"]) == 0
    out = capsys.readouterr().out
    assert "the pipeline uses device 0:0" in out
    assert ENV_VAR in out


def test_no_opencl_platform_gives_install_hint(monkeypatch, capsys):
    def no_platforms():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(cl, "get_platforms", no_platforms)
    assert cli.main(["info"]) == 2
    err = capsys.readouterr().err
    assert "no OpenCL platform found" in err and "pocl" in err.lower()


def test_unknown_device_names_the_devices(monkeypatch, capsys):
    monkeypatch.setenv(ENV_VAR, "no-such-gpu")
    assert cli.main(["info"]) == 2
    err = capsys.readouterr().err
    assert "'no-such-gpu' matches no OpenCL device" in err and "0:0" in err


def test_bad_override_is_a_clear_error(tmp_path, capsys):
    from tests.test_runner import make_project

    pipeline = make_project(tmp_path)
    assert cli.main(["--pipeline", str(pipeline), "--set", "upper.delay=fast", "status"]) == 2
    err = capsys.readouterr().err
    assert "params.upper.delay" in err and "expected float" in err
    assert cli.main(["--pipeline", str(pipeline), "--set", "upper.nope=1", "status"]) == 2
    assert "stage upper has no such parameter" in capsys.readouterr().err


def test_per_file_command_writes_side_files_by_the_output_stem(tmp_path, capsys):
    from facepipe import DATA_DIR
    from facepipe.io import read_json, read_landmarks, read_mesh

    out = tmp_path / "demo.ply"
    src = DATA_DIR / "scans/meshmonk-demoface"
    code = cli.main(["import-scan", str(src / "DemoFace_10K.obj"), "--landmarks", str(src / "DemoFaceLandmarks.csv"),
                     "--names", "39", "42", "30", "48", "54", "--out", str(out)])
    assert code == 0
    assert len(read_mesh(out).vertices) == 10000
    assert set(read_landmarks(tmp_path / "demo.pp")) == {"39", "42", "30", "48", "54"}
    record = read_json(tmp_path / "demo.json")
    assert record["scale_to_mm"] == 1.0 and record["triangles"] == 18324


def test_per_file_command_refuses_a_scan_in_the_wrong_units(tmp_path, capsys):
    from facepipe import DATA_DIR
    from facepipe.io import read_landmarks, write_landmarks

    src = DATA_DIR / "scans/meshmonk-demoface"
    lm = read_landmarks(src / "DemoFaceLandmarks.csv", names=["39", "42", "30", "48", "54"])
    write_landmarks(tmp_path / "tiny.pp", {k: v * 0.03 for k, v in lm.items()})  # neither mm, cm nor m
    code = cli.main(["import-scan", str(src / "DemoFace_10K.obj"), "--landmarks", str(tmp_path / "tiny.pp"),
                     "--out", str(tmp_path / "x.ply")])
    assert code == 2
    err = capsys.readouterr().err
    assert "tiny.pp" in err or "DemoFace_10K.obj" in err
    assert not (tmp_path / "x.ply").exists()


def test_per_file_command_refuses_to_overwrite_its_input(tmp_path, capsys):
    import shutil

    from facepipe import DATA_DIR
    from facepipe.io import read_landmarks, read_mesh, write_landmarks, write_mesh

    src = DATA_DIR / "scans/meshmonk-demoface"
    write_mesh(tmp_path / "a.ply", read_mesh(src / "DemoFace_10K.obj"))
    write_landmarks(tmp_path / "a.pp", read_landmarks(src / "DemoFaceLandmarks.csv", names=["39", "42", "30", "48", "54"]))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for out in ("a.ply", "./a.ply"):  # the scan itself; a.pp beside the output would be the landmark input too
        code = cli.main(["import-scan", str(tmp_path / "a.ply"), "--landmarks", str(tmp_path / "a.pp"),
                         "--out", str(tmp_path / out)])
        assert code == 2
        err = capsys.readouterr().err
        assert "would overwrite the input" in err and "a.ply" in err, err
    shutil.copy(tmp_path / "a.ply", tmp_path / "b.ply")
    code = cli.main(["import-scan", str(tmp_path / "b.ply"), "--landmarks", str(tmp_path / "a.pp"),
                     "--out", str(tmp_path / "a.ply")])  # the output's side file X.pp is the landmark input
    assert code == 2 and "a.pp" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.name != "b.ply"} == before


def test_out_that_is_a_directory_is_a_clear_error(tmp_path, capsys):
    from facepipe import DATA_DIR

    src = DATA_DIR / "scans/meshmonk-demoface"
    (tmp_path / "out.ply").mkdir()
    code = cli.main(["import-scan", str(src / "DemoFace_10K.obj"), "--landmarks", str(src / "DemoFaceLandmarks.csv"),
                     "--names", "39", "42", "30", "48", "54", "--out", str(tmp_path / "out.ply")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{tmp_path / 'out.ply'}: is a directory" in err, err
    (tmp_path / "file").write_text("x")
    assert cli.main(["bench", "--out", str(tmp_path / "file"), "--only", "io"]) == 2
    assert f"{tmp_path / 'file'}: is not a directory" in capsys.readouterr().err


def test_bench_writes_under_the_pipeline_build_dir_from_any_directory(tmp_path, monkeypatch):
    import facepipe.bench
    from facepipe import PROJECT_ROOT

    seen, measured = [], []  # where the results go, and which build the modules measure

    def run_all(out, quick, only):
        seen.append(out)
        measured.append(facepipe.bench.build_dir())

    monkeypatch.delenv(facepipe.bench.BUILD_ENV, raising=False)
    monkeypatch.setattr(facepipe.bench, "run_all", run_all)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["bench", "--quick"]) == 0
    assert cli.main(["--build-dir", str(tmp_path / "b"), "bench", "--quick"]) == 0
    assert seen == [PROJECT_ROOT / "build/bench", tmp_path / "b/bench"]
    assert measured == [PROJECT_ROOT / "build", tmp_path / "b"]
    assert not (tmp_path / "build").exists()


def test_a_failing_benchmark_module_costs_only_its_own_records(tmp_path, monkeypatch, capsys):
    import json
    import sys
    import types

    import facepipe.bench
    from facepipe.errors import FacepipeError

    def broken(quick):
        raise RuntimeError("Factor is exactly singular")

    rec = {"name": "good_ms", "value": 1.0, "unit": "ms", "better": "lower", "context": {}}
    monkeypatch.setitem(sys.modules, "facepipe.bench.fake_bad", types.SimpleNamespace(benchmarks=broken))
    monkeypatch.setitem(sys.modules, "facepipe.bench.fake_good",
                        types.SimpleNamespace(benchmarks=lambda quick: [dict(rec)]))
    with pytest.raises(FacepipeError, match="fake_bad.*exactly singular"):
        facepipe.bench.run_all(tmp_path, only=["fake_bad", "fake_good"])
    assert [r["name"] for r in json.loads((tmp_path / "results.json").read_text())] == ["good_ms"]
    assert "module fake_bad failed" in (tmp_path / "results.md").read_text()
    assert "Traceback" in capsys.readouterr().err


def test_a_generator_benchmark_module_keeps_the_records_it_yielded_before_failing(tmp_path, monkeypatch):
    import json
    import sys
    import types

    import facepipe.bench
    from facepipe.errors import FacepipeError

    def half_done(quick):
        yield {"name": "first_mm", "value": 2.0, "unit": "mm", "better": "lower", "context": {}}
        raise RuntimeError("out of memory in the second row")

    monkeypatch.setitem(sys.modules, "facepipe.bench.fake_half", types.SimpleNamespace(benchmarks=half_done))
    with pytest.raises(FacepipeError, match=r"fake_half.*second row \(1 of its records kept\)"):
        facepipe.bench.run_all(tmp_path, only=["fake_half"])
    kept = json.loads((tmp_path / "results.json").read_text())
    assert [(r["name"], r["context"]["module"]) for r in kept] == [("first_mm", "fake_half")]


def test_fit_before_the_model_is_built_says_what_to_run(tmp_path, capsys):
    from facepipe import PROJECT_ROOT

    photo = PROJECT_ROOT / "data/photos/einstein.jpg"
    code = cli.main(["--build-dir", str(tmp_path / "build"), "fit", str(photo), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "model.npz: the pipeline's model is not built yet; run `make model`" in err, err
    assert not (tmp_path / "out").exists()
