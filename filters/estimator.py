"""The estimator: complementary filter + velocity Kalman filter + on-ground bias estimation.

A thin Python shell over the kernels of `_kernels.py`: it owns the packed state arrays, turns
sample times into dt, applies the sensor validity rules (flow quality, integration time, sonar
range), keeps counters, and answers `state()` and `health(now_s)`. It never reads a clock: every
call carries the times it needs.

Modes: the filter starts in the 7-state on-ground form (19) with zero-velocity pseudo-measurements
and gyro-offset averaging while the motors are off; `lift_off()` switches to the 4-state form
(13)-(15), keeping the learned accelerometer offsets as a fixed correction; `touch_down()`
switches back, seeding the offset states with what was learned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filters import _kernels as k

Vector3 = tuple[float, float, float]
STANDARD_GRAVITY_MPS2 = 9.80665
UNGATED_NIS_CLIP = 1e3
"""Bound of one NIS in the running average when its sensor has no gate."""


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """Every constant of the estimator (built from the `[estimator]` config section)."""

    accel_scale: Vector3 = (1.0, 1.0, 1.0)
    """b_as of (3), dimensionless. No correction by default: the paper's Table I belongs to its own
    MPU6000 and biased every other IMU tried (`companiond calibrate accel` measures yours)."""
    accel_offset_g: Vector3 = (0.0, 0.0, 0.0)
    """b_ao of (3), in g."""
    fc_calibrated: bool = False
    """The FC sends calibrated accelerometer readings (PX4, ArduPilot): no correction is needed, and
    none configured is not reported as uncalibrated."""

    @property
    def accel_calibrated(self) -> bool:
        """A correction is configured (not the identity), or the FC calibrates (fc_calibrated)."""
        identity = tuple(self.accel_scale) == (1.0, 1.0, 1.0) and tuple(self.accel_offset_g) == (0.0, 0.0, 0.0)
        return self.fc_calibrated or not identity
    gyro_offset_radps: Vector3 = (0.0, 0.0, 0.0)
    """Initial b_wo until the first on-ground average completes."""
    g_mps2: float = STANDARD_GRAVITY_MPS2
    imu_rate_hz: float = 500.0
    """The FC's nominal IMU rate: a step longer than 2.5 periods counts as a gap."""
    time_constant_s: float = 1.33
    """Of the complementary filter (11) in flight: alpha = dt / (tau + dt) per step, whatever the rate
    (the paper's per-sample gain of 0.0015 at 500 Hz)."""
    time_constant_ground_s: float = 0.1
    """On the ground while still (still_s): the vehicle is static, trust the accelerometer more."""
    still_s: float = 0.5
    """On the ground with the motors off, this long without the gyro window seeing motion counts as still."""
    accel_trusted_within_g: float = 0.1
    """The accelerometer's tilt gets its full weight while | |f| - g | is below this fraction of g ..."""
    accel_ignored_beyond_g: float = 0.2
    """... and none beyond this (linear between): far from g the vehicle accelerates or is shaken."""
    gyro_bias_time_constant_s: float = 40.0
    """The roll and pitch gyro offsets are also learned, slowly, from the tilt corrections (an integral
    term; its slow mode has this time constant): a daemon restarted in flight, or a log that starts
    armed, has no ground phase, and an offset left uncorrected tilts the estimate by offset x tau.
    Bounded by gyro_spread_radps; 0 disables."""
    correction_limit_deg: float = 1.0
    """(11) acts on the difference between the accelerometer's tilt and the prediction limited to this:
    a short acceleration moves the accelerometer's tilt far (and averages out); a slow error is
    corrected all the same (at up to this / time_constant_s per second)."""
    sigma_accel_xy_mps2: float = 2.0
    sigma_accel_z_mps2: float = 0.5
    sigma_d_rate_mps: float = 0.02
    sigma_accel_offset_mps2_rtsec: float = 0.001
    flow_sigma_mps: float = 0.02
    """Noise of one flow velocity independent of the range (attitude error, vibration) ..."""
    flow_sigma_radps: float = 0.05
    """... plus the flow rate's own angular noise times the range: sigma_v = sqrt(flow_sigma_mps^2 +
    (flow_sigma_radps range)^2) sqrt(255 / quality). A fixed 0.05 m/s gated good flow out near 2.5 m."""
    flow_min_quality: int = 1
    flow_gate_chi2: float = 11.83
    """2 degrees of freedom, 99.73 % (3 sigma)."""
    flow_reacquire_after: int = 25
    """Consecutive gated-out flow measurements after which the velocity covariance is re-inflated,
    so that a filter that drifted away is pulled back instead of rejecting every measurement."""
    reacquire_sigma_v_mps: float = 0.5
    """Standard deviation the velocity is re-inflated to (flow or sonar re-acquisition, an IMU gap)."""
    sonar_min_m: float = 0.25
    sonar_max_m: float = 2.5
    sonar_sigma_m: float = 0.01
    sonar_max_age_s: float = 0.5
    """A reading older than this at the state's time is not used (counted invalid)."""
    sonar_gate_chi2: float = 11.83
    sonar_reacquire_after: int = 10
    """Consecutive gated-out sonar readings after which v_z and the distance are re-inflated (a
    touchdown the IMU did not register left v_z at +0.7 m/s and the distance running below the floor,
    every reading refused)."""
    below_floor_m: float = 0.1
    """A ground distance this far below ground_clearance_m is physically impossible: diverged."""
    zero_velocity_sigma_mps: float = 0.01
    zero_velocity_every: int = 10
    """IMU samples between zero-velocity pseudo-measurements on the ground."""
    ground_clearance_m: float = 0.08
    """Distance from the sonar to the floor when landed."""
    gyro_average_s: float = 2.0
    """tau_s of section IV-A."""
    gyro_spread_radps: float = 0.05
    accel_spread_mps2: float = 1.5
    max_dt_s: float = 1.0
    """Longest IMU step integrated whole (gyro at the new sample's rate); longer gaps count as this."""
    gap_reset_s: float = 0.25
    """An IMU gap this long (the link stalled, the FC reset) leaves the prediction meaningless: the
    velocity and distance covariances are re-inflated so that flow and sonar re-anchor the state
    instead of being gated out."""
    initial_sigma_v_mps: float = 0.1
    initial_sigma_d_m: float = 0.05
    initial_sigma_offset_mps2: float = 0.2
    imu_stale_s: float = 0.05
    flow_stale_s: float = 0.5
    range_stale_s: float = 1.0
    divergence_sigma_v_mps: float = 1.0
    divergence_nis: float = 8.0
    """Exponential average of the NIS above this means the model no longer fits the data (consistent:
    about 1 for the sonar, 2 for the flow). Each NIS enters the average clipped at twice its gate, so
    one outlier cannot flag divergence, but a run of rejections (all at least the gate) does; this
    must therefore stay below twice the gates (the configuration refuses otherwise)."""
    nis_average_samples: float = 50.0


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The estimate (2) plus the ground distance, in H (z down)."""

    t_s: float
    """Sample time of the last IMU sample used (FC clock), seconds."""
    velocity_h_mps: Vector3
    """Velocity in H; positive z is a descent."""
    velocity_sigma_h_mps: Vector3
    ground_distance_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rate_radps: float
    """Rate of the yaw angle, from (7)."""
    on_ground: bool
    accel_offset_q_mps2: Vector3
    """Residual accelerometer offsets learned on the ground, Q."""
    gyro_offset_q_radps: Vector3


@dataclass(frozen=True, slots=True)
class ImuBatch:
    """The state after each sample of an `Estimator.imu_batch` call (arrays of one row per sample)."""

    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rate_radps: np.ndarray
    velocity_h_mps: np.ndarray
    """(n, 3), H, z down."""
    ground_distance_m: np.ndarray


@dataclass(frozen=True, slots=True)
class EstimatorHealth:
    """What the daemon needs to decide whether the estimate can be flown on."""

    mode: str
    """"ground" (7 states) or "flight" (4 states)."""
    accel_calibrated: bool
    """A calibration is configured (not the identity), or the FC calibrates (fc_calibrated)."""
    offsets_source: str
    """Where the gyro offset in use comes from: "learned" (on the ground, this run), "restored" (a
    saved state, restore_offsets) or "none" (the configured initial value only)."""
    gyro_calibrated: bool
    accel_offsets_learned: bool
    imu_age_s: float
    flow_age_s: float
    range_age_s: float
    imu_stale: bool
    flow_stale: bool
    range_stale: bool
    flow_accepted: int
    flow_rejected: int
    """Failed the chi-square gate."""
    flow_invalid: int
    """Quality below the threshold, no integration time, or non-finite."""
    range_accepted: int
    range_rejected: int
    range_invalid: int
    """Sonar reported 0.0 or a range outside the accepted window."""
    flow_nis: float
    range_nis: float
    imu_gaps: int
    gyro_window_restarts: int
    flow_reacquisitions: int
    """Times the velocity covariance was re-inflated after a run of gated-out flow."""
    range_reacquisitions: int
    """Times v_z and the distance were re-inflated after a run of gated-out sonar readings."""
    gap_resets: int
    """Times an IMU gap longer than gap_reset_s re-inflated the velocity and distance covariances."""
    longest_imu_gap_s: float
    """The longest step counted as a gap (0: none)."""
    diverged: bool
    divergence_reason: str

    @property
    def ok(self) -> bool:
        return self.gyro_calibrated and not (self.imu_stale or self.flow_stale or self.diverged)


class Estimator:
    def __init__(self, settings: EstimatorSettings = EstimatorSettings()):
        self.settings = s = settings
        # est, P and params are views into one buffer: the per-sample kernel unboxes one array.
        self._buf = np.zeros(k.BUFFER_SIZE)
        self._est = self._buf[k.B_EST:k.B_P]
        self._P = self._buf[k.B_P:k.B_PARAMS].reshape(7, 7)
        self._params = p = self._buf[k.B_PARAMS:k.B_SCRATCH]
        p[k.P_ACC_SCALE: k.P_ACC_SCALE + 3] = s.accel_scale
        p[k.P_ACC_OFF: k.P_ACC_OFF + 3] = np.asarray(s.accel_offset_g) * s.g_mps2
        p[k.P_TAU] = s.time_constant_s
        p[k.P_TAU_GROUND] = s.time_constant_ground_s
        p[k.P_STILL_S] = s.still_s
        p[k.P_CORR_LIMIT] = math.radians(s.correction_limit_deg)
        p[k.P_BIAS_GAIN] = 1.0 / (s.gyro_bias_time_constant_s * s.time_constant_s) \
            if s.gyro_bias_time_constant_s > 0.0 else 0.0
        p[k.P_BIAS_MAX] = s.gyro_spread_radps
        p[k.P_TRUST_LO] = s.accel_trusted_within_g
        p[k.P_TRUST_HI] = max(s.accel_ignored_beyond_g, s.accel_trusted_within_g + 1e-9)
        p[k.P_G] = s.g_mps2
        p[k.P_SIGMA_ACC_XY] = s.sigma_accel_xy_mps2
        p[k.P_SIGMA_ACC_Z] = s.sigma_accel_z_mps2
        p[k.P_SIGMA_D_RATE] = s.sigma_d_rate_mps
        p[k.P_SIGMA_BIAS] = s.sigma_accel_offset_mps2_rtsec
        p[k.P_WIN_S] = s.gyro_average_s
        p[k.P_WIN_GYRO_SPREAD] = s.gyro_spread_radps
        p[k.P_WIN_ACC_SPREAD] = s.accel_spread_mps2
        p[k.P_MAX_DT] = s.max_dt_s
        p[k.P_GAP_DT] = 2.5 / s.imu_rate_hz
        p[k.P_ZUPT_EVERY] = s.zero_velocity_every
        p[k.P_ZUPT_SIGMA] = s.zero_velocity_sigma_mps
        p[k.P_CLEARANCE] = s.ground_clearance_m
        p[k.P_CLEARANCE_SIGMA] = s.initial_sigma_d_m
        p[k.P_GAP_RESET] = s.gap_reset_s
        p[k.P_RESET_SIGMA_V] = s.reacquire_sigma_v_mps
        p[k.P_RESET_SIGMA_D] = 10.0 * s.sonar_sigma_m
        self._est[k.E_GYRO_OFF: k.E_GYRO_OFF + 3] = s.gyro_offset_radps
        self._est[k.E_T] = math.nan
        self._est[k.E_T_RX] = -math.inf
        k.reset_gyro_window(self._est)
        k.store_rotation(self._est)
        self._est[k.E_X: k.E_X + 4] = (0.0, 0.0, 0.0, s.ground_clearance_m)
        for i, sigma in enumerate((s.initial_sigma_v_mps,) * 3 + (s.initial_sigma_d_m,)):
            self._P[i, i] = sigma ** 2
        self._enter_ground_form(offsets=np.zeros(3))
        self._rx = {"flow": -math.inf, "range": -math.inf}
        self._counts = dict.fromkeys(("flow_accepted", "flow_rejected", "flow_invalid", "range_accepted",
                                      "range_rejected", "range_invalid", "flow_reacquisitions",
                                      "range_reacquisitions"), 0)
        self._range_rejected_in_row = 0
        self._flow_rejected_in_row = 0
        self._nis = {"flow": 0.0, "range": 0.0}

    # ------------------------------------------------------------------ modes

    def _enter_ground_form(self, offsets: np.ndarray) -> None:
        s, est, P = self.settings, self._est, self._P
        est[k.E_N] = 7
        P[4:, :] = 0.0
        P[:, 4:] = 0.0
        est[k.E_X + 4: k.E_X + 7] = offsets
        for i in range(4, 7):
            P[i, i] = s.initial_sigma_offset_mps2 ** 2
        est[k.E_ACC_OFF: k.E_ACC_OFF + 3] = 0.0
        est[k.E_GROUND_TIME] = 0.0

    @property
    def on_ground(self) -> bool:
        return self._est[k.E_N] == 7

    def restore_offsets(self, gyro_offset_q_radps: Vector3, accel_offset_q_mps2: Vector3) -> None:
        """Start from offsets saved by an earlier run (companiond/imu_state.py): a daemon restarted in
        flight gets no ground phase. Learning on the ground replaces them as usual."""
        est = self._est
        est[k.E_GYRO_OFF: k.E_GYRO_OFF + 3] = gyro_offset_q_radps
        est[k.E_BIAS_FLIGHT: k.E_BIAS_FLIGHT + 2] = 0.0
        est[k.E_GYRO_CAL] = 1.0
        est[k.E_CAL_SOURCE] = 2.0
        if self.on_ground:
            est[k.E_X + 4: k.E_X + 7] = accel_offset_q_mps2
        else:
            est[k.E_ACC_OFF: k.E_ACC_OFF + 3] = accel_offset_q_mps2

    def learned_offsets(self) -> tuple[Vector3, Vector3] | None:
        """(gyro offset, accelerometer offsets), both in Q, when both were learned on the ground in this
        run (what is worth saving for a restart); else None."""
        est = self._est
        if est[k.E_CAL_SOURCE] != 1.0 or not self._accel_offsets_learned():
            return None
        accel = est[k.E_X + 4: k.E_X + 7] if self.on_ground else est[k.E_ACC_OFF: k.E_ACC_OFF + 3]
        gyro = est[k.E_GYRO_OFF: k.E_GYRO_OFF + 3]
        return (float(gyro[0]), float(gyro[1]), float(gyro[2])), (float(accel[0]), float(accel[1]), float(accel[2]))

    def _accel_offsets_learned(self) -> bool:
        """A whole gyro window's time on the ground (the 7-state form's offsets have settled), or flying on them."""
        return bool(self._est[k.E_GROUND_TIME] >= self.settings.gyro_average_s or not self.on_ground)

    def lift_off(self) -> None:
        """Switch to the 4-state form (15), keeping the learned offsets as a fixed correction."""
        if not self.on_ground:
            return
        est, P = self._est, self._P
        est[k.E_ACC_OFF: k.E_ACC_OFF + 3] = est[k.E_X + 4: k.E_X + 7]
        est[k.E_N] = 4
        P[4:, :] = 0.0
        P[:, 4:] = 0.0

    def touch_down(self) -> None:
        """Back to the on-ground form (19), starting from the offsets in use."""
        if self.on_ground:
            return
        self._enter_ground_form(offsets=self._est[k.E_ACC_OFF: k.E_ACC_OFF + 3].copy())

    # ------------------------------------------------------------------ samples

    def imu(self, t_s: float, t_rx_s: float, accel_q_mps2: Vector3, gyro_q_radps: Vector3,
            motors_off: bool) -> None:
        """One IMU sample at FC time `t_s`; gyro offsets are learned only on the ground, motors off.

        A step longer than 2.5 nominal periods (a gap) is integrated whole up to max_dt_s and counted, a
        repeated or backward time stamp integrates nothing and is counted, non-finite samples are dropped
        and counted (EstimatorHealth.imu_gaps); everything runs in one kernel call (_kernels.imu_sample).
        """
        k.imu_sample(self._buf, t_s, t_rx_s, accel_q_mps2[0], accel_q_mps2[1], accel_q_mps2[2],
                     gyro_q_radps[0], gyro_q_radps[1], gyro_q_radps[2], motors_off)

    def imu_batch(self, t_s: np.ndarray, accel_q_mps2: np.ndarray, gyro_q_radps: np.ndarray,
                  motors_off: bool) -> ImuBatch:
        """Many IMU samples in one kernel loop, exactly as many `imu` calls (receive time = sample time):
        t_s (n,) FC time, accel and gyro (n, 3) in Q. Between two batches, call flow/sonar/lift_off as
        they happen (a log replay splits its IMU stream at each such event)."""
        t = np.ascontiguousarray(t_s, dtype=np.float64)
        accel = np.ascontiguousarray(accel_q_mps2, dtype=np.float64)
        gyro = np.ascontiguousarray(gyro_q_radps, dtype=np.float64)
        n = t.shape[0]
        if t.ndim != 1 or accel.shape != (n, 3) or gyro.shape != (n, 3):
            raise ValueError(f"imu_batch needs t (n,), accel and gyro (n, 3); got {t.shape}, {accel.shape}, "
                             f"{gyro.shape}")
        out = np.empty((n, k.OUT_SIZE))
        k.imu_batch(self._buf, t, accel, gyro, bool(motors_off), out)
        return ImuBatch(out[:, k.O_ROLL], out[:, k.O_PITCH], out[:, k.O_YAW_RATE], out[:, k.O_VX:k.O_VZ + 1],
                        out[:, k.O_D])

    def flow(self, t_rx_s: float, rate_x_per_s: float, rate_y_per_s: float, quality: int) -> bool:
        """Rotation-compensated flow converted to v_q / range (1/s); True if it was used."""
        if quality < self.settings.flow_min_quality or not math.isfinite(rate_x_per_s + rate_y_per_s):
            self._counts["flow_invalid"] += 1
            return False
        if self.on_ground:
            return False  # on the ground the zero-velocity pseudo-measurement replaces the flow
        nis = k.flow_update(self._est, self._P, rate_x_per_s, rate_y_per_s, self.flow_sigma_mps(quality),
                            self.settings.flow_gate_chi2)
        accepted = self._record("flow", t_rx_s, nis)
        self._flow_rejected_in_row = 0 if accepted else self._flow_rejected_in_row + 1
        if self._flow_rejected_in_row >= self.settings.flow_reacquire_after:
            self._reacquire_velocity()
        return accepted

    def flow_sigma_mps(self, quality: int) -> float:
        """The noise of a flow velocity now: grows with the estimated range and as the quality falls."""
        s = self.settings
        range_m = max(float(self._est[k.E_X + 3]), 0.0) / max(float(self._est[k.E_R + 8]), 0.1)
        return math.hypot(s.flow_sigma_mps, s.flow_sigma_radps * range_m) * math.sqrt(255.0 / max(quality, 1))

    def _reacquire_velocity(self) -> None:
        for state in (0, 1):
            k.reinflate(self._buf, state, self.settings.reacquire_sigma_v_mps)
        self._flow_rejected_in_row = 0
        self._counts["flow_reacquisitions"] += 1

    def sonar(self, t_s: float, t_rx_s: float, range_m: float, age_s: float | None = None) -> bool:
        """A sonar reading along the sensor axis (0.0 = invalid, as PX4Flow sends it), taken at `t_s`.

        `age_s`: how old the reading is at the state's time (the last IMU sample); the daemon knows it
        from the PX4Flow's own clock (its sonar and message times). None: `t_s` is on the IMU's (FC)
        clock, as in a log replay or a simulation, and the age is the last IMU time minus `t_s`.
        The reading is applied at its own time (range_update), not as current.
        """
        s, est = self.settings, self._est
        if not (math.isfinite(range_m) and s.sonar_min_m <= range_m <= s.sonar_max_m):
            self._counts["range_invalid"] += 1
            return False
        if self.on_ground:
            return False
        if age_s is None:
            age_s = float(est[k.E_T]) - t_s if math.isfinite(est[k.E_T]) else 0.0
        if not (math.isfinite(age_s) and -0.01 <= age_s <= s.sonar_max_age_s):
            self._counts["range_invalid"] += 1
            return False
        nis = k.range_update(est, self._P, range_m, max(age_s, 0.0), s.sonar_sigma_m, s.sonar_gate_chi2)
        accepted = self._record("range", t_rx_s, nis)
        self._range_rejected_in_row = 0 if accepted else self._range_rejected_in_row + 1
        if self._range_rejected_in_row >= s.sonar_reacquire_after:
            # Persistent disagreement: believe the sonar (the distance starts again from this reading, at
            # its own time) and let v_z be found again.
            k.reinflate(self._buf, 2, s.reacquire_sigma_v_mps)
            k.reinflate(self._buf, 3, s.sonar_sigma_m)
            est[k.E_X + 3] = range_m * est[k.E_R + 8] - max(age_s, 0.0) * est[k.E_X + 2]
            self._range_rejected_in_row = 0
            self._counts["range_reacquisitions"] += 1
        return accepted

    def _record(self, kind: str, t_rx_s: float, nis: float) -> bool:
        accepted = nis >= 0.0
        self._counts[f"{kind}_{'accepted' if accepted else 'rejected'}"] += 1
        if accepted:
            self._rx[kind] = t_rx_s
        # Clipped so that one outlier (rejected anyway) cannot flag divergence by itself; without a gate
        # at a large bound instead (clipping at 2 x 0 made every NIS 0).
        gate = self.settings.flow_gate_chi2 if kind == "flow" else self.settings.sonar_gate_chi2
        clip = 2.0 * gate if gate > 0.0 else UNGATED_NIS_CLIP
        value = min(abs(nis), clip) if math.isfinite(nis) else clip
        self._nis[kind] += (value - self._nis[kind]) / self.settings.nis_average_samples
        return accepted

    # ------------------------------------------------------------------ outputs

    def state(self) -> VehicleState:
        est, P = self._est, self._P
        x = est[k.E_X: k.E_X + 7]
        offsets = x[4:7] if self.on_ground else est[k.E_ACC_OFF: k.E_ACC_OFF + 3]
        return VehicleState(
            t_s=float(est[k.E_T]) if math.isfinite(est[k.E_T]) else 0.0,
            velocity_h_mps=(float(x[0]), float(x[1]), float(x[2])),
            velocity_sigma_h_mps=tuple(float(math.sqrt(max(P[i, i], 0.0))) for i in range(3)),  # type: ignore[arg-type]
            ground_distance_m=float(x[3]),
            roll_rad=float(est[k.E_ROLL]),
            pitch_rad=float(est[k.E_PITCH]),
            yaw_rate_radps=float(est[k.E_YAW_RATE]),
            on_ground=self.on_ground,
            accel_offset_q_mps2=(float(offsets[0]), float(offsets[1]), float(offsets[2])),
            gyro_offset_q_radps=(float(est[k.E_GYRO_OFF] + est[k.E_BIAS_FLIGHT]),
                                 float(est[k.E_GYRO_OFF + 1] + est[k.E_BIAS_FLIGHT + 1]), float(est[k.E_GYRO_OFF + 2])),
        )

    def health(self, now_s: float) -> EstimatorHealth:
        s, est, P = self.settings, self._est, self._P
        ages = {kind: now_s - t for kind, t in self._rx.items()}
        ages["imu"] = now_s - float(est[k.E_T_RX])
        n = int(est[k.E_N])
        diverged, reason = False, ""
        if not np.all(np.isfinite(est[k.E_X: k.E_X + n])) or not np.all(np.isfinite(P[:n, :n])):
            diverged, reason = True, "non-finite state"
        elif max(P[0, 0], P[1, 1], P[2, 2]) > s.divergence_sigma_v_mps ** 2:
            diverged, reason = True, "velocity covariance above bound"
        elif max(self._nis.values()) > s.divergence_nis:
            diverged, reason = True, "innovations inconsistent with the model"
        elif not self.on_ground and est[k.E_X + 3] < s.ground_clearance_m - s.below_floor_m:
            diverged, reason = True, f"ground distance {est[k.E_X + 3]:.2f} m below the floor"
        offsets_learned = self._accel_offsets_learned()
        return EstimatorHealth(
            mode="ground" if self.on_ground else "flight",
            accel_calibrated=s.accel_calibrated,
            offsets_source=("none", "learned", "restored")[int(est[k.E_CAL_SOURCE])],
            gyro_calibrated=bool(est[k.E_GYRO_CAL]),
            accel_offsets_learned=offsets_learned,
            imu_age_s=ages["imu"], flow_age_s=ages["flow"], range_age_s=ages["range"],
            imu_stale=ages["imu"] > s.imu_stale_s,
            flow_stale=not self.on_ground and ages["flow"] > s.flow_stale_s,
            range_stale=not self.on_ground and ages["range"] > s.range_stale_s,
            flow_nis=self._nis["flow"], range_nis=self._nis["range"],
            diverged=diverged, divergence_reason=reason,
            imu_gaps=int(est[k.E_IMU_GAPS]), gyro_window_restarts=int(est[k.E_WIN_RESTARTS]),
            gap_resets=int(est[k.E_GAP_RESETS]), longest_imu_gap_s=float(est[k.E_GAP_LONGEST]),
            **self._counts,
        )


def warm_up() -> None:
    """Compile (or load from cache) every estimator kernel."""
    estimator = Estimator()
    for i in range(12):
        estimator.imu(i * 0.002, 0.0, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0), motors_off=True)
    estimator.lift_off()
    estimator.imu(0.026, 0.0, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0), motors_off=False)
    estimator.flow(0.0, 0.0, 0.0, 255)
    estimator.sonar(0.0, 0.0, 1.0)
    estimator.sonar(0.1, 0.0, 1.0)
