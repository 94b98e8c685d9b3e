"""Wires the estimator (filters/) to the live links: IMU, FC status and PX4Flow samples in.

Flight form and gyro learning follow the FC's armed state: disarmed means motors off and on the
ground (form (19), gyro averaging); armed switches to the flight form (15). Switching at arming
rather than at the lift-off itself is deliberate: in the on-ground form a vehicle that moves turns
its motion into wrong accelerometer offsets, while the flight form on the ground is harmless (the
flow measures zero velocity). The teleoperation modes will move the switch to the lift-off command.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from companiond import imu_state
from drivers.fc.messages import ImuSample, Status
from drivers.px4flow.codec import FlowSample
from filters.estimator import Estimator, EstimatorHealth, EstimatorSettings, VehicleState

log = logging.getLogger(__name__)

SAVE_EVERY_S = 30.0
"""Offsets learned on the ground are saved at most this often (and at arming)."""


class EstimationService:
    def __init__(self, settings: EstimatorSettings, offsets_file: Path | None = None):
        self.estimator = Estimator(settings)
        self._armed: bool | None = None
        self.flow_samples = 0
        self.offsets_file = offsets_file
        self._saved: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._saved_at_s = -math.inf
        self.restored: imu_state.SavedOffsets | None = None
        """The offsets restored from the state file at start (the flight log records them: a replay
        starts from them too)."""
        if not settings.accel_calibrated:
            log.warning("accelerometer uncalibrated: no [estimator.calibration] correction is configured; run "
                        "`companiond calibrate accel`, or set fc_calibrated = true if the FC calibrates it")
        self._restore()

    def _restore(self) -> None:
        if self.offsets_file is None:
            log.info("IMU offsets are not saved across restarts (no daemon.state_dir, no $STATE_DIRECTORY)")
            return
        saved, why = imu_state.load(self.offsets_file)
        if saved is None:
            log.info("IMU offsets: %s; learning them on the ground", why)
            return
        self.estimator.restore_offsets(saved.gyro_offset_q_radps, saved.accel_offset_q_mps2)
        self.restored = saved
        age_h = (time.time() - saved.saved_at_unix_s) / 3600.0
        log.info("IMU offsets restored from %s (saved %.1f h ago): gyro %s rad/s, accel %s m/s^2; replaced "
                 "once learned on the ground", self.offsets_file, age_h, _fmt(saved.gyro_offset_q_radps),
                 _fmt(saved.accel_offset_q_mps2))

    def offsets_to_save(self, now_s: float) -> imu_state.SavedOffsets | None:
        """The learned offsets when they are new since the last save and the last save is SAVE_EVERY_S
        old (or the FC has just armed); None otherwise. The caller writes them (off the event loop)."""
        learned = self.estimator.learned_offsets()
        if self.offsets_file is None or learned is None or learned == self._saved:
            return None
        if now_s - self._saved_at_s < SAVE_EVERY_S and not self._armed:
            return None
        self._saved, self._saved_at_s = learned, now_s
        # Wall-clock time, not the injected monotonic clock: only it says how old the file is after a reboot.
        return imu_state.SavedOffsets(learned[0], learned[1], time.time())

    def on_status(self, status: Status) -> None:
        if status.armed == self._armed:
            return
        self._armed = status.armed
        if status.armed:
            self.estimator.lift_off()
            log.info("FC armed: estimator in flight form, offsets kept %s",
                     _fmt(self.estimator.state().accel_offset_q_mps2))
        else:
            self.estimator.touch_down()
            log.info("FC disarmed: estimator in on-ground form")

    def on_imu(self, sample: ImuSample) -> None:
        # Learn the gyro offset only when the FC has said it is disarmed (unknown counts as armed).
        motors_off = self._armed is False
        self.estimator.imu(sample.t_fc_us * 1e-6, sample.t_rx_s, sample.accel_q_mps2, sample.gyro_q_radps, motors_off)

    def on_flow(self, sample: FlowSample) -> None:
        self.flow_samples += 1
        if sample.rate_q_per_s is not None:
            self.estimator.flow(sample.t_rx_s, sample.rate_q_per_s[0], sample.rate_q_per_s[1], sample.quality)
        if sample.range_is_new and sample.range_t_sensor_us is not None and sample.range_m is not None:
            # The reading's age by the PX4Flow's own clock (its sonar time against the message's): the
            # FC's clock, the estimator's, is another one.
            age_s = (sample.t_sensor_us - sample.range_t_sensor_us) * 1e-6
            self.estimator.sonar(sample.range_t_sensor_us * 1e-6, sample.t_rx_s, sample.range_m, age_s)
        elif sample.range_m is None:
            self.estimator.sonar(sample.t_sensor_us * 1e-6, sample.t_rx_s, 0.0)  # counted as invalid

    def state(self) -> VehicleState:
        return self.estimator.state()

    def health(self, now_s: float) -> EstimatorHealth:
        return self.estimator.health(now_s)

    def summary(self, now_s: float) -> str:
        state, health = self.state(), self.health(now_s)
        flags = [name for name, bad in (("gyro-uncal", not health.gyro_calibrated),
                                        ("gyro-restored", health.offsets_source == "restored"),
                                        ("accel-uncal", not health.accel_calibrated), ("flow-stale", health.flow_stale),
                                        ("imu-stale", health.imu_stale), ("diverged", health.diverged)) if bad]
        return (f"est={health.mode} v=({state.velocity_h_mps[0]:+.2f},{state.velocity_h_mps[1]:+.2f},"
                f"{state.velocity_h_mps[2]:+.2f})m/s d={state.ground_distance_m:.2f}m "
                f"att=({math.degrees(state.roll_rad):+.1f},{math.degrees(state.pitch_rad):+.1f})deg "
                f"flow={health.flow_accepted}/{health.flow_rejected}r {' '.join(flags) or 'ok'}"
                + (f" ({health.divergence_reason})" if health.diverged else ""))


def _fmt(vector: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{v:+.4f}" for v in vector) + ")"
