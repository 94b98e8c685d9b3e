"""`companiond replay-ulog`: two real PX4 logs, synthetic logs written here, and every bad file.

pyulog has no writer, so `write_ulog` below writes the little of the format these tests need: the file
header, one format ('F') and one subscription ('A') message per topic, then the data ('D') messages in
time order. The real logs are parsed once per module (`parsed`); the command's runs reuse them.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
import struct
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companiond import cli, ulog_command
from companiond.replay_ulog import ReplayInput, accel_tilt, euler_from_quaternion, integrate_gyro, wrap_pi
from companiond.ulog_plot import HEIGHT_PX, WIDTH_PX
from companiond.ulog_read import flow_rates_q, incomplete_message_at, read_ulog
from filters.frames import R_h_from_q

pytest.importorskip("pyulog")

LOGS = Path("/work/shared/data/ulog")
SAMPLE, ECL = LOGS / "sample.ulg", LOGS / "ecl_log008.ulg"
G = 9.80665


@dataclass(frozen=True)
class Outcome:
    code: int
    stdout: str
    stderr: str


def run_command(*args: str) -> Outcome:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["replay-ulog", *args])
    return Outcome(code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def parsed() -> Iterator[dict[str, ReplayInput]]:
    """Each real log parsed once; the command's read_ulog answers from here for these two paths."""
    logs = {str(path): read_ulog(str(path)) for path in (SAMPLE, ECL)}

    def cached(path: str) -> ReplayInput:
        return logs[path] if path in logs else read_ulog(path)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ulog_command, "read_ulog", cached)
        yield logs


@pytest.fixture(scope="module")
def real_runs(parsed: dict[str, ReplayInput], tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """Per log: the table run (plot at its default path, in a temporary directory) and the --json run."""
    runs: dict[str, dict] = {}
    for path in (SAMPLE, ECL):
        where = tmp_path_factory.mktemp(path.stem)
        with pytest.MonkeyPatch.context() as patch:
            patch.chdir(where)
            table = run_command(str(path))
        runs[path.name] = {"table": table, "json": run_command(str(path), "--json", "--no-plot"),
                           "plot": where / f"{path.stem}-attitude.png"}
    return runs


# ---------------------------------------------------------------------------------------- real logs

@pytest.mark.parametrize("log", [SAMPLE.name, ECL.name])
def test_the_command_prints_the_table(real_runs: dict[str, dict], log: str) -> None:
    table = real_runs[log]["table"]
    assert table.code == 0, table.stderr
    assert table.stderr == ""
    assert table.stdout.startswith(f"{log}: ")
    for row in ("all ", "ground ", "flight ", "estimator", "accel tilt", "gyro integration",
                "velocity: the log has no optical flow / distance sensor", "gyro calibrated yes"):
        assert row in table.stdout


@pytest.mark.parametrize("log", [SAMPLE.name, ECL.name])
def test_json_has_the_per_phase_numbers(real_runs: dict[str, dict], log: str) -> None:
    result = real_runs[log]["json"]
    assert result.code == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report["phases"]) == {"all", "ground", "flight"}
    everything, ground = report["phases"]["all"], report["phases"]["ground"]
    assert everything["samples"] > 1000 and ground["samples"] == everything["samples"]  # never armed
    assert report["phases"]["flight"]["samples"] == 0 and report["phases"]["flight"]["estimator"]["roll_deg"] is None
    for source in ("estimator", "accel_tilt", "gyro_integration"):
        for axis in ("roll_deg", "pitch_deg"):
            stats = everything[source][axis]
            assert stats["samples"] == everything["samples"]
            assert 0.0 <= abs(stats["mean"]) <= stats["rms"] <= stats["max_abs"]
    assert report["starts_armed"] is False and report["armings"] == 0 and report["truncated_at_s"] is None
    assert 60.0 < report["duration_s"] < 80.0 and 150.0 < report["imu_rate_hz"] < 300.0
    assert report["health"]["gyro_calibrated"] is True and report["plot"] is None
    assert report["velocity_note"] == "the log has no optical flow / distance sensor"


def test_the_estimator_beats_both_baselines_on_the_hand_carried_log(real_runs: dict[str, dict]) -> None:
    everything = json.loads(real_runs[ECL.name]["json"].stdout)["phases"]["all"]
    for axis in ("roll_deg", "pitch_deg"):
        estimator = everything["estimator"][axis]["rms"]
        assert estimator < everything["accel_tilt"][axis]["rms"]
        assert estimator < everything["gyro_integration"][axis]["rms"]


