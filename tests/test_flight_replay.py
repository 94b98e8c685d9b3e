"""A recorded flight replays bit for bit: the daemon, unmodified, flies the emulated FC, PX4Flow and
camera and writes its flight log; `companiond replay` feeds the log's raw inputs back through the
same estimator, map and avoidance and must reproduce every recorded output exactly, name the first
divergence when an input was changed, read a log cut short, and say when the map cannot be replayed."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companiond import recorder as topics
from companiond.flightlog import FlightLogSettings, FlightLogWriter, read_config, read_messages, summary
from companiond.replay import Replay, first_difference
from tests.daemon_runs import run_daemon, write_config

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> tuple[Path, str]:
    """(the log file, the daemon's stderr) of a 5 s flight through the door scene with a 0.3 m/s command."""
    tmp = tmp_path_factory.mktemp("flight")
    config = write_config(tmp, f"""[fc]
backend = "emulated"
[px4flow]
backend = "emulated"
[camera]
backend = "emulated"
[emulator]
motion = "teleoperated"
scene = "{ROOT / 'scenarios' / 'door_1_2_0deg.toml'}"
[perception]
command_velocity_mps = [0.3, 0.0, 0.0]
[flight_log]
directory = "{tmp / 'logs'}"
flush_period_s = 0.2""", status_period_s=0.5)
    stderr = run_daemon(config, 5.0)
    logs = sorted((tmp / "logs").glob("*.mcap"))
    assert len(logs) == 1, logs
    return logs[0], stderr


def _rewrite(source: Path, target_dir: Path, change) -> Path:
    """A copy of the log through the writer, each message passed through change(message) -> payload (an
    image's: another array) | None (dropped)."""
    writer = FlightLogWriter(FlightLogSettings(str(target_dir)))
    names = {topic: name for topic, (name, _) in topics._TOPICS.items()}
    for topic, name in names.items():
        writer.register_json(topic, name, {"type": "object"})
    writer.register_json(topics.T_IMU, topics.IMU_COLUMNS.name, {"type": "object"})  # the replay reads either
    writer.attach_config(read_config(source) or "")
    for message in read_messages([str(source)]):
        payload = change(message)
        if payload is None:
            continue
        if message.image is not None:  # change may give another image instead
            image = payload if isinstance(payload, np.ndarray) else message.image
            writer.write_image(message.topic, message.log_time_ns, image, "camera", message.image_timestamp_ns or 0)
        else:
            writer.write(message.topic, message.log_time_ns, payload)
    writer.close()
    return Path(writer.paths()[0])


def _every_nth_map_frame(n: int):
    """A change for _rewrite that keeps every n-th of the map's pooled frames and drops the others (the
    camera's images, every flight_log.depth_every-th frame, stay)."""
    seen = {"depth": 0}

    def change(message):
        if message.topic == topics.T_MAP_DEPTH:
            seen["depth"] += 1
            return None if seen["depth"] % n else message.payload
        return message.payload

    return change


def test_the_daemon_runs_the_perception_loop_at_the_camera_rate_and_logs_every_input(flight):
    path, stderr = flight
    log = summary([str(path)])
    counts = {t.topic: t.message_count for t in log.topics}
    rates = {t.topic: t.rate_hz or 0.0 for t in log.topics}
    imu = [m.payload for m in read_messages([str(path)], [topics.T_IMU])]
    seqs = [seq for batch in imu for seq in batch["seq"]]
    t_rx = [t for batch in imu for t in batch["t_rx_s"]]
    assert all(b - a == 1 for a, b in zip(seqs, seqs[1:], strict=False))  # every sample, in order
    assert 480 <= (len(seqs) - 1) / (t_rx[-1] - t_rx[0]) <= 520
    assert max(len(batch["seq"]) for batch in imu) == topics.IMU_BATCH
    flow = [m.payload for m in read_messages([str(path)], [topics.T_FLOW])]
    flow_t = [sample["t_rx_s"] for batch in flow for sample in batch["samples"]]
    assert 45 <= (len(flow_t) - 1) / (flow_t[-1] - flow_t[0]) <= 55
    order = sorted(n for m in read_messages([str(path)]) for n in (
        m.payload.get("n") if isinstance(m.payload.get("n"), list) else [m.payload.get("n"), m.payload.get("n_output")])
        if n is not None)
    assert order == list(range(len(order)))  # every input and output has its place, none twice
    assert 25 <= rates[topics.T_MAP_DEPTH] <= 32  # every frame the map used, at the camera's 30 Hz, pooled
    steps = [m.payload for m in read_messages([str(path)], [topics.T_STEP])]
    # the input numbered before the output; a step the daemon stopped in (the last, at most) has no output
    assert len(steps) >= 100 and all(p["n"] < p["n_output"] for p in steps[:-1])
    assert steps[-1]["n_output"] is None or steps[-1]["n"] < steps[-1]["n_output"]
    with_frames = [p for p in steps if p["input"]["frame"] is not None]
    updated = [p for p in with_frames if p["output"] is not None and not p["output"]["refused"]]
    assert counts[topics.T_MAP_DEPTH] == len(updated)  # every frame the map read
    logged = [p["input"]["frame"]["index"] for p in with_frames if p["input"]["depth_logged"]]
    assert counts[topics.T_DEPTH] == len(logged) == -(-len(with_frames) // 30)  # and every 30th as the camera gave it
    assert topics.T_STEP_INPUT not in counts and topics.T_STEP_OUTPUT not in counts
    assert counts[topics.T_MAP_DEPTH] >= 100 and counts[topics.T_HEALTH] >= 5
    pooled = next(read_messages([str(path)], [topics.T_MAP_DEPTH])).image
    camera = next(read_messages([str(path)], [topics.T_DEPTH])).image
    assert pooled.shape == (120, 160) and camera.shape == (240, 320) and pooled.dtype == camera.dtype
    assert read_config(path) is not None and 'backend = "emulated"' in read_config(path)
    assert "camera=up" in stderr and "map: frames=" in stderr and "log=" in stderr


def test_a_recorded_flight_replays_bit_for_bit(flight):
    path, _ = flight
    report = Replay(str(path)).run()
    assert report.first_divergence is None, report.first_divergence
    assert report.identical and report.map_replayed
    assert report.steps_with_frames >= 100 and report.outputs_compared >= 100
    assert report.estimates_compared == report.steps
    # both of the map's inputs replayed: the camera's image where recorded (every 30th), the pooled frame elsewhere
    steps = [m.payload for m in read_messages([str(path)], [topics.T_STEP])]
    done = [p for p in steps if p["input"]["frame"] is not None and p["output"] is not None]
    camera_frames = sum(p["input"]["depth_logged"] for p in done)
    assert report.steps_from_map_depth == len(done) - camera_frames and camera_frames == -(-len(done) // 30)
    assert report.poolings_compared == camera_frames  # and there the daemon's pooling equals the replay's


def test_the_replay_command_says_identical_and_exits_0(flight):
    path, _ = flight
    done = subprocess.run([sys.executable, "-m", "companiond", "replay", str(path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "IDENTICAL" in done.stdout


def test_a_changed_imu_sample_is_named_as_the_first_divergence(flight, tmp_path):
    path, _ = flight
    seen = {"imu": 0}

    def nudge(message):
        if message.topic == topics.T_IMU:
            seen["imu"] += 1
            if seen["imu"] == 1500 // topics.IMU_BATCH:  # well into the flight: one sample's accel x by a micro-g
                p = dict(message.payload)
                p["accel_x_q_mps2"] = [p["accel_x_q_mps2"][0] + 1e-5, *p["accel_x_q_mps2"][1:]]
                return p
        return message.payload

    report = Replay(str(_rewrite(path, tmp_path, nudge))).run()
    d = report.first_divergence
    assert d is not None and d.topic == topics.T_STEP and d.path.startswith("estimate.")
    assert not report.identical


def test_a_recorded_pooled_frame_unlike_the_cameras_image_is_a_divergence(flight, tmp_path):
    """Where both are recorded, the replay pools the camera's image itself and compares with the daemon's."""
    path, _ = flight
    seen: dict = {"camera": set(), "changed": False}

    def one_pixel_off(message):
        if message.topic == topics.T_DEPTH:
            seen["camera"].add(message.image_timestamp_ns)
        elif message.topic == topics.T_MAP_DEPTH and message.image_timestamp_ns in seen["camera"] \
                and not seen["changed"]:
            seen["changed"] = True
            image = message.image.copy()
            image[60, 80] += 1
            return image
        return message.payload

    report = Replay(str(_rewrite(path, tmp_path, one_pixel_off))).run()
    d = report.first_divergence
    assert seen["changed"] and d is not None and d.path == "map_depth_mm" and d.replayed == "1 pixels differ", d


def test_a_format_2_log_with_two_messages_a_step_still_replays(flight, tmp_path):
    """Logs of format 2 held each step as /perception/input and /perception/output, and IMU batches as JSON."""
    path, _ = flight
    writer = FlightLogWriter(FlightLogSettings(str(tmp_path)))
    for topic in (topics.T_IMU, topics.T_STEP_INPUT, topics.T_STEP_OUTPUT, topics.T_FLOW, topics.T_STATUS,
                  topics.T_START):
        writer.register_json(topic, topic, {"type": "object"})
    writer.attach_config(read_config(path) or "")
    for message in read_messages([str(path)]):
        p = message.payload
        if message.image is not None:
            writer.write_image(message.topic, message.log_time_ns, message.image, "camera",
                               message.image_timestamp_ns or 0)
        elif message.topic == topics.T_STEP:
            writer.write(topics.T_STEP_INPUT, message.log_time_ns, {"n": p["n"], **p["input"]})
            writer.write(topics.T_STEP_OUTPUT, message.log_time_ns, {"n": p["n_output"], **p["output"]})
        elif message.topic == topics.T_IMU:  # vectors as [x, y, z] per sample
            vectors = {name: [list(v) for v in zip(*(p[axis] for axis in axes), strict=True)]
                       for name, axes in (("accel_q_mps2", ("accel_x_q_mps2", "accel_y_q_mps2", "accel_z_q_mps2")),
                                          ("gyro_q_radps", ("gyro_x_q_radps", "gyro_y_q_radps", "gyro_z_q_radps")))}
            writer.write(topics.T_IMU, message.log_time_ns, {key: p[key] for key in ("n", "seq", "t_fc_us", "t_rx_s")}
                         | vectors)
        elif message.topic in (topics.T_FLOW, topics.T_STATUS, topics.T_START):
            writer.write(message.topic, message.log_time_ns, p)
    writer.close()
    report = Replay(writer.paths()[0]).run()
    assert report.identical and report.outputs_compared >= 100, report.first_divergence


def test_a_log_cut_short_replays_up_to_its_last_complete_chunk(flight, tmp_path):
    path, _ = flight
    data = path.read_bytes()
    cut = tmp_path / "companiond-20260101T000000Z-000.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    report = Replay(str(cut)).run()
    assert report.truncated
    assert report.first_divergence is None and report.identical
    assert 20 <= report.steps < Replay(str(path)).run().steps


def test_without_every_depth_frame_only_the_estimate_is_compared(flight, tmp_path):
    path, _ = flight
    # the step inputs still name their frames as logged: the map's frame is missing for half of them
    report = Replay(str(_rewrite(path, tmp_path, _every_nth_map_frame(2)))).run()
    assert not report.map_replayed and not report.identical
    assert report.estimates_compared == report.steps and report.estimate_diverged_steps == 0


def test_a_changed_configuration_replays_and_reports_the_change(flight, tmp_path):
    path, _ = flight
    from companiond.config_files import load_config

    text = (read_config(path) or "").replace("max_speed_xy_mps = 1.0", "max_speed_xy_mps = 0.1")
    assert "max_speed_xy_mps = 0.1" in text
    changed = tmp_path / "changed.toml"
    changed.write_text(text)
    report = Replay(str(path), load_config(changed), str(changed)).run()
    assert report.outputs_compared == 0 and len(report.reference_replayed) >= 100
    fastest = max(abs(v[0]) + abs(v[1]) for v in report.reference_replayed)
    assert fastest <= 0.1 * 2 ** 0.5 + 1e-9


def test_first_difference_is_bit_exact():
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, 2.0]}) is None
    assert first_difference({"a": 0.0}, {"a": -0.0}) == ("a", 0.0, -0.0)
    assert first_difference({"a": float("nan")}, {"a": float("nan")}) is None
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, math.nextafter(2.0, 3.0)]})[0] == "a[1]"
    assert first_difference({"a": 1}, {"a": 1.0}) == ("a", 1, 1.0)
    assert first_difference({"a": 1}, {"b": 1})[0] == "a"


