"""Estimator accuracy on simulated flights and per-sample cost against filterpy, in one run.

Accuracy: the teleoperated profile (sim/trajectory.py, like the paper's Fig. 7) and a hover, flown
through the IMU, PX4Flow and sonar models with the estimator exactly as the daemon drives it;
errors against the ground truth over the flight phase. Keys without prefix are the teleoperated
flight, `hover_*` the hover. Speed: the median cost of one IMU sample (bias correction,
complementary filter, KF predict) plus the flow and sonar updates amortised at 50 Hz and 10 Hz,
against filterpy's KalmanFilter doing the KF part alone on the same schedule.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from filters.estimator import Estimator
from filters.frames import R_h_from_q
from sim import estimation_run, trajectory

TARGETS = {
    "velocity_error_std_x": ("<=", 0.02), "velocity_error_std_y": ("<=", 0.02),
    "velocity_error_mean_x_abs": ("<=", 0.005), "velocity_error_mean_y_abs": ("<=", 0.005),
    "attitude_error_rms_deg": ("<=", 1.0), "estimator_step_us": ("<=", 15.0), "estimator_vs_filterpy": (">=", 10.0),
}
TABLE_II = {"x": (0.0004, 0.0312), "y": (0.0018, 0.0231)}
SAMPLES = 5000
REPEATS = 7


def _accuracy() -> dict[str, float]:
    out = {}
    for prefix, truth in (("", trajectory.teleoperated()), ("hover_", trajectory.hover())):
        for key, value in estimation_run.accuracy(estimation_run.fly(truth, seed=1)).items():
            out[prefix + key] = value
    for axis in "xy":
        out[f"velocity_error_mean_{axis}_abs"] = abs(out[f"velocity_error_mean_{axis}"])
    return out


def _inputs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    accel = rng.normal([0.0, 0.0, -9.81], 0.3, (SAMPLES, 3))
    gyro = rng.normal(0.0, 0.05, (SAMPLES, 3))
    return accel, gyro


def _time_estimator(accel: np.ndarray, gyro: np.ndarray) -> float:
    estimator = Estimator()
    estimator.lift_off()
    accel_rows = [tuple(row) for row in accel]
    gyro_rows = [tuple(row) for row in gyro]
    started = time.perf_counter()
    for i in range(SAMPLES):
        t = i * 0.002
        estimator.imu(t, t, accel_rows[i], gyro_rows[i], False)
        if i % 10 == 0:
            estimator.flow(t, 0.01, -0.02, 200)
        if i % 50 == 0:
            estimator.sonar(t, t, 1.0)
    return (time.perf_counter() - started) / SAMPLES * 1e6


def _time_filterpy(accel: np.ndarray) -> float:
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=3)
    kf.x = np.array([[0.0], [0.0], [0.0], [1.0]])
    kf.P = np.eye(4) * 0.01
    Q = np.diag([(2.0 * 0.002) ** 2, (2.0 * 0.002) ** 2, (1.0 * 0.002) ** 2, (0.02 * 0.002) ** 2])
    R_flow, R_sonar = np.eye(2) * 0.05 ** 2, np.diag([0.01 ** 2, 0.14 ** 2])
    H_sonar = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0]])
    g = np.array([0.0, 0.0, 9.80665])
    dt = 0.002
    started = time.perf_counter()
    for i in range(SAMPLES):
        roll, pitch = 0.01, -0.02
        R = R_h_from_q(roll, pitch)
        F = np.eye(4)
        F[3, 2] = -dt
        B = np.zeros((4, 3))
        B[:3, :] = dt * R
        kf.predict(u=(accel[i] + R.T @ g).reshape(3, 1), B=B, F=F, Q=Q)
        if i % 10 == 0:
            H = np.zeros((2, 4))
            H[:, :3] = R.T[:2, :]
            kf.update(np.array([[0.01], [-0.02]]), R=R_flow, H=H)
        if i % 50 == 0:
            kf.update(np.array([[1.0], [0.0]]), R=R_sonar, H=H_sonar)
    return (time.perf_counter() - started) / SAMPLES * 1e6


def run() -> dict[str, float]:
    out = _accuracy()
    accel, gyro = _inputs(np.random.default_rng(0))
    _time_estimator(accel, gyro)  # compile (or load from cache) and warm
    ours, theirs = [], []
    for _ in range(REPEATS):
        ours.append(_time_estimator(accel, gyro))
        theirs.append(_time_filterpy(accel))
    out["estimator_step_us"] = statistics.median(ours)
    out["filterpy_step_us"] = statistics.median(theirs)
    out["estimator_vs_filterpy"] = out["filterpy_step_us"] / out["estimator_step_us"]
    return out


def table_ii(results: dict[str, float]) -> str:
    """The simulated errors next to the paper's Table II (which is against motion capture)."""
    lines = ["velocity error (m/s)   this run mean / std      paper Table II mean / std"]
    for axis in "xyz":
        mean, std = results[f"velocity_error_mean_{axis}"], results[f"velocity_error_std_{axis}"]
        paper = TABLE_II.get(axis)
        ref = f"{paper[0]:+.4f} / {paper[1]:.4f}" if paper else "       -"
        lines.append(f"  {axis}                    {mean:+.4f} / {std:.4f}          {ref}")
    lines.append(f"attitude RMS error: {results['attitude_error_rms_deg']:.2f} deg; "
                 f"hover std x/y: {results['hover_velocity_error_std_x']:.4f} / "
                 f"{results['hover_velocity_error_std_y']:.4f}")
    return "\n".join(lines)
