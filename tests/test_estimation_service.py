"""The estimation service (companiond/estimation.py): IMU offsets kept across restarts (issue 9, item 4), the
calibration warning, the sonar's age from the PX4Flow's clock."""

from __future__ import annotations

import json
import logging
import math

import pytest

from companiond import imu_state
from companiond.estimation import EstimationService
from drivers.fc.messages import FailsafeFlag, ImuSample, Status
from filters.estimator import EstimatorSettings

G = 9.80665
GYRO_OFFSET = (0.012, -0.008, 0.004)
SETTINGS = EstimatorSettings(fc_calibrated=True)


def status(armed: bool) -> Status:
    return Status(0, 0.0, 0, 12.0, armed, FailsafeFlag(0), 0, 0, 0, 0)


def feed(service: EstimationService, start: int, count: int) -> int:
    for i in range(start, start + count):
        service.on_imu(ImuSample(i & 0xFFFF, i * 2000, i * 0.002, (0.0, 0.0, -G), GYRO_OFFSET))
    return start + count


def test_offsets_round_trip_and_every_bad_file_is_refused_with_a_reason(tmp_path):
    path = tmp_path / "sub" / imu_state.FILE_NAME
    saved = imu_state.SavedOffsets((0.01, -0.02, 0.003), (0.05, -0.1, 0.2), 1.7e9)
    imu_state.save(path, saved)
    assert imu_state.load(path) == (saved, "")
    assert not path.with_name(path.name + ".tmp").exists()
    good = json.loads(path.read_text())
    cases = {"missing": None, "not json": "{", "a list": "[1, 2]", "wrong version": {**good, "version": 9},
             "NaN": {**good, "gyro_offset_q_radps": [math.nan, 0.0, 0.0]},
             "a moved vehicle": {**good, "gyro_offset_q_radps": [1.0, 0.0, 0.0]},
             "two numbers": {**good, "accel_offset_q_mps2": [0.0, 0.0]},
             "text": {**good, "accel_offset_q_mps2": ["a", 0.0, 0.0]}, "no time": {**good, "saved_at_unix_s": None}}
    for name, content in cases.items():
        bad = tmp_path / f"{name}.json"
        if content is not None:
            bad.write_text(content if isinstance(content, str) else json.dumps(content))
        offsets, why = imu_state.load(bad)
        assert offsets is None and str(bad) in why, name
    with pytest.raises(ValueError):
        imu_state.save(path, imu_state.SavedOffsets((math.inf, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0))


def test_the_state_file_follows_the_config_then_systemd(monkeypatch, tmp_path):
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert imu_state.state_file("") is None
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    assert imu_state.state_file("") == tmp_path / imu_state.FILE_NAME
    assert imu_state.state_file("/var/lib/x") == imu_state.Path("/var/lib/x") / imu_state.FILE_NAME


def test_a_daemon_restarted_in_flight_flies_on_the_offsets_learned_before(tmp_path, caplog):
    path = tmp_path / imu_state.FILE_NAME
    first = EstimationService(SETTINGS, path)
    first.on_status(status(False))
    feed(first, 0, 1200)  # 2.4 s still on the ground: one gyro window completes
    assert first.health(2.4).offsets_source == "learned"
    offsets = first.offsets_to_save(2.4)
    assert offsets is not None and offsets.gyro_offset_q_radps == pytest.approx(GYRO_OFFSET, abs=1e-9)
    assert first.offsets_to_save(3.0) is None  # nothing new since
    imu_state.save(path, offsets)

    # Restarted while armed: no ground phase at all.
    with caplog.at_level(logging.INFO):
        second = EstimationService(SETTINGS, path)
    assert "IMU offsets restored" in caplog.text
    second.on_status(status(True))
    feed(second, 0, 100)
    health = second.health(0.2)
    assert health.gyro_calibrated and health.offsets_source == "restored"
    assert second.state().gyro_offset_q_radps == pytest.approx(GYRO_OFFSET, abs=1e-9)
    assert "gyro-restored" in second.summary(0.2)
    assert abs(second.state().roll_rad) < 1e-6  # the offset is removed: no drift while level and still
    assert second.offsets_to_save(100.0) is None  # restored offsets are not written back as learned

    # Without the file the same restart never calibrates the gyro (what the issue saw).
    blind = EstimationService(SETTINGS, tmp_path / "none.json")
    blind.on_status(status(True))
    feed(blind, 0, 100)
    assert not blind.health(0.2).gyro_calibrated and "gyro-uncal" in blind.summary(0.2)


def test_an_uncalibrated_accelerometer_is_said_at_start_and_in_the_health_line(caplog):
    with caplog.at_level(logging.WARNING):
        service = EstimationService(EstimatorSettings())
    assert "accelerometer uncalibrated" in caplog.text
    assert "accel-uncal" in service.summary(0.0)
    for settings in (EstimatorSettings(fc_calibrated=True), EstimatorSettings(accel_offset_g=(0.001, 0.0, 0.0))):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            service = EstimationService(settings)
        assert "accel-uncal" not in service.summary(0.0) and "uncalibrated" not in caplog.text


def test_the_sonar_reading_gets_its_age_from_the_px4flows_own_clock(monkeypatch):
    from drivers.px4flow.codec import FlowSample
    service = EstimationService(SETTINGS)
    calls = []
    monkeypatch.setattr(service.estimator, "sonar", lambda *args: calls.append(args) or True)
    # The message ends its window at 1.000 s of the PX4Flow's clock; its sonar reading is from 0.913 s.
    sample = FlowSample(1_000_000, 55.0, "optical_flow_rad", (0.0, 0.0), 200, 0.02, 1.2, 913_000, True)
    service.on_flow(sample)
    (t_s, t_rx_s, range_m, age_s), = calls
    assert (t_rx_s, range_m) == (55.0, 1.2) and age_s == pytest.approx(0.087)


def test_the_health_line_says_why_the_estimate_diverged():
    service = EstimationService(SETTINGS)
    service.on_status(status(False))
    feed(service, 0, 1500)
    service.on_status(status(True))
    service.estimator._est[4 + 3] = -1.0  # noqa: SLF001 - the ground distance run through the floor
    line = service.summary(3.0)
    assert "diverged" in line and "below the floor" in line
