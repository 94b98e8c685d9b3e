"""Configuration: every kind of error exits 78 naming the field; the reference is generated."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import tomllib
import types
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from companiond import cli
from companiond.config import EX_CONFIG, Config
from companiond.config_docs import render
from companiond.config_files import ConfigError, check_runtime_dir, load_config, parse_config, to_toml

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


@pytest.mark.parametrize("flight_log, warned", [
    ("map_depth = false\ndepth_every = 30", True),
    ("map_depth = false\ndepth_every = 1", False),
    ("map_depth = true\ndepth_every = 0", False),
    ("enabled = false\nmap_depth = false", False),
])
def test_check_config_warns_of_a_flight_log_that_cannot_replay_the_map(tmp_path, capsys, flight_log, warned):
    code, err = check(tmp_path, f"[flight_log]\n{flight_log}\n", capsys)
    assert code == 0 and ("cannot replay the map" in err) == warned, err


@pytest.mark.parametrize("text, expected", [
    ("[fc]\nbaud = 12345\n", "fc.baud: "),
    ("[fc]\nimu_rate_hz = 'fast'\n", "fc.imu_rate_hz: "),
    ("[fc]\nimu_rate_hz = 5000\n", "fc.imu_rate_hz: Input should be less than or equal to 2000"),
    ("[fc.params]\nroll_kp = -1.0\n", "fc.params.roll_kp: Input should be greater than or equal to 0"),
    ("[fc]\nbaudrate = 921600\n", "fc.baudrate: unknown key"),
    ("[lidar]\nfps = 30\n", "lidar: unknown key"),
    ("[camera]\nframe_rate = 30\n", "camera.frame_rate: unknown key"),
    ("[camera]\nfps = 25\n", "camera.fps: Input should be 30 or 60"),
    ("[camera]\nfps = 60\nwidth = 640\nheight = 480\n", "fps = 60 needs width = 320"),
    ("[camera]\nbackend = \"kinect\"\n", "camera.backend"),
    ("[flight_log]\ndepth_every = -1\n", "flight_log.depth_every"),
    ("[flight_log]\ndirectory = \"logs\"\n", "relative path"),
    ("[flight_log]\nmax_total_mib = 10\nmax_file_mib = 20\n", "below max_file_mib"),
    ("[perception]\ncommand_velocity_mps = [0.0, 3.0, 0.0]\n", "perception.command_velocity_mps"),
    ("[daemon]\nlog_level = 'loud'\n", "daemon.log_level: "),
    ("[supervisor]\nbackoff_initial_s = 5.0\nbackoff_max_s = 1.0\n", "supervisor: backoff_max_s (1) is below"),
    ("[estimator.calibration]\naccel_scale = [1.0, 1.0]\n", "estimator.calibration.accel_scale.2: required"),
    ("[estimator.calibration]\naccel_scale = [1.0, 1.5, 1.0]\n", "estimator.calibration.accel_scale.1: "),
    ("[estimator.velocity]\nsonar_min_m = 3.0\n", "estimator.velocity: sonar_min_m (3) must be below"),
    ("[estimator.attitude]\ncomplementary_gain = 0.0015\n",
     "estimator.attitude: complementary_gain is no longer a setting: a per-sample gain; set time_constant_s"),
    ("[estimator.attitude]\nacceleration_compensation_tau_s = 0.1\n",
     "estimator.attitude: acceleration_compensation_tau_s is no longer a setting: removed"),
    ("[estimator.velocity]\nsonar_rate_max_gap_s = 0.25\n",
     "estimator.velocity: sonar_rate_max_gap_s is no longer a setting: removed"),
    ("[estimator.attitude]\naccel_trusted_within_g = 0.3\naccel_ignored_beyond_g = 0.2\n",
     "estimator.attitude: accel_ignored_beyond_g (0.2) must exceed accel_trusted_within_g (0.3)"),
    ("[estimator.health]\ndivergence_nis = 25.0\n",
     "estimator: health.divergence_nis (25) must be below twice velocity.flow_gate_chi2 (23.66)"),
    ("[daemon]\nstate_dir = \"var/lib\"\n", "daemon.state_dir: 'var/lib' is a relative path"),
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
    with pytest.raises(ValidationError, match="frozen"):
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


# --------------------------------------------------------------------------- TOML types, taken at their word


def _nested(path: str, value: object) -> dict[str, object]:
    """{"a": {"b": value}} for "a.b": a parsed TOML document setting one key."""
    data: dict[str, object] = {}
    node = data
    *sections, key = path.split(".")
    for section in sections:
        child: dict[str, object] = {}
        node[section] = child
        node = child
    node[key] = value
    return data


def _mistyped(annotation: object, default: object) -> list[object]:
    """Values TOML can express that must be refused for a field of this type, whatever the bounds."""
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        choice = typing.get_args(annotation)[0]
        return [str(choice), float(choice), True] if isinstance(choice, int) else [1, True]
    if origin is tuple:
        return [["1.0", 1.0, 1.0], [True, 1.0, 1.0], 1.0, "1.0, 1.0, 1.0"]
    if origin in (typing.Union, types.UnionType):  # the optional floats
        return ["1.0", True, [1.0]]
    if annotation is bool:
        return [1, 0, "yes", "true"]
    if annotation is int:
        assert isinstance(default, int)
        return [str(default), float(default), True]  # float -> int refused: see companiond/config.py
    if annotation is float:
        return [str(default), True, "nan", float("nan"), float("inf")]
    if annotation is str:
        return [1, 1.0, True, ["a"]]
    raise AssertionError(f"no mistyped values for {annotation!r}: add the new kind here")


def test_every_field_refuses_values_of_the_wrong_toml_type():
    """str -> number, int -> bool, float -> int, str -> choice, non-finite floats: none is coerced."""
    checked = 0
    for path, info in _fields(Config):
        for value in _mistyped(info.annotation, info.get_default(call_default_factory=True)):
            with pytest.raises(ConfigError) as error:
                parse_config(_nested(path, value))
            assert any(p.startswith(f"{path}") for p in error.value.problems), (path, value, error.value.problems)
            checked += 1
    assert checked > 300


@pytest.mark.parametrize("text, expected", [
    ("[fc]\nimu_rate_hz = \"500\"\n", "fc.imu_rate_hz: Input should be a valid integer (got '500')"),
    ("[fc]\nimu_rate_hz = 500.0\n", "fc.imu_rate_hz: Input should be a valid integer (got 500.0)"),
    ("[fc]\nrequest_retries = true\n", "fc.request_retries: Input should be a valid integer (got True)"),
    ("[fc]\nrequest_timeout_s = \"0.1\"\n", "fc.request_timeout_s: Input should be a valid number (got '0.1')"),
    ("[fc]\nrequest_timeout_s = nan\n", "fc.request_timeout_s: Input should be a finite number (got nan)"),
    ("[fc]\nrequest_timeout_s = inf\n", "fc.request_timeout_s: Input should be a finite number (got inf)"),
    ("[px4flow]\nsensor_compensates = \"yes\"\n",
     "px4flow.sensor_compensates: Input should be a valid boolean (got 'yes')"),
    ("[px4flow]\nsensor_compensates = 1\n", "px4flow.sensor_compensates: Input should be a valid boolean (got 1)"),
    ("[fc]\nbaud = \"921600\"\n", "fc.baud: Input should be 115200, 230400, 460800, 921600, 1000000, 1500000 or "
                                 "2000000 (got '921600')"),
    ("[fc]\nbaud = 921600.0\n", "fc.baud: Input should be 115200, 230400, 460800, 921600, 1000000, 1500000 or "
                               "2000000 (got 921600.0)"),
    ("[px4flow]\nmount_yaw_deg = false\n", "px4flow.mount_yaw_deg: Input should be 0, 90, 180 or 270 (got False)"),
    ("[camera]\nwidth = \"320\"\n", "camera.width: Input should be 320 or 640 (got '320')"),
    ("[daemon]\nlog_level = 1\n", "daemon.log_level: Input should be 'debug', 'info', 'warning' or 'error' (got 1)"),
    ("[fc.params]\nroll_kp = \"6.0\"\n", "fc.params.roll_kp: Input should be a valid number (got '6.0')"),
    ("[estimator.calibration]\naccel_scale = [\"1.0\", 1.0, 1.0]\n",
     "estimator.calibration.accel_scale.0: Input should be a valid number (got '1.0')"),
    ("[estimator.calibration]\naccel_scale = 1.0\n",
     "estimator.calibration.accel_scale: Input should be a valid tuple (got 1.0)"),
    ("[estimator.calibration]\naccel_scale = [1.0, 1.0, 1.0, 1.0]\n",
     "estimator.calibration.accel_scale: Tuple should have at most 3 items after validation, not 4 "
     "(got [1.0, 1.0, 1.0, 1.0])"),  # the file's array, shown as an array
    ("fc = 3\n", "fc: Input should be a valid dictionary or instance of FcConfig (got 3)"),
    ("[estimator]\ncalibration = \"x\"\n",
     "estimator.calibration: Input should be a valid dictionary or instance of CalibrationConfig (got 'x')"),
])
def test_wrong_types_exit_78_with_the_usual_line(tmp_path, capsys, text, expected):
    code, err = check(tmp_path, text, capsys)
    assert code == EX_CONFIG
    assert f"companiond: config error: {expected}\n" in err


def test_a_mistyped_choice_reads_like_an_unknown_one(tmp_path, capsys):
    _, wrong_value = check(tmp_path, "[fc]\nbaud = 12345\n", capsys)
    _, wrong_type = check(tmp_path, "[fc]\nbaud = \"921600\"\n", capsys)
    assert wrong_value.partition(" (got")[0] == wrong_type.partition(" (got")[0]


def test_normal_toml_is_accepted_and_arrives_with_the_field_types():
    """An integer for a float field is how TOML is written; arrays become the vector tuples."""
    config = parse_config(tomllib.loads(
        "[fc]\nrequest_timeout_s = 1\nbaud = 115200\n[fc.params]\nroll_kp = 6\n"
        "[px4flow]\nsensor_compensates = true\nmount_yaw_deg = 90\n"
        "[estimator.calibration]\naccel_scale = [1, 1, 1]\naccel_offset_g = [0.01, 0, -0.01]\n"))
    assert config.fc.request_timeout_s == 1.0 and type(config.fc.request_timeout_s) is float
    assert type(config.fc.params.roll_kp) is float
    assert config.fc.baud == 115200 and config.px4flow.mount_yaw_deg == 90 and config.px4flow.sensor_compensates
    scale = config.estimator.calibration.accel_scale
    assert scale == (1.0, 1.0, 1.0) and type(scale) is tuple and all(type(v) is float for v in scale)
    assert config.estimator.calibration.accel_offset_g == (0.01, 0.0, -0.01)


def test_to_toml_output_is_accepted_under_the_strict_rules():
    config = load_config(ROOT / "config.toml")
    assert parse_config(tomllib.loads(to_toml(config))) == config


# --------------------------------------------------------------------------- files that are not configurations


def _one_problem(tmp_path: Path, capsys, path: Path) -> str:
    code = cli.main(["check-config", str(path)])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert code == EX_CONFIG and len(lines) == 1 and lines[0].startswith("companiond: config error: "), err
    assert len(lines[0]) < 300
    return lines[0]


def test_deeply_nested_arrays_are_a_config_error_not_a_traceback(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 30000 + "]" * 30000 + "\n")  # within MAX_CONFIG_BYTES: reaches the parser
    assert "TOML nested too deeply" in _one_problem(tmp_path, capsys, path)
    path.write_text("x = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n")  # inline tables recurse as well
    assert "TOML nested too deeply" in _one_problem(tmp_path, capsys, path)


@pytest.mark.parametrize("depth", [30000, 100000])
def test_deeply_nested_arrays_exit_78_from_the_command_line(tmp_path, depth):
    """The reported symptom: a RecursionError traceback and exit 1. 100000 deep (200 KB) is over the size cap."""
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * depth + "]" * depth + "\n")
    result = subprocess.run([sys.executable, "-m", "companiond", "check-config", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == EX_CONFIG and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("companiond: config error: ")
    assert ("nested too deeply" if depth == 30000 else "larger than 64 KiB") in result.stderr


def test_a_nested_value_within_the_parser_limit_gives_a_short_line(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text("[estimator.calibration]\naccel_scale = " + "[" * 200 + "]" * 200 + "\n")
    code = cli.main(["check-config", str(path)])
    err = capsys.readouterr().err
    assert code == EX_CONFIG and "estimator.calibration.accel_scale.0: Input should be a valid number" in err
    assert max(len(line) for line in err.splitlines()) < 200


def test_a_long_value_is_shortened_in_the_error_line(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text(f'[fc]\nimu_rate_hz = "{"5" * 30000}"\n')
    assert "fc.imu_rate_hz: Input should be a valid integer (got '555" in _one_problem(tmp_path, capsys, path)


def test_a_10_mb_file_is_refused_at_once(tmp_path, capsys):
    path = tmp_path / "big.toml"
    path.write_text((ROOT / "config.toml").read_text() + ("# padding " + "x" * 90 + "\n") * 100_000)
    assert path.stat().st_size > 10_000_000
    assert "larger than 64 KiB" in _one_problem(tmp_path, capsys, path)


def test_an_endless_device_is_refused_at_once(tmp_path, capsys):
    if not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero")
    assert "larger than 64 KiB" in _one_problem(tmp_path, capsys, Path("/dev/zero"))


def test_binary_garbage_is_refused(tmp_path, capsys):
    path = tmp_path / "garbage.toml"
    path.write_bytes(bytes(random.Random(7).randrange(256) for _ in range(4096)))
    assert "not UTF-8 text" in _one_problem(tmp_path, capsys, path)
    path.write_bytes(b"\x00\x01\x02 binary but valid UTF-8\x7f\n")
    assert "TOML syntax error" in _one_problem(tmp_path, capsys, path)


def test_invalid_utf8_names_the_byte_and_the_line(tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[fc]\nport = \"/dev/ttyUSB0\"\n# caf\u00e9\n".encode("latin-1"))
    line = _one_problem(tmp_path, capsys, path)
    assert "not UTF-8 text (byte 0xe9 on line 3)" in line


def test_a_directory_is_not_a_configuration(tmp_path, capsys):
    assert f"{tmp_path}: is a directory" in _one_problem(tmp_path, capsys, tmp_path)


def test_an_unreadable_file_is_a_config_error(tmp_path, capsys):
    path = tmp_path / "secret.toml"
    path.write_text("[fc]\n")
    path.chmod(0)
    if os.access(path, os.R_OK):  # root with CAP_DAC_OVERRIDE; the test below covers it
        pytest.skip("this process reads files without read permission (root)")
    try:
        assert "cannot read: permission denied" in _one_problem(tmp_path, capsys, path)
    finally:
        path.chmod(0o600)


def test_an_unreadable_file_is_a_config_error_even_for_root(tmp_path, capsys, monkeypatch):
    """The same path through load_config, with the refusal the kernel gives an unprivileged user."""
    path = tmp_path / "secret.toml"
    path.write_text("[fc]\n")
    real_open = Path.open

    def refuse(self: Path, *args: object, **kwargs: object) -> object:
        if self == path:
            raise PermissionError(13, "Permission denied", str(self))
        return real_open(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "open", refuse)
    assert "cannot read: permission denied" in _one_problem(tmp_path, capsys, path)


# --------------------------------------------------------------------------- daemon.runtime_dir


@pytest.mark.parametrize("value, expected", [
    ("run/companiond", "is a relative path"),
    ("", "is empty"),
    ("/proc/companiond", "is under /proc"),
    ("/sys/fs/companiond", "is under /sys"),
    ("/dev/shm/companiond", "is under /dev"),
    ("/tmp/../proc/x", "is under /proc"),
    ("//sys", "is under /sys"),
    ("/tmp/a\u0000b", "contains a NUL character"),
])
def test_runtime_dir_that_no_machine_could_use_is_refused_by_the_model(value, expected):
    with pytest.raises(ConfigError) as error:
        parse_config({"daemon": {"runtime_dir": value}})
    assert len(error.value.problems) == 1
    assert error.value.problems[0].startswith("daemon.runtime_dir: ") and expected in error.value.problems[0]


def _runtime(path: Path | str) -> Config:
    return parse_config({"daemon": {"runtime_dir": str(path)}})


def test_runtime_dir_usable_when_it_is_a_writable_directory_or_can_be_created(tmp_path):
    assert check_runtime_dir(_runtime(tmp_path)) == []
    assert check_runtime_dir(_runtime(tmp_path / "a" / "b" / "c")) == []
    assert check_runtime_dir(Config()) == []  # /tmp/companiond, the shipped value


def test_runtime_dir_that_is_a_file_is_refused(tmp_path):
    target = tmp_path / "companiond"
    target.write_text("")
    problems = check_runtime_dir(_runtime(target))
    assert problems == [f"daemon.runtime_dir: {target} exists and is a regular file, not a directory"]
    if Path("/dev/null").exists():  # the static check keeps /dev out; a link into it is looked through
        (tmp_path / "null").symlink_to("/dev/null")
        problems = check_runtime_dir(_runtime(tmp_path / "null"))
        assert any("leads through a symbolic link to /dev/null, which is under /dev" in p for p in problems)
        assert any("is a character device, not a directory" in p for p in problems)


def test_runtime_dir_whose_parent_is_a_file_is_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    problems = check_runtime_dir(_runtime(blocker / "run" / "companiond"))
    assert problems == [f"daemon.runtime_dir: {blocker / 'run' / 'companiond'} cannot be created: "
                        f"{blocker} is a regular file, not a directory"]


def test_runtime_dir_behind_a_dangling_link_is_refused(tmp_path):
    (tmp_path / "gone").symlink_to(tmp_path / "nowhere")
    problems = check_runtime_dir(_runtime(tmp_path / "gone" / "run"))
    assert len(problems) == 1 and "symbolic link to a missing target" in problems[0]


def test_runtime_dir_leading_into_proc_through_a_link_is_refused(tmp_path):
    (tmp_path / "proc").symlink_to("/proc")
    problems = check_runtime_dir(_runtime(tmp_path / "proc" / "companiond"))
    assert problems and "leads through a symbolic link to /proc/companiond, which is under /proc" in problems[0]


def test_runtime_dir_in_a_read_only_directory_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.access(locked, os.W_OK):  # root with CAP_DAC_OVERRIDE; the test below covers it
        locked.chmod(0o755)
        pytest.skip("this process writes into read-only directories (root)")
    try:
        assert "cannot be created: " in check_runtime_dir(_runtime(locked / "run"))[0]
        assert "is not writable" in check_runtime_dir(_runtime(locked))[0]
    finally:
        locked.chmod(0o755)


def test_runtime_dir_not_writable_is_refused_even_for_root(tmp_path, monkeypatch):
    """os.access answers as for the kernel's refusal of an unprivileged user (or a read-only mount)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == locked else real_access(p, mode))
    assert check_runtime_dir(_runtime(locked)) == [
        f"daemon.runtime_dir: {locked} is not writable (running as uid {os.getuid()})"]
    assert check_runtime_dir(_runtime(locked / "run")) == [
        f"daemon.runtime_dir: {locked / 'run'} cannot be created: {locked} is not writable "
        f"(running as uid {os.getuid()})"]


