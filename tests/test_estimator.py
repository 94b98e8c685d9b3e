"""Estimator behaviour: bias learning, hand-over at lift-off, gating, staleness, simulated accuracy."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from filters.estimator import Estimator, EstimatorSettings
from filters.frames import gravity_specific_force_q
from sim import estimation_run, trajectory

G = 9.80665
IDEAL = EstimatorSettings(accel_scale=(1.0, 1.0, 1.0), accel_offset_g=(0.0, 0.0, 0.0))


def feed(estimator: Estimator, start: int, count: int, accel, gyro, motors_off: bool, rng=None,
         flow_every: int = 0, sonar_m: float | None = None):
    for i in range(start, start + count):
        a = np.asarray(accel) + (rng.normal(0, 0.05, 3) if rng is not None else 0.0)
        g = np.asarray(gyro) + (rng.normal(0, 0.001, 3) if rng is not None else 0.0)
        estimator.imu(i * 0.002, i * 0.002, tuple(a), tuple(g), motors_off)
        if flow_every and i % flow_every == 0:
            estimator.flow(i * 0.002, 0.0, 0.0, 200)
        if sonar_m is not None and i % 50 == 0:
            estimator.sonar(i * 0.002, i * 0.002, sonar_m)
    return start + count


def test_on_ground_learns_the_vertical_offset_and_keeps_it_after_lift_off():
    rng = np.random.default_rng(1)
    estimator = Estimator(IDEAL)
    still = (0.0, 0.0, -G + 0.08)  # 8 mg of offset the calibration missed
    i = feed(estimator, 0, 2500, still, (0.0, 0.0, 0.0), motors_off=True, rng=rng)
    learned = estimator.state().accel_offset_q_mps2
    assert learned[2] == pytest.approx(0.08, abs=0.01)
    assert estimator.health(i * 0.002).accel_offsets_learned
    estimator.lift_off()
    assert not estimator.on_ground and estimator.state().accel_offset_q_mps2 == learned
    # Hover on the same biased reading: the kept offset means no vertical drift.
    i = feed(estimator, i, 1000, still, (0.0, 0.0, 0.0), motors_off=False, rng=rng, flow_every=10, sonar_m=0.08 + 1e-9)
    assert abs(estimator.state().velocity_h_mps[2]) < 0.02
    estimator.touch_down()
    assert estimator.on_ground and estimator.state().accel_offset_q_mps2 == pytest.approx(learned)


def test_without_offset_learning_the_same_reading_drifts():
    """The counterfactual of the test above: frozen at zero, the 8 mg offset integrates."""
    estimator = Estimator(IDEAL)
    estimator.lift_off()
    feed(estimator, 0, 1000, (0.0, 0.0, -G + 0.08), (0.0, 0.0, 0.0), motors_off=False)
    assert estimator.state().velocity_h_mps[2] > 0.1  # less lift than gravity: reads as sinking


def test_gyro_offset_is_averaged_on_the_ground_with_motors_off_only():
    rng = np.random.default_rng(2)
    settings = dataclasses.replace(IDEAL, gyro_average_s=0.5)
    offset = (0.01, -0.02, 0.004)
    estimator = Estimator(settings)
    feed(estimator, 0, 600, (0.0, 0.0, -G), offset, motors_off=False, rng=rng)
    assert not estimator.health(1.2).gyro_calibrated  # motors on: never learns
    feed(estimator, 600, 300, (0.0, 0.0, -G), offset, motors_off=True, rng=rng)
    assert estimator.health(1.8).gyro_calibrated
    np.testing.assert_allclose(estimator.state().gyro_offset_q_radps, offset, atol=3e-4)


def test_gyro_average_restarts_when_the_vehicle_is_moved():
    settings = dataclasses.replace(IDEAL, gyro_average_s=0.5)
    estimator = Estimator(settings)
    i = feed(estimator, 0, 200, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    i = feed(estimator, i, 20, (0.0, 0.0, -G), (0.0, 0.3, 0.0), motors_off=True)  # tilted by hand
    i = feed(estimator, i, 200, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    health = estimator.health(i * 0.002)
    assert not health.gyro_calibrated and health.gyro_window_restarts >= 1
    assert estimator.state().gyro_offset_q_radps == (0.0, 0.0, 0.0)  # nothing learned while moving


def test_gating_rejects_a_flow_outlier():
    estimator = Estimator(IDEAL)
    i = feed(estimator, 0, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    estimator.lift_off()
    i = feed(estimator, i, 500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=0.08 + 1e-9)
    assert not estimator.flow(i * 0.002, 5.0, 0.0, 200)  # 5 m/s per metre: a reflection, not motion
    health = estimator.health(i * 0.002)
    assert health.flow_rejected == 1 and health.flow_accepted >= 49
    assert abs(estimator.state().velocity_h_mps[0]) < 0.01


def test_invalid_flow_and_sonar_are_counted_not_used():
    estimator = Estimator(IDEAL)
    estimator.lift_off()
    assert not estimator.flow(0.0, 0.1, 0.1, 0)  # quality 0
    assert not estimator.flow(0.0, math.nan, 0.1, 200)
    assert not estimator.sonar(0.0, 0.0, 0.0)  # PX4Flow's "no reading"
    assert not estimator.sonar(0.1, 0.1, 7.0)  # beyond the accepted window
    health = estimator.health(0.1)
    assert health.flow_invalid == 2 and health.range_invalid == 2 and health.flow_accepted == 0


def test_stale_inputs_flip_health():
    estimator = Estimator(IDEAL)
    i = feed(estimator, 0, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    now = i * 0.002
    assert estimator.health(now).ok  # on the ground flow is not expected
    estimator.lift_off()
    i = feed(estimator, i, 100, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10)
    now = i * 0.002
    assert not estimator.health(now).flow_stale
    assert estimator.health(now + 1.0).flow_stale and estimator.health(now + 1.0).imu_stale
    assert not estimator.health(now + 1.0).ok


def test_non_finite_imu_is_rejected_and_counted():
    estimator = Estimator(IDEAL)
    estimator.imu(0.0, 0.0, (math.nan, 0.0, -G), (0.0, 0.0, 0.0), True)
    assert estimator.health(0.0).imu_gaps == 1
    assert all(math.isfinite(v) for v in estimator.state().velocity_h_mps)


def test_tilted_static_vehicle_reports_its_tilt_and_no_velocity():
    estimator = Estimator(IDEAL)
    f = tuple(gravity_specific_force_q(math.radians(4), math.radians(-2), G))
    feed(estimator, 0, 1500, f, (0.0, 0.0, 0.0), motors_off=True)
    state = estimator.state()
    assert math.degrees(state.roll_rad) == pytest.approx(4.0, abs=0.01)
    assert np.allclose(state.velocity_h_mps, 0.0, atol=1e-3)


@pytest.mark.parametrize("profile", ["hover", "teleoperated"])
def test_simulated_flight_accuracy(profile):
    truth = getattr(trajectory, profile)()
    accuracy = estimation_run.accuracy(estimation_run.fly(truth, seed=4))
    for axis in "xy":
        assert accuracy[f"velocity_error_std_{axis}"] < 0.02
        assert abs(accuracy[f"velocity_error_mean_{axis}"]) < 0.005
    assert abs(accuracy["velocity_error_mean_z"]) < 0.01 and accuracy["velocity_error_std_z"] < 0.02
    assert accuracy["attitude_error_rms_deg"] < 1.0


def test_a_filter_that_drifted_away_reacquires_the_flow():
    estimator = Estimator(IDEAL)
    i = feed(estimator, 0, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    estimator.lift_off()
    i = feed(estimator, i, 500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=0.08 + 1e-9)
    from filters import _kernels as k
    estimator._est[k.E_X] = 1.5  # noqa: SLF001 - an error the gate would lock in
    i = feed(estimator, i, 1000, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=0.08 + 1e-9)
    health = estimator.health(i * 0.002)
    assert health.flow_reacquisitions >= 1
    assert abs(estimator.state().velocity_h_mps[0]) < 0.05


def test_a_long_imu_gap_lets_the_flow_re_anchor_the_velocity():
    estimator = Estimator(IDEAL)
    i = feed(estimator, 0, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    estimator.lift_off()
    i = feed(estimator, i, 500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=0.08 + 1e-9)
    from filters import _kernels as k
    estimator._est[k.E_X] = 0.8  # noqa: SLF001 - what a stalled link leaves behind
    i += 1000  # 2 s without a sample
    i = feed(estimator, i, 100, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=0.08 + 1e-9)
    health = estimator.health(i * 0.002)
    assert health.gap_resets == 1 and health.flow_rejected == 0
    assert abs(estimator.state().velocity_h_mps[0]) < 0.05


def test_a_batch_of_imu_samples_is_exactly_as_many_single_calls():
    rng = np.random.default_rng(3)
    n = 1500
    t = np.arange(n) * 0.004 + 0.5
    t[700:] += 0.3  # a gap inside the batch
    accel = np.tile([0.3, -0.2, -G], (n, 1)) + rng.normal(0, 0.2, (n, 3))
    gyro = rng.normal(0, 0.05, (n, 3))
    batched, single = Estimator(), Estimator()
    for est in (batched, single):
        est.lift_off()
    out = batched.imu_batch(t, accel, gyro, motors_off=False)
    for i in range(n):
        single.imu(t[i], t[i], tuple(accel[i]), tuple(gyro[i]), motors_off=False)
    assert batched.state() == single.state()
    assert out.roll_rad[-1] == single.state().roll_rad and out.velocity_h_mps.shape == (n, 3)
    with pytest.raises(ValueError, match="imu_batch needs"):
        batched.imu_batch(t, accel[:10], gyro, motors_off=False)


def tilted_still(roll_rad: float) -> tuple[float, float, float]:
    """The specific force (Q) of a vehicle at rest at this roll."""
    return (0.0, -G * math.sin(roll_rad), -G * math.cos(roll_rad))


@pytest.mark.parametrize("rate_hz", [30.0, 50.0, 190.0, 500.0])
def test_the_attitude_time_constant_is_in_seconds_at_any_imu_rate(rate_hz):
    # In flight, the estimate starts 0.5 degrees off the accelerometer's tilt (within the correction
    # limit): after one time constant e^-1 of it is left, whatever the rate.
    settings = dataclasses.replace(IDEAL, imu_rate_hz=rate_hz)
    estimator = Estimator(settings)
    truth = math.radians(3.0)
    estimator.imu(0.0, 0.0, tilted_still(truth - math.radians(0.5)), (0.0, 0.0, 0.0), motors_off=False)
    estimator.lift_off()
    n = round(settings.time_constant_s * rate_hz)
    for i in range(1, n + 1):
        estimator.imu(i / rate_hz, i / rate_hz, tilted_still(truth), (0.0, 0.0, 0.0), motors_off=False)
    left = (truth - estimator.state().roll_rad) / math.radians(0.5)
    assert left == pytest.approx(math.exp(-1.0), abs=0.03)
    assert estimator.health(n / rate_hz).imu_gaps == 0


@pytest.mark.parametrize("gap_s", [0.02, 0.1, 0.5, 1.0])
def test_a_rotation_through_an_imu_gap_is_kept(gap_s):
    # Rolling at 0.5 rad/s, the link drops samples for gap_s: the step across the gap integrates the
    # rotation whole (before, it was cut to 20 ms: 0.5 rad/s x 1 s lost 28 degrees, recovered only
    # by the accelerometer over seconds).
    estimator = Estimator(IDEAL)
    estimator.lift_off()
    rate, dt = 0.5, 0.002
    t = 0.0
    for _ in range(250):
        estimator.imu(t, t, tilted_still(rate * t), (rate, 0.0, 0.0), motors_off=False)
        t += dt
    t += gap_s - dt
    estimator.imu(t, t, tilted_still(rate * t), (rate, 0.0, 0.0), motors_off=False)
    assert math.degrees(estimator.state().roll_rad - rate * t) == pytest.approx(0.0, abs=0.05)
    health = estimator.health(t)
    assert health.imu_gaps == 1 and health.gap_resets == (1 if gap_s > 0.25 else 0)
    assert health.longest_imu_gap_s == pytest.approx(gap_s)


def test_a_gap_longer_than_max_dt_is_integrated_as_max_dt_and_a_repeated_time_stamp_not_at_all():
    estimator = Estimator(IDEAL)
    estimator.lift_off()
    estimator.imu(0.0, 0.0, tilted_still(0.0), (0.2, 0.0, 0.0), motors_off=False)
    estimator.imu(3.0, 3.0, tilted_still(0.0), (0.2, 0.0, 0.0), motors_off=False)  # 3 s, max_dt 1 s
    # 0.2 rad of roll over the first max_dt_s, less the accelerometer's (level) pull of that one step
    assert 0.18 < estimator.state().roll_rad <= 0.2 * IDEAL.max_dt_s
    before = estimator.state().roll_rad
    estimator.imu(3.0, 3.0, tilted_still(0.0), (0.2, 0.0, 0.0), motors_off=False)  # repeated
    assert estimator.state().roll_rad == before and estimator.health(3.0).imu_gaps == 2


def test_a_short_acceleration_moves_the_attitude_little():
    # A hand carrying the board accelerates it 1.5 m/s^2 sideways for 1 s: the accelerometer's tilt is
    # 8.7 degrees off gravity for that second. The correction acts on at most correction_limit_deg of
    # that difference, so the estimate moves by less than limit x 1 s / tau.
    estimator = Estimator(IDEAL)
    estimator.lift_off()
    still = tilted_still(0.0)
    shaken = (0.0, -1.5, -G)
    t = 0.0
    for i in range(1000):
        estimator.imu(t, t, still if not 250 <= i < 750 else shaken, (0.0, 0.0, 0.0), motors_off=False)
        t += 0.002
        if i == 749:
            worst = abs(math.degrees(estimator.state().roll_rad))
    # (+0.03: the slow gyro-offset integral takes a little of that second for an offset)
    assert worst < IDEAL.correction_limit_deg * 1.0 / IDEAL.time_constant_s + 0.03
    assert worst > 0.3  # and it is not ignored outright: a lasting tilt is corrected


def flying(settings: EstimatorSettings = IDEAL, height_m: float = 1.0) -> tuple[Estimator, float]:
    """An estimator in its flight form, level and still at height_m (sonar-anchored); returns it and the time."""
    estimator = Estimator(settings)
    i = feed(estimator, 0, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=True)
    estimator.lift_off()
    i = feed(estimator, i, 1000, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, flow_every=10, sonar_m=height_m)
    return estimator, i * 0.002


def test_a_run_of_refused_flow_is_a_divergence_the_health_sees():
    estimator, t = flying()
    assert not estimator.health(t).diverged
    for j in range(100):  # 2 m/s of flow the filter is sure is not there, and the re-inflation undone each time
        estimator._P[0, 0] = estimator._P[1, 1] = 1e-6  # noqa: SLF001
        estimator.flow(t + j * 0.02, 2.0, 0.0, 255)
    health = estimator.health(t + 2.0)
    assert health.diverged and "innovations" in health.divergence_reason and health.flow_rejected >= 100


def test_without_a_gate_the_innovations_still_count():
    # Clipping at twice a disabled gate (0) made every NIS 0: divergence could never be seen.
    estimator, t = flying(dataclasses.replace(IDEAL, flow_gate_chi2=0.0))
    for j in range(50):
        estimator._P[0, 0] = estimator._P[1, 1] = 1e-6  # noqa: SLF001
        estimator.flow(t + j * 0.02, 1.0, 0.0, 255)
    assert estimator.health(t + 1.0).flow_nis > IDEAL.divergence_nis and estimator.health(t + 1.0).diverged


def test_a_touchdown_the_imu_did_not_register_is_seen_below_the_floor():
    # On the floor, the filter believing it descends at 0.7 m/s: the sonar reads the landed 8 cm (below
    # its window: invalid), the distance runs down through the floor.
    estimator, t = flying()
    estimator._est[4 + 2] = 0.7  # noqa: SLF001 - v_z (H z-down), the error the IMU never corrected
    i = round(t / 0.002)
    i = feed(estimator, i, 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, sonar_m=0.08)
    health = estimator.health(i * 0.002)
    assert estimator.state().ground_distance_m < 0.0
    assert health.diverged and "below the floor" in health.divergence_reason


def test_persistent_sonar_disagreement_re_anchors_the_distance():
    estimator, t = flying()
    estimator._est[4 + 3] = 2.5  # noqa: SLF001 - the distance 1.5 m off, covariance sure of it
    estimator._P[3, 3] = 1e-6  # noqa: SLF001
    i = feed(estimator, round(t / 0.002), 1500, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False, sonar_m=1.0)
    health = estimator.health(i * 0.002)
    assert health.range_reacquisitions >= 1
    assert estimator.state().ground_distance_m == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("age_s", [0.0195, 0.087])
def test_an_old_sonar_reading_is_applied_at_its_own_time(age_s):
    # Climbing and descending at up to 0.38 m/s over a clean IMU; the sonar (4 mm noise, 10 Hz)
    # reports a distance taken age_s before it arrives. Applied as current, the distance error was
    # 0.048 m (19.5 ms) and 0.093 m (87 ms) standard deviation.
    rng = np.random.default_rng(5)
    estimator, t0 = flying(height_m=1.0)
    amplitude, omega = 0.3, 2 * math.pi * 0.2

    def height(t):
        return 1.0 + amplitude * math.sin(omega * (t - t0))
    errors, vz_errors = [], []
    i0 = round(t0 / 0.002)
    for i in range(i0, i0 + 10000):
        t = i * 0.002
        a_up = -amplitude * omega ** 2 * math.sin(omega * (t - t0))
        estimator.imu(t, t, (0.0, 0.0, -G - a_up), (0.0, 0.0, 0.0), motors_off=False)
        if i % 10 == 0:
            estimator.flow(t, 0.0, 0.0, 255)
        if i % 50 == 0:
            estimator.sonar(t - age_s, t, height(t - age_s) + rng.normal(0.0, 0.004))
        if i > i0 + 2500:
            state = estimator.state()
            errors.append(state.ground_distance_m - height(t))
            vz_errors.append(state.velocity_h_mps[2] + amplitude * omega * math.cos(omega * (t - t0)))
    assert np.std(errors) < 0.01 and abs(np.mean(errors)) < 0.01
    assert np.std(vz_errors) < 0.02


def test_the_sonar_does_not_spoil_the_vertical_velocity_of_a_clean_imu():
    # Hovering on a clean IMU: without sonar v_z is nearly perfect; the sonar's 4 mm of noise must not
    # make it much worse (with a rate differenced from the same readings, and the distance noise
    # counted twice, it was 0.0055 m/s here and 0.045 on a simulated PX4 flight).
    rng = np.random.default_rng(6)
    estimator, t0 = flying(height_m=1.0)
    i0 = round(t0 / 0.002)
    vz = []
    for i in range(i0, i0 + 10000):
        t = i * 0.002
        estimator.imu(t, t, (0.0, 0.0, -G), (0.0, 0.0, 0.0), motors_off=False)
        if i % 10 == 0:
            estimator.flow(t, 0.0, 0.0, 255)
        if i % 50 == 0:
            estimator.sonar(t, t, 1.0 + rng.normal(0.0, 0.004))
        if i > i0 + 2500:
            vz.append(estimator.state().velocity_h_mps[2])
    assert np.std(vz) < 0.004


def test_flow_noise_grows_with_the_range_and_falls_with_the_quality():
    near, _ = flying(height_m=0.5)
    far, t = flying(height_m=2.5)
    assert far.flow_sigma_mps(255) > 2.0 * near.flow_sigma_mps(255)
    assert far.flow_sigma_mps(64) == pytest.approx(2.0 * far.flow_sigma_mps(255), rel=0.01)
    # Good flow at 2.5 m (0.05 rad/s of noise, 0.125 m/s): a fixed 0.05 m/s gated a share of it out.
    rng = np.random.default_rng(7)
    accepted = sum(far.flow(t + j * 0.02, *rng.normal(0.0, 0.05, 2), 255) for j in range(500))
    assert accepted >= 495


def test_a_gyro_offset_never_learned_on_the_ground_is_learned_slowly_in_flight():
    # Started armed (a restart in flight): no ground window ever runs. Level and still, with 0.01 rad/s
    # of x-gyro offset: without the integral term the roll settles offset x tau = 0.76 degrees off.
    def final_roll_deg(settings: EstimatorSettings) -> tuple[float, float]:
        estimator = Estimator(settings)
        estimator.lift_off()
        for i in range(100000):  # 200 s at 500 Hz: five times the offset's time constant
            estimator.imu(i * 0.002, i * 0.002, (0.0, 0.0, -G), (0.01, 0.0, 0.0), motors_off=False)
        state = estimator.state()
        return math.degrees(state.roll_rad), state.gyro_offset_q_radps[0]
    without, _ = final_roll_deg(dataclasses.replace(IDEAL, gyro_bias_time_constant_s=0.0))
    assert without == pytest.approx(math.degrees(0.01 * IDEAL.time_constant_s), rel=0.05)
    roll_deg, offset = final_roll_deg(IDEAL)
    assert abs(roll_deg) < 0.05 and offset == pytest.approx(0.01, rel=0.05)
