"""Estimator kernels against the plain-NumPy reference and against filterpy, on seeded input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from filters import _kernels as k
from filters.estimator import Estimator, EstimatorSettings
from tests import reference_estimator as ref


def make_params(**overrides) -> np.ndarray:
    return Estimator(EstimatorSettings(**overrides))._params.copy()  # noqa: SLF001


def test_buffer_views_share_memory():
    estimator = Estimator()
    buf = estimator._buf  # noqa: SLF001
    assert np.shares_memory(buf, estimator._P) and np.shares_memory(buf, estimator._params)  # noqa: SLF001
    assert estimator._P.shape == (7, 7) and len(estimator._params) == k.PARAMS_SIZE  # noqa: SLF001
    assert len(buf) == k.BUFFER_SIZE


def random_state(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    est = np.zeros(k.EST_SIZE)
    est[k.E_ROLL], est[k.E_PITCH] = rng.uniform(-0.3, 0.3, 2)
    est[k.E_ATT_INIT] = 1.0
    est[k.E_X:k.E_X + 7] = rng.normal(0, 0.5, 7)
    est[k.E_X + 3] = rng.uniform(0.3, 2.5)
    est[k.E_N] = n
    est[k.E_GYRO_OFF:k.E_GYRO_OFF + 3] = rng.normal(0, 0.02, 3)
    est[k.E_ACC_OFF:k.E_ACC_OFF + 3] = rng.normal(0, 0.05, 3)
    k.store_rotation(est)
    M = rng.normal(0, 0.1, (7, 7))
    P = M @ M.T + np.eye(7) * 0.01
    return est, P


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("dt", [0.002, 0.02, 0.3])
def test_correction_and_complementary_filter_match_the_reference(seed, dt):
    rng = np.random.default_rng(seed)
    params = make_params()
    est, _ = random_state(rng, 4)
    accel = tuple(rng.normal([0, 0, -9.8], 1.0))
    gyro = tuple(rng.normal(0, 0.5, 3))
    k.correct_imu(est, params, *accel, *gyro)
    a_bar, w_bar = ref.correct_imu(params, accel, gyro, est[k.E_GYRO_OFF:k.E_GYRO_OFF + 3])
    np.testing.assert_allclose(est[k.E_F:k.E_F + 3], a_bar, rtol=1e-12)
    np.testing.assert_allclose(est[k.E_W:k.E_W + 3], w_bar, rtol=1e-12, atol=1e-15)
    roll, pitch = est[k.E_ROLL], est[k.E_PITCH]
    k.complementary_step(est, params, dt)
    trust = ref.accel_trust(a_bar, params[k.P_G], params[k.P_TRUST_LO], params[k.P_TRUST_HI])
    expected = ref.complementary(roll, pitch, a_bar, w_bar, trust * dt / (params[k.P_TAU] + dt), dt,
                                params[k.P_CORR_LIMIT])
    np.testing.assert_allclose([est[k.E_ROLL], est[k.E_PITCH], est[k.E_YAW_RATE]], expected, rtol=1e-10, atol=1e-13)


def test_the_accelerometer_is_trusted_less_as_the_specific_force_departs_from_g():
    params = make_params()
    g = params[k.P_G]
    weights = [ref.accel_trust(np.array([0.0, 0.0, -g * f]), g, params[k.P_TRUST_LO], params[k.P_TRUST_HI])
               for f in (1.0, 1.05, 1.15, 0.85, 1.3, 0.5)]
    assert weights == pytest.approx([1.0, 1.0, 0.5, 0.5, 0.0, 0.0])
    est, _ = random_state(np.random.default_rng(1), 4)
    for f, w in zip((1.0, 1.15, 1.3), weights[:1] + weights[2:3] + weights[4:5], strict=True):
        k.correct_imu(est, params, 0.0, 0.0, -g * f, 0.0, 0.0, 0.0)
        assert k.accel_trust(est, params) == pytest.approx(w)


@pytest.mark.parametrize("n", [4, 7])
@pytest.mark.parametrize("seed", range(5))
def test_predict_matches_the_reference(n, seed):
    rng = np.random.default_rng(100 + seed)
    params = make_params()
    est, P = random_state(rng, n)
    est[k.E_F:k.E_F + 3] = rng.normal([0, 0, -9.8], 1.0)
    dt = rng.uniform(0.001, 0.02)
    A, Bu, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
    k.transition(est, params, dt, A, Bu, Q, np.empty((3, 3)))
    A_ref, Bu_ref, Q_ref = ref.transition(n, est[k.E_ROLL], est[k.E_PITCH], est[k.E_F:k.E_F + 3],
                                          est[k.E_ACC_OFF:k.E_ACC_OFF + 3], params, dt)
    np.testing.assert_allclose(A, A_ref, atol=1e-15)
    np.testing.assert_allclose(Bu, Bu_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-12, atol=1e-20)
    x = est[k.E_X:k.E_X + n].copy()
    x_ref, P_ref = ref.predict(x, P[:n, :n].copy(), A_ref, Bu_ref, Q_ref)
    k.kf_predict(est[k.E_X:k.E_X + 7], P, n, A, Bu, Q, np.empty(n), np.empty((n, n)))
    np.testing.assert_allclose(est[k.E_X:k.E_X + n], x_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(P[:n, :n], P_ref, rtol=1e-11, atol=1e-14)


@pytest.mark.parametrize("n", [4, 7])
@pytest.mark.parametrize("seed", range(5))
def test_structured_predict_equals_the_generic_one(n, seed):
    rng = np.random.default_rng(300 + seed)
    estimator = Estimator()
    buf = estimator._buf  # noqa: SLF001
    est, P = random_state(rng, n)
    buf[k.B_EST:k.B_P] = est
    buf[k.B_P:k.B_PARAMS] = P.ravel()
    buf[k.E_F:k.E_F + 3] = rng.normal([0, 0, -9.8], 1.0)
    params = buf[k.B_PARAMS:k.B_SCRATCH]
    generic_est, generic_P = buf[k.B_EST:k.B_P].copy(), P.copy()
    A, Bu, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
    k.transition(generic_est, params, 0.004, A, Bu, Q, np.empty((3, 3)))
    k.kf_predict(generic_est[k.E_X:k.E_X + 7], generic_P, n, A, Bu, Q, np.empty(n), np.empty((n, n)))
    k.predict_in_place(buf, params, 0.004)
    np.testing.assert_allclose(buf[k.E_X:k.E_X + n], generic_est[k.E_X:k.E_X + n], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(buf[k.B_P:k.B_PARAMS].reshape(7, 7)[:n, :n], generic_P[:n, :n], rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize("n", [4, 7])
@pytest.mark.parametrize("seed", range(6))
def test_measurement_updates_match_the_reference(n, seed):
    rng = np.random.default_rng(200 + seed)
    est, P = random_state(rng, n)
    x0, P0 = est[k.E_X:k.E_X + n].copy(), P[:n, :n].copy()
    roll, pitch, d_hat = est[k.E_ROLL], est[k.E_PITCH], est[k.E_X + 3]
    kind = seed % 3
    if kind == 0:
        rx, ry = rng.normal(0, 0.5, 2)
        nis = k.flow_update(est, P, rx, ry, 0.05, 0.0)
        z, H, R = ref.flow_model(roll, pitch, d_hat, n, rx, ry, 0.05)
    elif kind == 1:
        range_m, age = rng.uniform(0.3, 2.5), rng.uniform(0.0, 0.1)
        nis = k.range_update(est, P, range_m, age, 0.01, 0.0)
        z, H, R = ref.range_model(roll, pitch, n, range_m, age, 0.01)
    else:
        nis = k.zero_velocity_update(est, P, 0.01, 0.08, 0.05)
        z, H, R = ref.zero_velocity_model(n, 0.01, 0.08, 0.05)
    x_ref, P_ref, nis_ref = ref.update(x0, P0, z, H, R, 0.0)
    assert nis == pytest.approx(nis_ref, rel=1e-9)
    np.testing.assert_allclose(est[k.E_X:k.E_X + n], x_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(P[:n, :n], P_ref, rtol=1e-9, atol=1e-12)


def test_gate_rejects_an_outlier_and_leaves_the_state_alone():
    rng = np.random.default_rng(3)
    est, P = random_state(rng, 4)
    est[k.E_X:k.E_X + 3] = 0.0
    P[:] = np.eye(7) * 1e-4
    before = est.copy(), P.copy()
    nis = k.flow_update(est, P, 3.0, 0.0, 0.05, 11.83)  # 3 m/s of flow while the filter is sure of 0
    assert nis < -11.83
    np.testing.assert_array_equal(est, before[0])
    np.testing.assert_array_equal(P, before[1])


def test_velocity_filter_agrees_with_filterpy_to_1e_9():
    filterpy = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(42)
    params = make_params()
    for n in (4, 7):
        est, P = random_state(rng, n)
        kf = filterpy.KalmanFilter(dim_x=n, dim_z=2, dim_u=1)
        kf.x = est[k.E_X:k.E_X + n].copy().reshape(n, 1)
        kf.P = P[:n, :n].copy()
        for step in range(300):
            est[k.E_F:k.E_F + 3] = rng.normal([0, 0, -9.8], 0.5)
            dt = 0.002
            A, Bu, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
            k.transition(est, params, dt, A, Bu, Q, np.empty((3, 3)))
            k.kf_predict(est[k.E_X:k.E_X + 7], P, n, A, Bu, Q, np.empty(n), np.empty((n, n)))
            kf.F, kf.Q, kf.B = A.copy(), Q.copy(), Bu.reshape(n, 1).copy()
            kf.predict(u=np.array([[1.0]]))
            if step % 10 == 0:
                rx, ry = rng.normal(0, 0.3, 2)
                z, H, R = ref.flow_model(est[k.E_ROLL], est[k.E_PITCH], est[k.E_X + 3], n, rx, ry, 0.05)
                k.flow_update(est, P, rx, ry, 0.05, 0.0)
                kf.update(z.reshape(2, 1), R=R, H=H)
            np.testing.assert_allclose(est[k.E_X:k.E_X + n], kf.x.ravel(), rtol=0, atol=1e-9)
            np.testing.assert_allclose(P[:n, :n], kf.P, rtol=0, atol=1e-9)


def test_gyro_window_learns_when_still_and_restarts_when_moved():
    params = make_params(gyro_average_s=0.2)  # 100 samples of 2 ms
    est = np.zeros(k.EST_SIZE)
    k.reset_gyro_window(est)
    rng = np.random.default_rng(0)
    offset = np.array([0.01, -0.02, 0.005])
    codes = []
    for i in range(150):
        g = offset + rng.normal(0, 0.001, 3)
        if i == 50:
            g = g + np.array([0.5, 0.0, 0.0])  # picked up and turned
        codes.append(k.gyro_window_step(est, params, 0.002, 0.0, 0.0, -9.8, *g))
    assert codes[50] == k.WINDOW_RESTARTED
    assert codes.count(k.WINDOW_COMPLETED) == 0 and est[k.E_GYRO_CAL] == 0.0  # 99 still samples since
    codes.append(k.gyro_window_step(est, params, 0.002, 0.0, 0.0, -9.8, *offset))
    assert codes[-1] == k.WINDOW_COMPLETED and est[k.E_GYRO_CAL] == 1.0
    np.testing.assert_allclose(est[k.E_GYRO_OFF:k.E_GYRO_OFF + 3], offset, atol=3e-4)


def test_cached_rotation_matches_the_frames_module():
    from filters.frames import R_h_from_q
    est = np.zeros(k.EST_SIZE)
    est[k.E_ROLL], est[k.E_PITCH] = 0.3, -0.2
    k.store_rotation(est)
    R = np.empty((3, 3))
    k.load_rotation(est, R)
    np.testing.assert_allclose(R, R_h_from_q(0.3, -0.2), atol=1e-15)


def test_invert_small_matches_numpy():
    rng = np.random.default_rng(5)
    for m in (1, 2, 3, 4):
        M = rng.normal(size=(m, m))
        S = M @ M.T + np.eye(m)
        out = np.empty((m, m))
        assert k.invert_small(S, m, out)
        np.testing.assert_allclose(out, np.linalg.inv(S), rtol=1e-10, atol=1e-12)
    assert not k.invert_small(np.zeros((2, 2)), 2, np.empty((2, 2)))


def test_complementary_filter_converges_to_a_static_tilt():
    estimator = Estimator(EstimatorSettings(accel_scale=(1, 1, 1), accel_offset_g=(0, 0, 0)))
    roll, pitch = math.radians(5.0), math.radians(-3.0)
    from filters.frames import gravity_specific_force_q
    f = tuple(gravity_specific_force_q(roll, pitch, 9.80665))
    for i in range(2000):
        estimator.imu(i * 0.002, 0.0, f, (0.0, 0.0, 0.0), motors_off=True)
    state = estimator.state()
    assert state.roll_rad == pytest.approx(roll, abs=1e-6) and state.pitch_rad == pytest.approx(pitch, abs=1e-6)