def test_check_config_exits_78_on_an_unusable_runtime_dir(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, err = check(tmp_path, f'[daemon]\nruntime_dir = "{blocker}"\n', capsys)
    assert code == EX_CONFIG
    assert err == f"companiond: config error: daemon.runtime_dir: {blocker} exists and is a regular file, not a " \
                  "directory\n"
    code, err = check(tmp_path, '[daemon]\nruntime_dir = "/sys/companiond"\n', capsys)
    assert code == EX_CONFIG and "companiond: config error: daemon.runtime_dir: /sys/companiond is under /sys" in err


# --------------------------------------------------------------------------- command-line help


def test_check_config_help_describes_the_path(capsys):
    with pytest.raises(SystemExit):
        cli.main(["check-config", "--help"])
    assert "TOML configuration file to check" in capsys.readouterr().out


def test_bench_help_lists_the_groups_and_refuses_others(capsys):
    from companiond.bench import GROUPS
    with pytest.raises(SystemExit):
        cli.main(["bench", "--help"])
    out = capsys.readouterr().out
    assert f"groups: {', '.join(GROUPS)}" in " ".join(out.split())
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "--only", "lidar"])
    assert exit_.value.code == 2 and "invalid choice: 'lidar'" in capsys.readouterr().err


def test_the_one_factory_carries_the_avoidance_settings_the_map_shares_with_it():
    from companiond.perception import build_avoidance

    config = Config.model_validate({"avoidance": {"body_radius_m": 0.3, "body_half_height_m": 0.2,
                                                  "known_min": 0.4, "p_min": 0.35, "hard_margin_m": 0.05}})
    avoidance = build_avoidance(config)
    shared = avoidance.map.settings
    assert (shared.body_radius_m, shared.body_half_height_m) == (0.3, 0.2)
    assert (shared.known_erosion_min_known, shared.known_erosion_p_occupied) == (0.4, 0.35)
    assert avoidance.settings.hard_margin_m == 0.05 and avoidance.settings.known_min == 0.4


def test_viewpoints_are_on_unless_the_config_turns_them_off():
    from companiond.perception import build_avoidance

    assert build_avoidance(Config()).settings.viewpoints
    assert not build_avoidance(Config.model_validate({"avoidance": {"viewpoints": False}})).settings.viewpoints
    with pytest.raises(ValueError, match="viewpoints"):
        Config.model_validate({"avoidance": {"viewpoints": "sometimes"}})


def test_check_config_warns_of_a_flight_log_directory_it_cannot_create(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    config = tmp_path / "c.toml"
    config.write_text(f'[daemon]\nruntime_dir = "{tmp_path / "run"}"\n[flight_log]\ndirectory = "{blocker / "logs"}"\n')
    done = subprocess.run([sys.executable, "-m", "companiond", "check-config", str(config)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0  # a warning: the daemon flies on without a log
    assert "config warning: flight_log.directory:" in done.stderr and "not a directory" in done.stderr
