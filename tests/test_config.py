"""One definition per knob: CLI options, pipeline keys and --print-config agree."""

import math
import tomllib

import pytest
import typer
from conftest import ROOT, run_cli

from ctfix.config import from_table
from ctfix.errors import InputError
from ctfix.pipeline.stages import STAGES
from ctfix_cli.main import app

# Options of a command that are not a stage's knobs: where outputs go, how to report, and
# inputs a pipeline gives the stage itself (structures' --ct is the run's CT).
NOT_KNOBS = {"outdir", "output", "quiet", "as_json", "help", "ct"}


def _options(command: str) -> dict:
    click_command = typer.main.get_command(app).load(command)
    return {p.name: p for p in click_command.params if p.param_type_name == "option" and p.name not in NOT_KNOBS}


@pytest.fixture(scope="module")
def printed_config() -> tuple[dict, str]:
    text = run_cli(
        "run", ROOT / "pipelines" / "default.toml", ROOT / "data" / "phantom_head.nii.gz", "--print-config", check=True
    ).stdout
    return tomllib.loads(text), text


@pytest.mark.parametrize("stage", list(STAGES))
def test_print_config_lists_every_option_of_the_stage_command(stage, printed_config):
    printed, text = printed_config
    pipeline_file = tomllib.loads((ROOT / "pipelines" / "default.toml").read_text()).get(stage, {})
    options = _options(STAGES[stage].command)
    assert options, stage
    for name, param in options.items():
        assert f"--{name.replace('_', '-')}" in param.opts, (name, param.opts)  # same name, kebab-case
        if param.default is None:
            assert f"# {name} = (unset)" in text, name
            continue
        assert name in printed[stage], name
        # The same default, unless the pipeline file sets it.
        expected = pipeline_file.get(name, param.default)
        expected = list(expected) if isinstance(expected, tuple) else expected  # X Y Z options: a TOML array
        assert printed[stage][name] == expected, (name, printed[stage][name], expected)


def test_overrides_reach_the_printed_config():
    proc = run_cli(
        "run",
        ROOT / "pipelines" / "default.toml",
        ROOT / "data" / "phantom_head.nii.gz",
        "--print-config",
        "--set",
        "segment.max_error_mm=0.5",
        "--set",
        "evaluate.scenario=slide",
        check=True,
    )
    printed = tomllib.loads(proc.stdout)
    assert printed["segment"]["max_error_mm"] == 0.5 and printed["evaluate"]["scenario"] == "slide"
    assert printed["stages"] == ["segment", "build", "register", "evaluate"] and printed["name"] == "default"


@pytest.mark.parametrize(
    "stage, key, value, message",
    [
        ("segment", "max_error_mm", math.nan, "segment.max_error_mm must be a finite number"),
        ("segment", "max_error_mm", 0.0, "segment.max_error_mm = 0.0 is outside 0.0 (exclusive)"),
        ("segment", "preset", "marrow", "segment.preset must be one of bone, cortical"),
        ("build", "leaf_size", 1.5, "build.leaf_size must be int"),
        ("register", "scan_points", 10**9, "register.scan_points = 1000000000 is outside 3..1000000"),
        ("evaluate", "duration_s", math.inf, "evaluate.duration_s must be a finite number"),
    ],
)
def test_stage_configs_refuse_bad_values_by_key(stage, key, value, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        from_table(STAGES[stage].config, {key: value}, "p.toml", stage)
    assert str(err.value).startswith("p.toml: ")


def test_a_check_across_fields_names_the_table():
    with pytest.raises(InputError, match="evaluate.duration_s x rate_hz = 36,000,000 ticks, more than 10,000,000"):
        from_table(STAGES["evaluate"].config, {"duration_s": 3600.0, "rate_hz": 10_000.0}, "p.toml", "evaluate")


def test_cli_refuses_a_bad_value_in_one_line(tmp_path):
    for args, needle in (
        (["simulate", "x.stl", "-o", tmp_path / "s", "--rate", "0"], "--rate-hz = 0.0 is outside 1.0"),
        (["build", "x.stl", "-o", tmp_path / "t.npz", "--leaf-size", "0"], "--leaf-size = 0 is outside 1"),
        (["segment", "x.nii", "-o", tmp_path / "g", "--max-error-mm", "nan"], "--max-error-mm must be a finite"),
        (["phantom-scan", "x.stl", "-o", tmp_path / "p.ply", "--outliers", "2"], "--outliers = 2.0 is outside"),
    ):
        proc = run_cli(*args)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 2 and lines == [f"ctfix: error: {lines[0][len('ctfix: error: ') :]}"], proc.stderr
        assert needle in lines[0], lines[0]
    assert not any(tmp_path.iterdir())


def test_empty_stage_list_is_refused(tmp_path):
    path = tmp_path / "empty.toml"
    path.write_text("stages = []\n")
    proc = run_cli("run", path, ROOT / "data" / "phantom_head.nii.gz", "-o", tmp_path / "out")
    assert proc.returncode == 2 and "stages is empty" in proc.stderr and not (tmp_path / "out").exists()