@pytest.mark.parametrize(("log", "target_deg", "delay_ms"), [(SAMPLE.name, 0.1, (5, 11)), (ECL.name, 0.4, (0, 0))])
def test_the_shipped_defaults_meet_the_real_log_targets(real_runs: dict[str, dict], log: str, target_deg: float,
                                                         delay_ms: tuple[int, int]) -> None:
    # Issue 9's targets, RMS on each axis over the whole log, with the code's defaults (no calibration).
    # sample.ulg has no timestamp_sample: its attitude is stamped at publication, about 8 ms late, and
    # compared unaligned the fast turns of its first 8 s read as 0.12 degrees of roll "error".
    report = json.loads(real_runs[log]["json"].stdout)
    everything = report["phases"]["all"]["estimator"]
    assert everything["roll_deg"]["rms"] <= target_deg and everything["pitch_deg"]["rms"] <= target_deg
    assert delay_ms[0] <= round(report["attitude_delay_s"] * 1e3) <= delay_ms[1]


@pytest.mark.parametrize("log", [SAMPLE.name, ECL.name])
def test_the_plot_is_written_where_the_default_says(real_runs: dict[str, dict], log: str) -> None:
    image = cv2.imread(str(real_runs[log]["plot"]))
    assert image is not None and image.shape == (HEIGHT_PX, WIDTH_PX, 3)
    blue = (image[:, :, 0] > 150) & (image[:, :, 2] < 80)
    assert blue.sum() > 1000  # the estimate is drawn
    assert f"plot: {Path(log).stem}-attitude.png" in real_runs[log]["table"].stdout


# ---------------------------------------------------------------------------------------- bad input

def one_line_error(outcome: Outcome, code: int, *words: str) -> None:
    assert outcome.code == code, outcome
    assert outcome.stdout == ""
    lines = outcome.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("companiond"), outcome.stderr
    for word in words:
        assert word in lines[0]


def test_a_missing_file_is_no_input(tmp_path: Path) -> None:
    one_line_error(run_command(str(tmp_path / "absent.ulg"), "--no-plot"), 66, "absent.ulg", "cannot open")
    one_line_error(run_command(str(tmp_path), "--no-plot"), 66, "cannot open")


