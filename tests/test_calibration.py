"""Accelerometer calibration: the fit, its refusals, the stillness guide, the config writer, the CLI."""

from __future__ import annotations

import io
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companiond import cli
from companiond.calibrate import (
    CollectionGuide,
    CollectionStalled,
    collection_config,
    read_samples,
    write_calibration,
    write_samples,
)
from companiond.config import EX_CONFIG
from companiond.config_files import ConfigError, load_config, parse_config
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


def _readme_calibrate_commands() -> tuple[list[str], list[str]]:
    """The README's `cp` line and `calibrate accel` line, as argument lists (the test runs what it says)."""
    lines = [line.split("#")[0].split() for line in (ROOT / "README.md").read_text().splitlines()]
    copy = next(line for line in lines if line[:2] == ["cp", "config.toml"])
    calibrate = next(line for line in lines if line[:3] == [".venv/bin/companiond", "calibrate", "accel"])
    return copy, calibrate


@pytest.mark.slow
def test_the_readme_calibration_works_as_written_on_the_shipped_config(tmp_path):
    """Emulated FC with emulator.motion = "at-rest": the tumble is used, 7 orientations in well under a minute."""
    copy, calibrate = _readme_calibrate_commands()
    assert copy[2] != "config.toml" and copy[2] in calibrate[calibrate.index("--write") + 1:]  # never the shipped file
    shipped = (ROOT / "config.toml").read_text()
    assert 'motion = "at-rest"' in shipped and 'backend = "emulated"' in shipped
    # The copy as the README makes it; only the runtime directory moves, so parallel runs do not collide.
    (tmp_path / copy[2]).write_text(shipped.replace('runtime_dir = "/tmp/companiond"',
                                                    f'runtime_dir = "{tmp_path / "run"}"'))
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "companiond", *calibrate[1:]], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    elapsed_s = time.monotonic() - started
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count('the emulator runs motion "tumble"') == 1
    assert "captured 7/7" in result.stdout and "no new orientation" not in result.stdout
    assert elapsed_s < 60.0
    written = load_config(tmp_path / copy[2])
    np.testing.assert_allclose(written.estimator.calibration.accel_scale, TABLE_I_SCALE, atol=2e-3)
    np.testing.assert_allclose(written.estimator.calibration.accel_offset_g, TABLE_I_OFFSET, atol=2e-3)
    assert written.emulator.motion == "at-rest"  # the run used the tumble; the file keeps its motion
    assert (ROOT / "config.toml").read_text() == shipped


def test_write_target_must_exist_before_anything_is_collected(tmp_path, capsys):
    code = cli.main(["calibrate", "accel", "--config", str(ROOT / "config.toml"), "--write",
                     str(tmp_path / "missing.toml")])
    err = capsys.readouterr().err
    assert code == 2 and "no such file" in err and "cp config.toml" in err


def test_an_unusable_runtime_dir_stops_a_live_collection_with_exit_78(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    config = tmp_path / "c.toml"
    config.write_text((ROOT / "config.toml").read_text().replace('runtime_dir = "/tmp/companiond"',
                                                                 f'runtime_dir = "{blocker}"'))
    assert cli.main(["calibrate", "accel", "--config", str(config)]) == EX_CONFIG
    assert "daemon.runtime_dir: " in capsys.readouterr().err


def test_emulated_fc_collects_with_the_tumble_and_says_so_once():
    shipped = load_config(ROOT / "config.toml")
    out = io.StringIO()
    used = collection_config(shipped, out)
    assert used.emulator.motion == "tumble" and used.px4flow.backend == "disabled"
    assert out.getvalue().count("\n") == 1 and '"tumble"' in out.getvalue() and '"at-rest"' in out.getvalue()
    assert shipped.emulator.motion == "at-rest"  # frozen: the loaded configuration is unchanged
    out = io.StringIO()
    assert collection_config(used, out) == used and out.getvalue() == ""  # already tumbling: nothing to say
    serial = parse_config({"fc": {"backend": "serial"}})
    assert collection_config(serial, out) == serial and out.getvalue() == ""  # a real vehicle is turned by hand


RATE_HZ = 100


def _guide(final: bool = False) -> tuple[CollectionGuide, io.StringIO]:
    out = io.StringIO()
    return CollectionGuide(StillnessCollector(window=RATE_HZ), 7, out, start_s=0.0, still_s=1.0, stall_s=15.0,
                           final_on_stall=final), out


def _feed(guide: CollectionGuide, accel_g: tuple[float, float, float], seconds: float, t0_s: float,
          gyro_radps: float = 0.0) -> float:
    """Feed `seconds` of samples at RATE_HZ starting at t0_s; the time after the last one."""
    n = round(seconds * RATE_HZ)
    for i in range(n):
        wobble = gyro_radps * (1 if i % 2 else -1)
        guide.add(accel_g, (wobble, 0.0, 0.0), t0_s + i / RATE_HZ)
    return t0_s + n / RATE_HZ


def test_guide_says_why_when_held_still_where_it_was_captured():
    guide, out = _guide()
    t = _feed(guide, (0.0, 0.0, -1.0), 20.0, 0.0)  # captured at 1 s, then left level
    text = out.getvalue()
    assert "captured 1/7" in text and text.count("no new orientation") == 1
    assert "held still in an orientation captured already: turn it upside down" in text
    _feed(guide, (0.0, 0.0, -1.0), 15.0, t)  # said again after another 15 s, not on every sample
    assert out.getvalue().count("no new orientation") == 2


def test_guide_says_why_when_the_vehicle_never_keeps_still():
    guide, out = _guide()
    _feed(guide, (0.0, 0.0, -1.0), 16.0, 0.0, gyro_radps=0.2)
    text = out.getvalue()
    assert "captured 1/7" not in text
    assert "no new orientation for 15 s (0/7 captured): the vehicle is not still: put it down level" in text


def test_guide_on_an_emulated_vehicle_gives_up_at_the_first_stall():
    guide, _ = _guide(final=True)
    t = _feed(guide, (0.0, 0.0, -1.0), 2.0, 0.0)
    t = _feed(guide, (0.0, 0.0, 1.0), 2.0, t)  # two faces, then the emulated tumble ends
    with pytest.raises(CollectionStalled, match="after 2 of 7 .* at most 2 with --orientations"):
        _feed(guide, (0.0, 0.0, 1.0), 20.0, t)


def test_guide_finishes_when_every_orientation_is_captured():
    guide, out = _guide()
    t = 0.0
    done = False
    for accel in [(0, 0, -1), (0, 0, 1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0.6, 0.6, -0.53)]:
        for _ in range(2 * RATE_HZ):
            done = guide.add(tuple(float(v) for v in accel), (0.0, 0.0, 0.0), t)  # type: ignore[arg-type]
            t += 1 / RATE_HZ
            if done:
                break
    assert done and "captured 7/7" in out.getvalue() and "no new orientation" not in out.getvalue()
