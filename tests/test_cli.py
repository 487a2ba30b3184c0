"""The command line: `facepipe info`, the no-OpenCL message, `status`, `--set` validation."""

from __future__ import annotations

import pyopencl as cl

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
