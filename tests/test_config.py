"""Configuration errors found at load time, each naming the file and the key (issue 7, defect 10)."""

from __future__ import annotations

import pytest

from facepipe.config import load_pipeline, parse_overrides
from facepipe.errors import ConfigError
from tests.test_runner import make_project


def load_with(tmp_path, old: str, new: str, file: str = "pipeline.toml"):
    make_project(tmp_path)
    target = tmp_path / file
    text = target.read_text()
    assert old in text
    target.write_text(text.replace(old, new, 1))
    return load_pipeline(tmp_path / "pipeline.toml")


@pytest.mark.parametrize("old, new, key, words", [
    ('name = "test"', 'name = "test"\nunitz = "mm"', "dataset.unitz", "unknown key"),
    ('name = "test"', 'name = "test"\nunits = "furlongs"', "dataset.units", "unknown units 'furlongs'"),
    ('glob = "inputs/*.txt"', 'glob = "inputs/*.txt"\nside = "{dir}/{stm}.pp"', "dataset.texts.side", "{stm}"),
    ('glob = "inputs/*.txt"', 'glob = "inputs/*.txt"\nside = "{dir}/{stem.pp"', "dataset.texts.side", "bad template"),
    ('glob = "inputs/*.txt"', 'glob = "inputs/*.txt"\nside = "{0}.pp"', "dataset.texts.side", "{0}"),
    ('glob = "inputs/*.txt"', 'glob = "inputs/*.txt"\nside = "{stem!r}.pp"', "dataset.texts.side", "no format spec"),
    ('[pipeline]', '[pipeline]\nexecutor = "threads"', "pipeline.executor", "unknown executor"),
    ('[pipeline]', '[pipeline]\nworker_retries = -1', "pipeline.worker_retries", "non-negative"),
    ('[pipeline]', '[pipeline]\nscheduler = "localhost"', "pipeline.scheduler", "tcp://"),
])
def test_pipeline_file_errors_at_load(tmp_path, old, new, key, words):
    with pytest.raises(ConfigError) as err:
        load_with(tmp_path, old, new)
    msg = str(err.value)
    assert "pipeline.toml" in msg and f"[{key}]" in msg and words in msg, msg


def test_item_meta_units_are_checked(tmp_path):
    make_project(tmp_path)
    (tmp_path / "pipeline.toml").write_text((tmp_path / "pipeline.toml").read_text().replace(
        'glob = "inputs/*.txt"', 'items = [{ id = "a", path = "inputs/t0.txt", meta = { units = "inch" } }]'))
    with pytest.raises(ConfigError, match=r"pipeline.toml: \[dataset.texts.items\[0\].meta.units\]: unknown units"):
        load_pipeline(tmp_path / "pipeline.toml")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_float_params_fail_at_load(tmp_path, value):
    with pytest.raises(ConfigError, match=r"pipeline.toml: \[params.upper.delay\]: expected a finite float"):
        load_with(tmp_path, "[pipeline]", f"[params.upper]\ndelay = {value}\n[pipeline]")
    make_project(tmp_path / "o")
    with pytest.raises(ConfigError, match=r"\[params.upper.delay\]: expected a finite float"):
        load_pipeline(tmp_path / "o/pipeline.toml", overrides=parse_overrides([f"upper.delay={value}"]))


def test_param_bounds(tmp_path):
    make_project(tmp_path)
    upper = tmp_path / "stages/upper.toml"
    upper.write_text(upper.read_text().replace("default = 0.0", "default = 0.0\nmin = 0"))
    assert load_pipeline(tmp_path / "pipeline.toml").params["upper"]["delay"] == 0.0
    with pytest.raises(ConfigError, match=r"\[params.upper.delay\]: must be >= 0, got -1.0"):
        load_pipeline(tmp_path / "pipeline.toml", overrides=parse_overrides(["upper.delay=-1"]))
    upper.write_text(upper.read_text().replace("min = 0", "min = 1"))
    with pytest.raises(ConfigError, match=r"upper.toml: \[params.delay.default\]: must be >= 1"):
        load_pipeline(tmp_path / "pipeline.toml")
    upper.write_text(upper.read_text().replace('default = "!"', 'default = "!"\nmax = 3'))
    with pytest.raises(ConfigError, match=r"\[params.suffix.max\]: only int and float"):
        load_pipeline(tmp_path / "pipeline.toml")


def test_project_pipeline_rejects_nan_image_scale():
    from facepipe import PROJECT_ROOT

    with pytest.raises(ConfigError, match=r"\[params.synth_scans.image_scale\]: expected a finite float"):
        load_pipeline(PROJECT_ROOT / "pipeline.toml", overrides=parse_overrides(["synth_scans.image_scale=nan"]))


def test_good_templates_still_load(tmp_path):
    p = load_with(tmp_path, 'glob = "inputs/*.txt"', 'glob = "inputs/*.txt"\nsame = "{dir}/{stem}.txt"')
    item = p.entries["texts"].items["t0"]
    assert item.files["same"] == item.files["path"]
