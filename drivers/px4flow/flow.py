"""From PX4Flow fields to what the estimator takes: translational flow as v_q / range, in Q.

PX4 convention (facts.md), for a sensor whose x axis points along the body x axis:
    v_x = (integrated_y - integrated_ygyro) / dt * range
    v_y = -(integrated_x - integrated_xgyro) / dt * range
so v_q / range is the rotation-compensated flow rate rotated by 90 degrees. A sensor mounted
rotated by `mount_yaw_deg` about Z_Q (clockwise seen from above, like yaw) is rotated back here.
If the firmware already compensates rotation (BFLOW_GYRO_COM = 1), integrated_x/y are compensated
and subtracting integrated_*gyro again would double-compensate: `sensor_compensates` says which.
"""

from __future__ import annotations

import math

MOUNT_YAWS_DEG = (0, 90, 180, 270)


def body_flow_rates(integrated_x_rad: float, integrated_y_rad: float, integrated_xgyro_rad: float,
                    integrated_ygyro_rad: float, integration_time_us: int, mount_yaw_deg: int = 0,
                    sensor_compensates: bool = False) -> tuple[float, float] | None:
    """(v_x / range, v_y / range) in Q, 1/s; None when the window holds no data (integration time 0)."""
    if integration_time_us <= 0:
        return None
    if mount_yaw_deg not in MOUNT_YAWS_DEG:
        raise ValueError(f"mount_yaw_deg must be one of {MOUNT_YAWS_DEG}, got {mount_yaw_deg}")
    dt_s = integration_time_us * 1e-6
    comp_x = integrated_x_rad if sensor_compensates else integrated_x_rad - integrated_xgyro_rad
    comp_y = integrated_y_rad if sensor_compensates else integrated_y_rad - integrated_ygyro_rad
    sensor_vx, sensor_vy = comp_y / dt_s, -comp_x / dt_s
    yaw = math.radians(mount_yaw_deg)
    c, s = round(math.cos(yaw)), round(math.sin(yaw))
    return c * sensor_vx - s * sensor_vy, s * sensor_vx + c * sensor_vy


def sensor_flow_from_body(v_q_x_per_range: float, v_q_y_per_range: float,
                          mount_yaw_deg: int = 0) -> tuple[float, float]:
    """Inverse direction, for the sensor model: translational flow rates about the sensor's x and y."""
    yaw = math.radians(mount_yaw_deg)
    c, s = round(math.cos(yaw)), round(math.sin(yaw))
    sensor_vx = c * v_q_x_per_range + s * v_q_y_per_range
    sensor_vy = -s * v_q_x_per_range + c * v_q_y_per_range
    return -sensor_vy, sensor_vx
