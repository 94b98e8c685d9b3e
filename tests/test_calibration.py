"""Accelerometer calibration: the fit, its refusals, the stillness guide, the config writer, the CLI."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companiond.calibrate import read_samples, write_calibration, write_samples
from companiond.config import ConfigError, load_config
from filters.calibration import CalibrationError, StillnessCollector, fit_accel_ellipsoid
from filters.frames import gravity_specific_force_q

ROOT = Path(__file__).resolve().parent.parent
TABLE_I_SCALE = np.array([0.9963, 1.0053, 1.0098])
TABLE_I_OFFSET = np.array([0.0028, 0.0096, 0.0517])
FACES = [(0.0, 0.0), (math.pi, 0.0), (0.0, 1.5), (0.0, -1.5), (math.pi / 2, 0.0), (-math.pi / 2, 0.0)]


def readings(attitudes, noise_g=0.0005, seed=0, scale=TABLE_I_SCALE, offset=TABLE_I_OFFSET):
    rng = np.random.default_rng(seed)
    true = np.array([gravity_specific_force_q(r, p, 1.0) for r, p in attitudes])
    return scale * (true + rng.normal(0.0, noise_g, true.shape)) + offset


@pytest.mark.parametrize("seed", range(4))
def test_fit_recovers_table_i_within_1e_3(seed):
    oblique = [(0.5, 0.4), (-0.7, 0.8), (2.3, -0.4), (1.1, -1.0)]
    calibration = fit_accel_ellipsoid(readings(FACES + oblique, seed=seed))
    np.testing.assert_allclose(calibration.scale, TABLE_I_SCALE, atol=1e-3)
    np.testing.assert_allclose(calibration.offset_g, TABLE_I_OFFSET, atol=1e-3)
    assert calibration.residual_rms_g < 0.002 and calibration.orientations == 10


def test_six_faces_are_enough():
    calibration = fit_accel_ellipsoid(readings(FACES, noise_g=0.0002))
    np.testing.assert_allclose(calibration.offset_g, TABLE_I_OFFSET, atol=1e-3)


def test_too_few_orientations_are_refused():
    with pytest.raises(CalibrationError, match="only 5 distinct orientations"):
        fit_accel_ellipsoid(readings(FACES[:5]))
    with pytest.raises(CalibrationError, match="only 2 distinct"):
        fit_accel_ellipsoid(readings([FACES[0]] * 5 + [FACES[1]] * 5))


def test_orientations_all_on_one_side_are_refused():
    hemisphere = [(0.0, 0.0), (0.8, 0.0), (-0.8, 0.0), (0.0, 0.8), (0.0, -0.8), (0.8, 0.8), (-0.8, -0.8), (0.8, -0.8)]
    with pytest.raises(CalibrationError, match="not widely spread"):
        fit_accel_ellipsoid(readings(hemisphere))


def test_readings_in_the_wrong_unit_are_refused():
    with pytest.raises(CalibrationError, match="outside 0.9-1.1"):
        fit_accel_ellipsoid(readings(FACES) * 9.80665)  # m/s^2 instead of g


def test_non_finite_input_is_refused():
    bad = readings(FACES)
    bad[2, 1] = math.nan
    with pytest.raises(CalibrationError, match="finite"):
        fit_accel_ellipsoid(bad)


def test_stillness_collector_captures_rejects_repeats_and_waits_for_stillness():
    collector = StillnessCollector(window=50)
    rng = np.random.default_rng(1)
    events = []

    def hold(f, samples=120, rate=0.0):
        for _ in range(samples):
            event = collector.add(tuple(f + rng.normal(0, 0.002, 3)), (rate, 0.0, 0.0))
            if event:
                events.append(event.kind)

    level = np.array([0.0, 0.0, -1.0])
    hold(level)
    hold(level, rate=0.0)  # still in the captured orientation: silently ignored
    hold(np.array([0.0, 0.0, 1.0]), rate=1.0)  # turning (gyro): moving, nothing captured
    hold(level)  # back where we were: repeated
    hold(np.array([0.0, 0.0, 1.0]))
    assert events.count("captured") == 2 and "moving" in events and "repeated" in events
    assert len(collector.captured) == 2
    assert collector.captured[1][2] == pytest.approx(1.0, abs=0.005)


def test_samples_round_trip_through_csv(tmp_path):
    path = tmp_path / "s.csv"
    samples = [tuple(row) for row in readings(FACES)]
    write_samples(path, samples)
    np.testing.assert_allclose(read_samples(path), samples, atol=1e-6)
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    with pytest.raises(CalibrationError, match="ax_g"):
        read_samples(tmp_path / "bad.csv")


def test_write_calibration_updates_the_section_and_keeps_the_rest(tmp_path):
    target = tmp_path / "c.toml"
    target.write_text((ROOT / "config.toml").read_text())
    calibration = fit_accel_ellipsoid(readings(FACES + [(0.5, 0.4)], seed=3))
    write_calibration(target, calibration)
    config = load_config(target)
    np.testing.assert_allclose(config.estimator.calibration.accel_scale, calibration.scale, atol=1e-5)
    assert "# From `companiond calibrate accel`" in target.read_text()  # comments survive
    assert config.fc.backend == "emulated"


def test_write_calibration_appends_a_missing_section_and_refuses_to_break_a_file(tmp_path):
    target = tmp_path / "c.toml"
    target.write_text("[fc]\nbaud = 921600\n")
    calibration = fit_accel_ellipsoid(readings(FACES))
    write_calibration(target, calibration)
    assert load_config(target).estimator.calibration.accel_offset_g == pytest.approx(calibration.offset_g, abs=1e-5)
    target.write_text("[fc]\nbaud = 1\n")  # already invalid: the writer must not replace it
    with pytest.raises(ConfigError):
        write_calibration(target, calibration)
    assert target.read_text() == "[fc]\nbaud = 1\n"


def test_cli_fit_prints_the_toml_snippet_and_refuses_bad_input(tmp_path):
    good, bad = tmp_path / "good.csv", tmp_path / "bad.csv"
    write_samples(good, [tuple(r) for r in readings(FACES + [(0.5, 0.4)])])
    write_samples(bad, [tuple(r) for r in readings(FACES[:4])])
    ok = subprocess.run([sys.executable, "-m", "companiond", "calibrate", "accel", "--fit", str(good)],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "[estimator.calibration]" in ok.stdout and "residual RMS" in ok.stdout
    refused = subprocess.run([sys.executable, "-m", "companiond", "calibrate", "accel", "--fit", str(bad)],
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 65 and "refused: only 4 distinct orientations" in refused.stderr


@pytest.mark.slow
def test_cli_collects_live_from_the_emulated_fc_and_writes_the_config(tmp_path):
    config = tmp_path / "c.toml"
    text = (ROOT / "config.toml").read_text().replace('motion = "at-rest"', 'motion = "tumble"')
    text = text.replace('runtime_dir = "/tmp/companiond"', f'runtime_dir = "{tmp_path / "run"}"')
    config.write_text(text)
    result = subprocess.run([sys.executable, "-m", "companiond", "calibrate", "accel", "--config", str(config),
                             "--orientations", "6", "--out", str(tmp_path / "s.csv"), "--write", str(config),
                             "--timeout-s", "120"], capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "captured 6/6" in result.stdout
    calibration = load_config(config).estimator.calibration
    np.testing.assert_allclose(calibration.accel_scale, TABLE_I_SCALE, atol=2e-3)
    np.testing.assert_allclose(calibration.accel_offset_g, TABLE_I_OFFSET, atol=2e-3)