def test_no_log_directory_means_no_log_and_the_daemon_flies_on(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "LOGS_DIRECTORY"}
    from companiond.config import Config
    from companiond.daemon import Daemon

    os.environ.pop("LOGS_DIRECTORY", None)
    try:
        assert Daemon(Config())._open_flight_log() is None
    finally:
        os.environ.clear()
        os.environ.update(env)


def test_a_daemon_killed_with_sigkill_leaves_a_log_that_replays_to_its_last_second(tmp_path):
    import signal
    import time

    config = write_config(tmp_path, f"""[fc]
backend = "emulated"
[px4flow]
backend = "emulated"
[camera]
backend = "emulated"
[flight_log]
directory = "{tmp_path / 'logs'}"
flush_period_s = 0.5""", status_period_s=1.0)
    daemon = subprocess.Popen([sys.executable, "-m", "companiond", "run", "--config", str(config)], cwd=ROOT,
                              stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        for line in daemon.stderr:  # type: ignore[union-attr]
            if "ready:" in line or time.monotonic() > deadline:
                break
        time.sleep(3.0)
        killed_at_ns = time.time_ns()
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=10)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 1
    report = Replay(str(logs[0])).run()
    assert report.truncated and report.identical, report.first_divergence
    last_ns = max(m.log_time_ns for m in read_messages([str(logs[0])], [topics.T_IMU]))
    assert (killed_at_ns - last_ns) / 1e9 < 1.0  # at most the last second lost
    assert report.steps_with_frames >= 40


