"""Configuration: every kind of error exits 78 naming the field; the reference is generated."""

from __future__ import annotations

import tomllib
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from companiond import cli
from companiond.config import EX_CONFIG, Config, ConfigError, load_config, parse_config, to_toml
from companiond.config_docs import render

ROOT = Path(__file__).resolve().parent.parent


def check(tmp_path: Path, text: str, capsys) -> tuple[int, str]:
    path = tmp_path / "c.toml"
    path.write_text(text)
    code = cli.main(["check-config", str(path)])
    return code, capsys.readouterr().err


def test_default_file_is_valid_and_runs_the_emulator():
    config = load_config(ROOT / "config.toml")
    assert config.fc.backend == "emulated"


def test_check_config_prints_the_effective_configuration(capsys):
    assert cli.main(["check-config", str(ROOT / "config.toml")]) == 0
    printed = capsys.readouterr().out
    assert parse_config(tomllib.loads(printed)) == load_config(ROOT / "config.toml")


@pytest.mark.parametrize("text, expected", [
    ("[fc]\nbaud = 12345\n", "fc.baud: "),
    ("[fc]\nimu_rate_hz = 'fast'\n", "fc.imu_rate_hz: "),
    ("[fc]\nimu_rate_hz = 5000\n", "fc.imu_rate_hz: Input should be less than or equal to 2000"),
    ("[fc.params]\nroll_kp = -1.0\n", "fc.params.roll_kp: Input should be greater than or equal to 0"),
    ("[fc]\nbaudrate = 921600\n", "fc.baudrate: unknown key"),
    ("[lidar]\nfps = 30\n", "lidar: unknown key"),
    ("[camera]\nfps = 30\n", "camera.fps: unknown key"),
    ("[daemon]\nlog_level = 'loud'\n", "daemon.log_level: "),
    ("[supervisor]\nbackoff_initial_s = 5.0\nbackoff_max_s = 1.0\n", "supervisor: backoff_max_s (1) is below"),
    ("[estimator.calibration]\naccel_scale = [1.0, 1.0]\n", "estimator.calibration.accel_scale.2: required"),
    ("[estimator.calibration]\naccel_scale = [1.0, 1.5, 1.0]\n", "estimator.calibration.accel_scale.1: "),
    ("[estimator.velocity]\nsonar_min_m = 3.0\n", "estimator.velocity: sonar_min_m (3) must be below"),
    ("[px4flow]\nmount_yaw_deg = 45\n", "px4flow.mount_yaw_deg: "),
    ("[camera]\nwidth = 640\n", "camera: 640x240 is not a 4:3 Xtion mode"),
    ("[occupancy]\nblock_px = 7\n", "(top level): occupancy.grid_width_px (160) and block_px (7) must divide"),
    ("[occupancy]\np_detect = 1.5\n", "occupancy.p_detect: "),
    ("[avoidance]\nsteps = 0\n", "avoidance.steps: "),
])

def test_invalid_values_exit_78_with_the_dotted_path(tmp_path, capsys, text, expected):
    code, err = check(tmp_path, text, capsys)
    assert code == EX_CONFIG
    assert expected in err


def test_every_problem_gets_its_own_line(tmp_path, capsys):
    code, err = check(tmp_path, "[fc]\nbaud = 1\nimu_rate_hz = 1\nextra = 2\n", capsys)
    assert code == EX_CONFIG
    lines = [line for line in err.splitlines() if line.startswith("companiond: config error:")]
    assert len(lines) == 3


def test_toml_syntax_error_exits_78_with_the_position(tmp_path, capsys):
    code, err = check(tmp_path, "[fc\nbaud = 9\n", capsys)
    assert code == EX_CONFIG and "TOML syntax error" in err and "line 1" in err


def test_missing_file_exits_78(tmp_path, capsys):
    assert cli.main(["check-config", str(tmp_path / "nope.toml")]) == EX_CONFIG
    assert "no such file" in capsys.readouterr().err


def test_run_with_a_bad_config_exits_78_before_touching_devices(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text("[fc]\nport = 3\n")
    assert cli.main(["run", "--config", str(path)]) == EX_CONFIG
    assert "fc.port: " in capsys.readouterr().err


def test_configuration_is_frozen():
    config = Config()
    with pytest.raises(Exception):
        config.fc.baud = 115200  # type: ignore[misc]


def test_load_never_falls_back_to_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[fc]\nbaud = 'x'\n")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    assert error.value.problems and error.value.source == str(path)


def _fields(model: type[BaseModel], prefix: str = ""):
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from _fields(annotation, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", info


def test_every_field_has_a_description_a_unit_and_bounds():
    for path, info in _fields(Config):
        assert info.description, path
        assert isinstance(info.json_schema_extra, dict) and info.json_schema_extra.get("unit"), path
        base = [a for a in typing.get_args(info.annotation) if a is not type(None)] or [info.annotation]
        metadata = info.metadata
        if typing.get_origin(info.annotation) is tuple:  # vectors: every element bounded
            element = typing.get_args(info.annotation)[0]
            base = [typing.get_args(element)[0]]
            metadata = [m for arg in typing.get_args(element)[1:] for m in arg.metadata]
        if base[0] in (int, float):
            kinds = {type(m).__name__ for m in metadata}
            assert kinds & {"Ge", "Gt"} and kinds & {"Le", "Lt"}, f"{path} needs lower and upper bounds"


def test_generated_reference_is_up_to_date():
    assert (ROOT / "docs" / "config.md").read_text() == render(), \
        "docs/config.md is stale: run `python -m companiond.config_docs > docs/config.md`"


def test_reference_names_every_field():
    text = render()
    for path, _ in _fields(Config):
        section, _, key = path.rpartition(".")
        assert f"`[{section}]`" in text and f"`{key}`" in text, path


def test_to_toml_round_trips_the_defaults():
    assert parse_config(tomllib.loads(to_toml(Config()))) == Config()


def test_estimator_section_maps_onto_the_filter_settings():
    from filters.estimator import EstimatorSettings
    assert Config().estimator.to_settings(500) == EstimatorSettings()


def test_obstacle_sections_map_onto_the_kernel_settings():
    from occupancy.avoidance import AvoidanceSettings
    from occupancy.geometry import DepthCamera, Region
    from occupancy.map import BofSettings
    config = Config()
    assert config.camera.to_camera() == DepthCamera()
    assert config.occupancy.to_region() == Region() and config.occupancy.to_settings() == BofSettings()
    assert config.avoidance.to_settings() == AvoidanceSettings()


def test_camera_mounting_angles_rotate_the_optical_axis():
    import numpy as np
    tilted = parse_config({"camera": {"mount_pitch_deg": -20.0}}).camera.to_camera()
    optical_axis_q = np.asarray(tilted.R_q_c) @ [0.0, 0.0, 1.0]
    assert optical_axis_q[2] > 0.3  # looking down: the axis has a positive (down) z in Q