@pytest.mark.parametrize("content", [b"", random.Random(1).randbytes(4096), b"ULog\x01\x12"])
def test_what_is_not_a_ulog_is_bad_data(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.ulg"
    path.write_bytes(content)
    one_line_error(run_command(str(path), "--no-plot"), 65, "bad.ulg", "not a ULog")


def message_starts(data: bytes) -> list[int]:
    offsets, offset = [], 16
    while offset + 3 <= len(data):
        offsets.append(offset)
        offset += 3 + struct.unpack_from("<H", data, offset)[0]
    return offsets


def test_a_truncated_log_is_reported_up_to_the_cut_with_a_warning(tmp_path: Path) -> None:
    data = SAMPLE.read_bytes()
    starts = message_starts(data)
    cut = starts[len(starts) // 2] + 5  # inside a message
    path = tmp_path / "cut.ulg"
    path.write_bytes(data[:cut])
    result = run_command(str(path), "--json", "--no-plot")
    assert result.code == 0
    warning, = result.stderr.splitlines()
    assert warning.startswith("companiond replay-ulog: warning: cut.ulg: truncated at ")
    report = json.loads(result.stdout)
    assert 5.0 < report["truncated_at_s"] < 60.0
    assert report["phases"]["all"]["samples"] > 100 and report["warnings"][0].startswith("truncated at")


def test_a_log_cut_before_its_data_is_bad_data(tmp_path: Path) -> None:
    data = SAMPLE.read_bytes()
    first_data = next(offset for offset in message_starts(data) if data[offset + 2] == ord("D"))
    path = tmp_path / "stub.ulg"
    path.write_bytes(data[:first_data + 5])
    one_line_error(run_command(str(path), "--no-plot"), 65, "stub.ulg", "truncated at")


def test_a_log_without_sensor_combined_or_vehicle_attitude_is_bad_data(tmp_path: Path) -> None:
    flight = synthetic_flight()
    without_imu = tmp_path / "no-imu.ulg"
    write_ulog(without_imu, {name: topic for name, topic in flight.items() if name != "sensor_combined"})
    one_line_error(run_command(str(without_imu), "--no-plot"), 65, "no sensor_combined")
    without_attitude = tmp_path / "no-attitude.ulg"
    write_ulog(without_attitude, {name: topic for name, topic in flight.items() if name != "vehicle_attitude"})
    one_line_error(run_command(str(without_attitude), "--no-plot"), 65, "no vehicle_attitude", "cannot be compared")


def test_an_unknown_layout_is_bad_data(tmp_path: Path) -> None:
    flight = synthetic_flight(duration_s=2.0)
    fields, rows = flight["sensor_combined"]
    flight["sensor_combined"] = (fields[:2], [row[:2] for row in rows])  # gyro only, no accelerometer
    path = tmp_path / "layout.ulg"
    write_ulog(path, flight)
    one_line_error(run_command(str(path), "--no-plot"), 65, "lacks the field", "accelerometer_m_s2[0]")


def test_without_vehicle_status_the_log_counts_as_disarmed(tmp_path: Path) -> None:
    path = tmp_path / "no-status.ulg"
    write_ulog(path, {name: topic for name, topic in synthetic_flight(duration_s=2.0).items()
                      if name != "vehicle_status"})
    result = run_command(str(path), "--no-plot")
    assert result.code == 0 and "note: no vehicle_status: treated as disarmed throughout" in result.stdout


def test_too_few_samples_is_bad_data(tmp_path: Path) -> None:
    short = tmp_path / "short.ulg"
    write_ulog(short, synthetic_flight(duration_s=0.2))
    one_line_error(run_command(str(short), "--no-plot"), 65, "too few IMU samples")


def test_without_pyulog_the_command_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    path = tmp_path / "flight.ulg"  # not one of the real logs, whose parse the module fixture keeps
    write_ulog(path, synthetic_flight(duration_s=2.0))
    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog now raises ImportError
    one_line_error(run_command(str(path), "--no-plot"), 69, "pip install 'companiond[ulog]'")


def test_a_bad_config_stops_before_the_log_is_read(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text("[estimator.attitude]\nno_such_key = 1\n")
    one_line_error(run_command(str(SAMPLE), "--config", str(config), "--no-plot"), 78, "config error",
                   "estimator.attitude.no_such_key")


def test_an_unwritable_plot_still_prints_the_figures(parsed: dict[str, ReplayInput], tmp_path: Path) -> None:
    result = run_command(str(ECL), "--plot", str(tmp_path / "no" / "such" / "dir.png"))
    assert result.code == 73 and "estimator" in result.stdout
    assert result.stderr.startswith("companiond replay-ulog: cannot write the plot")


# ---------------------------------------------------------------------------------------- synthetic flights

def test_flow_velocity_is_compared_in_the_yaw_aligned_frame(tmp_path: Path) -> None:
    """A level flight heading east: NED velocity (0, v, -climb) is (v, 0, -climb) in H."""
    # The last case: a flow sensor without a gyro (delta_angle NaN): the IMU's rotation over each window
    # stands in, as PX4 does; before, every such flow message was invalid.
    for flow_topic, flow_gyro in (("optical_flow", True), ("vehicle_optical_flow", True),
                                  ("vehicle_optical_flow", False)):
        path = tmp_path / f"{flow_topic}-{flow_gyro}.ulg"
        write_ulog(path, synthetic_flight(flow_topic=flow_topic, flow_gyro=flow_gyro))
        result = run_command(str(path), "--json", "--plot", str(tmp_path / "flight.png"))
        assert result.code == 0, result.stderr
        report = json.loads(result.stdout)
        assert report["armings"] == 1 and report["velocity_note"] is None
        assert report["health"]["flow_accepted"] > 100 and report["health"]["range_accepted"] > 50
        flight = report["phases"]["flight"]
        assert flight["samples"] > 300
        x, y, z = (flight["velocity_h_mps"][axis] for axis in "xyz")
        assert x["samples"] > 50
        assert x["rms"] < 0.1 and y["rms"] < 0.1 and z["rms"] < 0.1  # v = 0.5 m/s: unrotated would err by 0.5
        assert flight["estimator"]["roll_deg"]["rms"] < 1.0


def test_a_log_that_starts_armed_has_no_ground_phase(tmp_path: Path) -> None:
    path = tmp_path / "armed.ulg"
    write_ulog(path, synthetic_flight(armed_from_s=0.0))
    result = run_command(str(path), "--no-plot")
    assert result.code == 0, result.stderr
    assert "the log starts armed, 0 arming(s)" in result.stdout
    assert "note: the log starts armed: no ground phase" in result.stdout
    assert "gyro calibrated no" in result.stdout


# ---------------------------------------------------------------------------------------- pure parts

def test_wrap_is_half_open_at_minus_pi() -> None:
    angles = np.array([math.pi, -math.pi, 3 * math.pi, 0.1, -0.1 - 2 * math.pi])
    assert np.allclose(wrap_pi(angles), [math.pi, math.pi, math.pi, 0.1, -0.1])


def quaternion_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """q_z(yaw) * q_y(pitch) * q_x(roll), [w, x, y, z]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr, cy * sp * cr + sy * cp * sr,
                     sy * cp * cr - cy * sp * sr])


def test_euler_angles_and_accelerometer_tilt_agree_with_the_frames() -> None:
    rng = np.random.default_rng(3)
    for roll, pitch, yaw in rng.uniform([-1.5, -1.4, -3.1], [1.5, 1.4, 3.1], size=(50, 3)):
        angles = euler_from_quaternion(quaternion_zyx(roll, pitch, yaw)[None, :])
        assert np.allclose([a[0] for a in angles], [roll, pitch, yaw])
        specific_force_q = R_h_from_q(roll, pitch).T @ np.array([0.0, 0.0, -G])
        tilt = accel_tilt(specific_force_q[None, :])
        assert np.allclose([tilt[0][0], tilt[1][0]], [roll, pitch])


def test_gyro_integration_follows_a_constant_roll_rate() -> None:
    t = np.arange(501) * 0.002
    gyro = np.tile([0.2, 0.0, 0.0], (len(t), 1))
    roll, pitch = integrate_gyro(t, gyro, start=100, roll0_rad=0.1, pitch0_rad=0.0)
    assert np.isnan(roll[99]) and roll[100] == 0.1
    assert roll[-1] == pytest.approx(0.1 + 0.2 * 0.8) and np.allclose(pitch[100:], 0.0)


def test_flow_integrals_become_body_velocity_over_range() -> None:
    """PX4 (OPTICAL_FLOW_RAD) convention: forward motion gives positive y flow, rightward negative x flow;
    a pure rotation shows in flow and gyro alike and cancels; an empty window is NaN."""
    dt_us = np.array([20_000, 20_000, 20_000, 0])
    rates = flow_rates_q(pixel_x_rad=np.array([0.0, -0.01, 0.03, 0.0]), pixel_y_rad=np.array([0.01, 0.0, 0.0, 0.0]),
                         gyro_x_rad=np.array([0.0, 0.0, 0.03, 0.0]), gyro_y_rad=np.zeros(4), integration_us=dt_us)
    assert np.allclose(rates[:3], [[0.5, 0.0], [0.0, 0.5], [0.0, 0.0]])
    assert np.isnan(rates[3]).all()


def test_a_message_cut_by_the_end_of_the_file_is_found() -> None:
    header = b"ULog\x01\x12\x35\x01" + bytes(8)
    messages = [_message("I", b"abc"), _message("I", b"defgh")]
    whole = header + b"".join(messages)
    assert incomplete_message_at(whole) is None and incomplete_message_at(header) is None
    assert incomplete_message_at(whole[:-1]) == 16 + len(messages[0])
    assert incomplete_message_at(whole[:16 + len(messages[0]) + 2]) == 16 + len(messages[0])  # inside a header


# ---------------------------------------------------------------------------------------- a tiny ULog writer

Topic = tuple[list[tuple[str, str]], list[tuple[Any, ...]]]
"""([(type, field)], rows): the first field is "uint64_t timestamp"; array fields take a tuple."""
_CODES = {"uint64_t": "Q", "uint32_t": "I", "uint8_t": "B", "float": "f", "bool": "?"}


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path: Path, topics: dict[str, Topic], start_us: int = 1_000_000) -> None:
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", start_us))
    for name, (fields, _) in topics.items():
        out += _message("F", f"{name}:{''.join(f'{kind} {field};' for kind, field in fields)}".encode())
    for msg_id, name in enumerate(topics):
        out += _message("A", struct.pack("<BH", 0, msg_id) + name.encode())
    rows = sorted((row[0], msg_id, row) for msg_id, (_, (_, topic_rows)) in enumerate(topics.items())
                  for row in topic_rows)
    layouts = {}
    for msg_id, (fields, _) in enumerate(topics.values()):
        layouts[msg_id] = "<" + "".join(_CODES[kind.split("[")[0]] * (int(kind.split("[")[1][:-1]) if "[" in kind
                                                                     else 1) for kind, _ in fields)
    for _, msg_id, row in rows:
        flat = [v for value in row for v in (value if isinstance(value, tuple) else (value,))]
        out += _message("D", struct.pack("<H", msg_id) + struct.pack(layouts[msg_id], *flat))
    path.write_bytes(bytes(out))


def _smooth(t: np.ndarray, start: float, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 0 -> 1 cosine step over [start, start + length] and its first two derivatives."""
    u = np.clip((t - start) / length, 0.0, 1.0)
    inside = (t > start) & (t < start + length)
    w = math.pi / length
    return (1 - np.cos(np.pi * u)) / 2, np.where(inside, w / 2 * np.sin(np.pi * u), 0.0), \
        np.where(inside, w * w / 2 * np.cos(np.pi * u), 0.0)


def synthetic_flight(duration_s: float = 12.0, armed_from_s: float = 3.0, flow_topic: str = "optical_flow",
                     yaw_rad: float = math.pi / 2, flow_gyro: bool = True) -> dict[str, Topic]:
    """Level, heading `yaw_rad`: still on the ground, armed, a climb 0.08 -> 1 m over 4-6 s, then forward
    at up to 0.5 m/s from 6-8 s on; every topic consistent with that motion."""
    def motion(t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Distance to the floor, its rate and acceleration; forward speed and acceleration."""
        climb, climb_rate, climb_accel = _smooth(t, 4.0, 2.0)
        speed, forward_accel, _ = _smooth(t, 6.0, 2.0)
        return 0.08 + 0.92 * climb, 0.92 * climb_rate, 0.92 * climb_accel, 0.5 * speed, 0.5 * forward_accel

    def topic(fields: str, period_s: float, row: Callable[[float, list[float]], tuple[Any, ...]],
              motion_offset_s: float = 0.0) -> Topic:
        """`fields` as "type name, type name"; one row every period_s after the timestamp, from the time
        and the motion at that time plus motion_offset_s."""
        times = np.arange(period_s, duration_s, period_s)
        states = np.column_stack(motion(times + motion_offset_s)).tolist()
        parsed = [tuple(field.split()) for field in ("uint64_t timestamp, " + fields).split(", ")]
        return ([(kind, name) for kind, name in parsed],
                [(1_000_000 + round(t * 1e6), *row(t, m)) for t, m in zip(times.tolist(), states, strict=True)])

    def flow_y(m: list[float]) -> float:
        return m[3] / m[0] * 0.02  # forward motion: positive flow about y (facts.md); no rotation, no gyro

    mid_window = -0.01  # the flow of a 20 ms window is that of its middle
    flows = {"optical_flow": topic("float pixel_flow_x_integral, float pixel_flow_y_integral, float "
                                   "gyro_x_rate_integral, float gyro_y_rate_integral, uint32_t integration_timespan, "
                                   "uint8_t quality", 0.02, lambda t, m: (0.0, flow_y(m), 0.0, 0.0, 20_000, 200),
                                   mid_window),
             "vehicle_optical_flow": topic("float[2] pixel_flow, float[3] delta_angle, uint32_t "
                                           "integration_timespan_us, uint8_t quality", 0.02,
                                           lambda t, m: ((0.0, flow_y(m)), (0.0, 0.0, 0.0) if flow_gyro else
                                                         (math.nan,) * 3, 20_000, 200), mid_window)}
    q = tuple(float(v) for v in quaternion_zyx(0.0, 0.0, yaw_rad))
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return {
        "sensor_combined": topic("float[3] gyro_rad, float[3] accelerometer_m_s2", 0.004,
                                 lambda t, m: ((0.0, 0.0, 0.0), (m[4], 0.0, -G - m[2]))),
        "vehicle_attitude": topic("float[4] q", 0.02, lambda t, m: (q,)),
        "vehicle_status": topic("uint8_t arming_state", 0.5, lambda t, m: (2 if t >= armed_from_s else 1,)),
        "vehicle_land_detected": topic("bool landed", 0.5, lambda t, m: (t < armed_from_s + 1.0,)),
        flow_topic: flows[flow_topic],
        "distance_sensor": topic("float current_distance, uint8_t orientation", 0.05, lambda t, m: (m[0], 25)),
        "vehicle_local_position": topic("float vx, float vy, float vz, bool v_xy_valid, bool v_z_valid", 0.1,
                                        lambda t, m: (m[3] * c, m[3] * s, -m[1], True, True)),
    }
