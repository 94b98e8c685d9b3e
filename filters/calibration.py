"""Accelerometer calibration: collect static orientations, fit model (3) by ellipsoid fitting.

Model (3) without noise: a~ = b_as * a + b_ao per axis, with |a| = 1 g when the sensor is still, so
the still readings lie on an axis-aligned ellipsoid with centre b_ao and semi-axes b_as. The fit
(after Bektas 2015, the paper's [19]) starts from the linear least-squares solution of
A x^2 + B y^2 + C z^2 + D x + E y + F z = 1 and refines it with Levenberg-Marquardt on the
orthogonal distances of the points to the ellipsoid. Everything is in units of g.

`StillnessCollector` is the sans-IO half of `companiond calibrate accel`: IMU samples in, events
out (still, captured, repeated orientation, moving), so the guide can be tested without a board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class CalibrationError(ValueError):
    """The samples cannot give a trustworthy calibration; the message says what to do."""


@dataclass(frozen=True, slots=True)
class AccelCalibration:
    scale: tuple[float, float, float]
    """b_as, dimensionless."""
    offset_g: tuple[float, float, float]
    """b_ao, in g."""
    residual_rms_g: float
    """RMS of the orthogonal distances of the samples to the fitted ellipsoid."""
    orientations: int
    """Distinct orientations among the samples."""
    condition: float
    """Condition number of the final Gauss-Newton normal matrix."""

    def toml(self) -> str:
        return ("[estimator.calibration]\n"
                f"accel_scale = [{', '.join(f'{v:.5f}' for v in self.scale)}]\n"
                f"accel_offset_g = [{', '.join(f'{v:.5f}' for v in self.offset_g)}]\n")


def distinct_orientations(samples_g: np.ndarray, separation_deg: float = 30.0) -> int:
    """How many sample directions lie at least `separation_deg` from every one counted before."""
    directions = samples_g / np.linalg.norm(samples_g, axis=1, keepdims=True)
    kept: list[np.ndarray] = []
    cos_limit = math.cos(math.radians(separation_deg))
    for d in directions:
        if all(float(d @ k) < cos_limit for k in kept):
            kept.append(d)
    return len(kept)


def _orthogonal_distances(points: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Signed distance of each point to the ellipsoid sum(((x - c) / a)^2) = 1 (outside positive).

    The nearest point is x_k = p_k a_k^2 / (a_k^2 + t) with t the root of
    sum((p_k a_k / (a_k^2 + t))^2) = 1, found by Newton's method from t = 0.
    """
    p = points - centre
    a2 = axes ** 2
    t = np.zeros(len(p))
    for _ in range(30):
        denominator = a2 + t[:, None]
        terms = (p * axes / denominator) ** 2
        f = terms.sum(axis=1) - 1.0
        df = -2.0 * (terms / denominator).sum(axis=1)
        step = f / df
        t -= step
        if np.max(np.abs(step)) < 1e-15:
            break
    nearest = p * a2 / (a2 + t[:, None])
    return np.sign(t) * np.linalg.norm(p - nearest, axis=1)