def test_a_recording_problem_never_reaches_the_flight_path(tmp_path):
    from companiond.clock import FakeClock
    from drivers.fc.messages import ImuSample

    with topics.FlightRecorder(FlightLogSettings(str(tmp_path)), FakeClock(5.0), 1, "") as recorder:
        recorder.on_imu(ImuSample(1, 2000, float("nan"), (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))  # ok: batched
        for k in range(topics.IMU_BATCH):  # the batch's first sample has a NaN receive time: its flush fails
            recorder.on_imu(ImuSample(2 + k, 4000 + 2000 * k, 5.0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
        recorder.on_status(object())  # not a Status at all: its payload is built (and lost) in the writer thread
        assert recorder.errors == 1
        recorder.on_health("still recording")
    stats = recorder.writer.stats()
    assert stats.messages_lost_write_error == 1 and "/fc/status" in (stats.last_error or "")
    assert [m.payload["line"] for m in read_messages([str(p) for p in sorted(tmp_path.glob("*.mcap"))],
                                                     [topics.T_HEALTH])] == ["still recording"]


def test_one_setting_changed_on_the_recorded_configuration(flight):
    path, _ = flight
    from companiond.replay import with_overrides

    text = read_config(path) or ""
    same = Replay(str(path), with_overrides(text, ["daemon.status_period_s=2.0"], "x"), "x").run()
    assert same.reference_replayed == same.reference_recorded  # a setting the map never reads changes nothing
    slower = subprocess.run([sys.executable, "-m", "companiond", "replay", str(path), "--set",
                             "avoidance.max_speed_xy_mps=0.1"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert slower.returncode == 0 and "differs in" in slower.stdout and "differs in 0 steps" not in slower.stdout
    refused = subprocess.run([sys.executable, "-m", "companiond", "replay", str(path), "--set",
                              "avoidance.max_speed_xy_mps=9"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 78 and "avoidance.max_speed_xy_mps" in refused.stderr
    # another pooling: the map's recorded frames do not fit, so both sides replay the camera's images only
    regrid = subprocess.run([sys.executable, "-m", "companiond", "replay", str(path), "--set",
                             "occupancy.grid_width_px=80"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert regrid.returncode == 0, regrid.stdout + regrid.stderr
    assert "pooled for another grid" in regrid.stdout and "replayed alike" in regrid.stdout
    with pytest.raises(ValueError, match="dotted.key=value"):
        with_overrides(text, ["nonsense"], "x")


def test_a_decimated_log_compares_a_changed_setting_with_the_recorded_one_replayed_alike(flight, tmp_path):
    path, _ = flight
    decimated = _rewrite(path, tmp_path, _every_nth_map_frame(3))
    runs = {}
    for name, setting in (("same", "daemon.status_period_s=2.0"), ("slower", "avoidance.max_speed_xy_mps=0.1")):
        done = subprocess.run([sys.executable, "-m", "companiond", "replay", str(decimated), "--set", setting],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "against the recorded configuration replayed alike" in done.stdout
        runs[name] = done.stdout
    assert "differs in 0 steps" in runs["same"]
    assert "differs in 0 steps" not in runs["slower"]


def test_a_step_the_daemon_stopped_in_keeps_its_inputs_place(tmp_path):
    """Stopped between a step's input and its output: the input is still written (without an output),
    so the numbers of the inputs stay continuous and the replay applies everything before the end."""
    from companiond.clock import FakeClock
    from companiond.perception import PerceptionInput
    from drivers.fc.messages import ImuSample
    from filters.estimator import VehicleState
    from occupancy.avoidance import OperatorCommand

    state = VehicleState(0.0, (0.0, 0.0, 0.0), (0.01,) * 3, 1.0, 0.0, 0.0, 0.0, True, (0.0,) * 3, (0.0,) * 3)
    step = PerceptionInput.capture(5.0, 0.0, None, state, OperatorCommand((0.0, 0.0, 0.0), 0.0))
    from companiond.config import Config
    from companiond.config_files import to_toml

    with topics.FlightRecorder(FlightLogSettings(str(tmp_path)), FakeClock(5.0), 1, to_toml(Config())) as recorder:
        for k in range(5):
            recorder.on_imu(ImuSample(k, 2000 * k, 5.0 + 0.002 * k, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
            if k == 2:
                recorder.on_step_input(step)
    messages = list(read_messages([str(p) for p in sorted(tmp_path.glob("*.mcap"))]))
    (step_message,) = [m.payload for m in messages if m.topic == topics.T_STEP]
    assert (step_message["n"], step_message["n_output"], step_message["output"]) == (3, None, None)
    imu = [n for m in messages if m.topic == topics.T_IMU for n in m.payload["n"]]
    assert sorted(imu + [step_message["n"]]) == list(range(6))
    report = Replay(str(sorted(tmp_path.glob("*.mcap"))[0])).run()
    assert (report.imu_samples, report.steps, report.inputs_not_replayed, report.outputs_compared) == (5, 1, 0, 0)
