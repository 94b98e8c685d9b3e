"""The scripted operator of the scenario suite: flies a scene's waypoints from the TRUE pose, blind to obstacles.

It stands for the operator the project promises to protect: one who knows nothing about the
obstacles and keeps pushing toward where it wants to go. It never changes its command because of
an obstacle (it insists), so every detour, stop or slide is the avoidance's doing. It reads the
true pose, not the estimate: a human watches the vehicle, not the estimator's numbers.

Phases: takeoff (vertical climb to `altitude_m`), transit (toward each waypoint in turn at
`speed_mps` horizontally plus a vertical component toward the waypoint's height; "waypoint"
heading also yaws to face it, "fixed" keeps the start yaw and strafes), land (straight down to the
floor, if `land`), done. The command is an OperatorCommand in the operator's frame (z down,
yaw-aligned with the operator's heading: the harness passes the vehicle's true yaw less the look's
offset, occupancy/look.py, as `yaw_rad`; with the look off that is the vehicle's yaw, H).
"""

from __future__ import annotations

import math

import numpy as np

from occupancy.avoidance import OperatorCommand
from sim.scene import BODY_HALF_HEIGHT_M, Operator, ned_from_scene

CLIMB_GAIN_PER_S = 1.5
"""Vertical speed commanded per metre of height error (a smooth stop at the altitude)."""
MAX_CLIMB_MPS = 0.5
"""The avoidance limits the vertical output to 0.5 m/s: asking more would only saturate."""
YAW_GAIN_PER_S = 1.5
"""Yaw rate commanded per radian of heading error, up to the scene's yaw_rate_max_radps."""
LAND_SPEED_MPS = 0.4
HEIGHT_DEADBAND_M = 0.5
"""Once at a waypoint's height, the operator leaves the vertical stick centred until the height is
this far off, as one with a joystick does: a climb over (or a descent under) an obstacle that the
avoidance makes is not fought back. A new waypoint's height is steered to (at CLIMB_GAIN_PER_S)
until within ALTITUDE_TOLERANCE_M, and so is a height more than this off."""
ALTITUDE_TOLERANCE_M = 0.1
"""Takeoff ends this close to altitude_m."""
LANDED_TOLERANCE_M = 0.03
"""Landed: the body's centre within this of its resting height (BODY_HALF_HEIGHT_M)."""


def wrap(angle_rad: float) -> float:
    """The angle in [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class ScriptedOperator:
    """One flight's operator: call `command(t, position_ned, yaw)` once per frame, read `phase` and `reached_s`."""

    def __init__(self, spec: Operator, start_yaw_ned_rad: float) -> None:
        self.spec = spec
        self.waypoints_ned = [ned_from_scene(w) for w in spec.waypoints_m]
        self.start_yaw = start_yaw_ned_rad
        self.phase = "takeoff"
        self.index = 0
        self._steering_height = True
        """Whether the vertical command steers the height to the waypoint's (or is left at zero)."""
        self.reached_s: list[float] = []
        """Simulated time at which each waypoint was reached."""
        self.done_s: float | None = None

    def _yaw_rate(self, target_rad: float, yaw_rad: float) -> float:
        limit = self.spec.yaw_rate_max_radps
        return min(max(YAW_GAIN_PER_S * wrap(target_rad - yaw_rad), -limit), limit)

    def _advance(self, t_s: float, position_ned: np.ndarray) -> None:
        """Phase changes, decided on the true pose before the command of this frame."""
        height = -float(position_ned[2])
        if self.phase == "takeoff" and abs(self.spec.altitude_m - height) < ALTITUDE_TOLERANCE_M:
            self.phase = "transit"
        while self.phase == "transit":
            target = self.waypoints_ned[self.index]
            if math.hypot(target[0] - position_ned[0], target[1] - position_ned[1]) >= self.spec.reach_radius_m:
                break
            self.reached_s.append(t_s)
            self.index += 1
            self._steering_height = True
            if self.index == len(self.waypoints_ned):
                self.phase = "land" if self.spec.land else "done"
        if self.phase == "land" and height <= BODY_HALF_HEIGHT_M + LANDED_TOLERANCE_M:
            self.phase = "done"
        if self.phase == "done" and self.done_s is None:
            self.done_s = t_s

    def command(self, t_s: float, position_ned: np.ndarray, yaw_rad: float) -> OperatorCommand:
        """The operator's command for this frame, from the true pose."""
        self._advance(t_s, position_ned)
        height = -float(position_ned[2])
        fixed = self.spec.heading == "fixed"
        if self.phase == "takeoff":
            climb = min(max(CLIMB_GAIN_PER_S * (self.spec.altitude_m - height), -MAX_CLIMB_MPS), MAX_CLIMB_MPS)
            return OperatorCommand((0.0, 0.0, -climb), 0.0)
        if self.phase in ("land", "done"):
            descent = LAND_SPEED_MPS if self.phase == "land" else 0.0
            yaw_rate = self._yaw_rate(self.start_yaw, yaw_rad) if fixed else 0.0
            return OperatorCommand((0.0, 0.0, descent), yaw_rate)
        target = self.waypoints_ned[self.index]
        dx, dy = float(target[0] - position_ned[0]), float(target[1] - position_ned[1])
        distance = math.hypot(dx, dy)
        vx_w, vy_w = self.spec.speed_mps * dx / distance, self.spec.speed_mps * dy / distance
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        vx_h, vy_h = c * vx_w + s * vy_w, -s * vx_w + c * vy_w  # R_z(yaw)^T: world (NED) into H
        error = -float(target[2]) - height
        if self._steering_height and abs(error) < ALTITUDE_TOLERANCE_M:
            self._steering_height = False
        elif abs(error) > HEIGHT_DEADBAND_M:
            self._steering_height = True
        climb = min(max(CLIMB_GAIN_PER_S * error, -MAX_CLIMB_MPS), MAX_CLIMB_MPS) if self._steering_height else 0.0
        heading = self.start_yaw if fixed else math.atan2(dy, dx)
        return OperatorCommand((vx_h, vy_h, -climb), self._yaw_rate(heading, yaw_rad))
