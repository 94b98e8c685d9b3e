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

from drivers.fc.messages import ImuSample, Status
from drivers.px4flow.codec import FlowSample
from filters.estimator import Estimator, EstimatorHealth, EstimatorSettings, VehicleState

log = logging.getLogger(__name__)


class EstimationService:
    def __init__(self, settings: EstimatorSettings):
        self.estimator = Estimator(settings)
        self._armed: bool | None = None
        self.flow_samples = 0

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
            self.estimator.sonar(sample.range_t_sensor_us * 1e-6, sample.t_rx_s, sample.range_m)
        elif sample.range_m is None:
            self.estimator.sonar(sample.t_sensor_us * 1e-6, sample.t_rx_s, 0.0)  # counted as invalid

    def state(self) -> VehicleState:
        return self.estimator.state()

    def health(self, now_s: float) -> EstimatorHealth:
        return self.estimator.health(now_s)

    def summary(self, now_s: float) -> str:
        state, health = self.state(), self.health(now_s)
        flags = [name for name, bad in (("gyro-uncal", not health.gyro_calibrated), ("flow-stale", health.flow_stale),
                                        ("imu-stale", health.imu_stale), ("diverged", health.diverged)) if bad]
        return (f"est={health.mode} v=({state.velocity_h_mps[0]:+.2f},{state.velocity_h_mps[1]:+.2f},"
                f"{state.velocity_h_mps[2]:+.2f})m/s d={state.ground_distance_m:.2f}m "
                f"att=({math.degrees(state.roll_rad):+.1f},{math.degrees(state.pitch_rad):+.1f})deg "
                f"flow={health.flow_accepted}/{health.flow_rejected}r {' '.join(flags) or 'ok'}")


def _fmt(vector: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{v:+.4f}" for v in vector) + ")"