def _linear_fit(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = samples.T
    design = np.column_stack([x * x, y * y, z * z, x, y, z])
    coefficients, *_ = np.linalg.lstsq(design, np.ones(len(samples)), rcond=None)
    quad, lin = coefficients[:3], coefficients[3:]
    if np.any(quad <= 0):
        raise CalibrationError("the samples do not describe an ellipsoid: collect more, widely spread orientations")
    centre = -lin / (2.0 * quad)
    gain = 1.0 + np.sum(quad * centre ** 2)
    return centre, np.sqrt(gain / quad)


def _vector3(v: np.ndarray) -> tuple[float, float, float]:
    """A length-3 array as a tuple of three Python floats."""
    return float(v[0]), float(v[1]), float(v[2])


def fit_accel_ellipsoid(samples_g: np.ndarray, min_orientations: int = 6,
                        scale_bounds: tuple[float, float] = (0.9, 1.1), max_offset_g: float = 0.2,
                        max_condition: float = 1e6) -> AccelCalibration:
    """Fit scale and offset per axis; CalibrationError for input that cannot be trusted."""
    samples = np.asarray(samples_g, dtype=float)
    if samples.ndim != 2 or samples.shape[1] != 3 or not np.all(np.isfinite(samples)):
        raise CalibrationError("samples must be an N x 3 array of finite readings in g")
    orientations = distinct_orientations(samples)
    if orientations < min_orientations:
        raise CalibrationError(f"only {orientations} distinct orientations (at least {min_orientations} needed, "
                               "30 degrees apart): turn the vehicle onto each face")
    directions = samples / np.linalg.norm(samples, axis=1, keepdims=True)
    if (np.min(np.abs(directions).max(axis=0)) < 0.7 or np.min(directions.max(axis=0)) < 0.7
            or np.max(directions.min(axis=0)) > -0.7):
        raise CalibrationError("orientations are not widely spread: each axis must point both up and down once")
    centre, axes = _linear_fit(samples)
    params = np.concatenate([centre, axes])
    damping = 1e-3
    cost = float(np.sum(_orthogonal_distances(samples, params[:3], params[3:]) ** 2))
    normal = np.eye(6)
    for _ in range(100):
        residual = _orthogonal_distances(samples, params[:3], params[3:])
        jacobian = np.empty((len(samples), 6))
        for j in range(6):
            h = 1e-7 * max(1.0, abs(params[j]))
            bumped = params.copy()
            bumped[j] += h
            jacobian[:, j] = (_orthogonal_distances(samples, bumped[:3], bumped[3:]) - residual) / h
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ residual
        step = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), -gradient)
        candidate = params + step
        candidate_cost = float(np.sum(_orthogonal_distances(samples, candidate[:3], candidate[3:]) ** 2))
        if candidate_cost < cost:
            params, cost, damping = candidate, candidate_cost, max(damping / 10.0, 1e-12)
            if np.max(np.abs(step)) < 1e-12:
                break
        else:
            damping *= 10.0
            if damping > 1e8:
                break
    condition = float(np.linalg.cond(normal))
    if not math.isfinite(condition) or condition > max_condition:
        raise CalibrationError(f"ill-conditioned fit (condition number {condition:.3g}): collect more orientations")
    offset, scale = params[:3], params[3:]
    low, high = scale_bounds
    if np.any(scale < low) or np.any(scale > high):
        raise CalibrationError(f"fitted scale {np.round(scale, 4).tolist()} is outside {low}-{high}: "
                               "is the accelerometer range or the unit (g) right?")
    if np.any(np.abs(offset) > max_offset_g):
        raise CalibrationError(f"fitted offset {np.round(offset, 4).tolist()} g exceeds {max_offset_g} g")
    rms = float(math.sqrt(cost / len(samples)))
    return AccelCalibration(_vector3(scale), _vector3(offset), rms, orientations, condition)


@dataclass(frozen=True, slots=True)
class CollectorEvent:
    kind: str
    """"moving", "still", "captured", "repeated"."""
    mean_g: tuple[float, float, float] | None = None
    captured: int = 0


class StillnessCollector:
    """Captures the mean accelerometer reading of each still, new orientation.

    Still: over `window` consecutive samples, every gyro axis spans less than `gyro_spread_radps`
    and every accelerometer axis less than `accel_spread_g`. A still orientation within
    `separation_deg` of one already captured is reported as repeated and not captured again.
    """

    def __init__(self, window: int = 500, gyro_spread_radps: float = 0.05, accel_spread_g: float = 0.05,
                 separation_deg: float = 30.0):
        self.window = window
        self.gyro_spread_radps = gyro_spread_radps
        self.accel_spread_g = accel_spread_g
        self._cos_limit = math.cos(math.radians(separation_deg))
        self._accel: list[tuple[float, float, float]] = []
        self._gyro: list[tuple[float, float, float]] = []
        self.captured: list[tuple[float, float, float]] = []
        self._reported_repeat = False

    def add(self, accel_g: tuple[float, float, float], gyro_radps: tuple[float, float, float]) -> CollectorEvent | None:
        """Feed one sample; an event when something changed, None otherwise."""
        self._accel.append(accel_g)
        self._gyro.append(gyro_radps)
        if len(self._accel) < self.window:
            return None
        accel = np.asarray(self._accel[-self.window:])
        gyro = np.asarray(self._gyro[-self.window:])
        del self._accel[:-self.window], self._gyro[:-self.window]
        if np.any(np.ptp(gyro, axis=0) > self.gyro_spread_radps) or np.any(np.ptp(accel, axis=0) > self.accel_spread_g):
            self._accel.clear()
            self._gyro.clear()
            self._reported_repeat = False
            return CollectorEvent("moving", captured=len(self.captured))
        mean = accel.mean(axis=0)
        direction = mean / np.linalg.norm(mean)
        for previous in self.captured:
            if float(direction @ (np.asarray(previous) / np.linalg.norm(previous))) >= self._cos_limit:
                self._accel.clear()
                self._gyro.clear()
                if self._reported_repeat:
                    return None
                self._reported_repeat = True
                return CollectorEvent("repeated", _vector3(mean), len(self.captured))
        self.captured.append(_vector3(mean))
        self._accel.clear()
        self._gyro.clear()
        self._reported_repeat = True  # still held where it was captured: no need to say so
        return CollectorEvent("captured", self.captured[-1], len(self.captured))
