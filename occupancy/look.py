"""The operator's frame and the look: where the avoidance may point the camera.

A forward camera sees +-29 degrees. Motion toward space not seen free is slow or refused (unknown is
not free, docs/occupancy.md), so a vehicle told to strafe, to back away, or to find the gap beside
the wall it stopped at, could only wait for the operator to turn it. The look turns it instead:

- The operator's commands are read in the **operator's frame** O: yaw-aligned with the operator's
  heading psi_op, which integrates the operator's yaw rate commands (heading hold). The vehicle's
  yaw is psi_op + offset; the offset is the look's. With the look off (rate 0) the offset is 0 and
  O is H, the paper's yaw-aligned frame.
- **Lead**: while the operator's horizontal direction is limited by unknown space (not by an
  obstacle) and lies outside the camera's central view, the camera turns toward it; latched while
  the operator keeps moving that way (within `release_deg`), so it does not turn back as soon as
  the space is seen.
- **Search**: while no way through seen-free space exists and the vehicle has stopped, the camera
  turns toward where the plan through unknown space too would go first, at most `search_max_deg`
  beside the operator's direction; held until a way is known (then the planner takes over).
- Otherwise (or with no horizontal command) the offset returns to 0: the operator's view.

The offset never exceeds `max_deg`, and turns at most `rate_radps`: a P law on the offset
(`gain_per_s`), added to the operator's yaw rate. The commanded direction in the world does not
change when the camera turns: only what the camera sees does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class LookSettings:
    rate_radps: float = 0.6
    """The largest yaw rate the look adds; 0 turns the look off (O is H, the offset stays 0)."""
    gain_per_s: float = 2.0
    """Yaw rate per radian between the offset and its target."""
    max_deg: float = 175.0
    """The camera is never turned further than this from the operator's heading."""
    deadband_deg: float = 15.0
    """A direction this close to the camera's axis is in view: no turn for it."""
    release_deg: float = 45.0
    """A lead is kept while the operator's direction stays this close to where it leads."""
    search_max_deg: float = 90.0
    """A search looks at most this far to the side of the operator's direction."""


def wrap(angle: float) -> float:
    """An angle into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class Look:
    """The operator's heading, the camera's offset from it and the look's target, one step at a time."""

    def __init__(self, settings: LookSettings = LookSettings()) -> None:
        self.settings = settings
        self._operator_yaw: float | None = None
        self.offset_rad = 0.0
        """Vehicle yaw minus the operator's heading (the map's yaw estimate minus psi_op)."""
        self.target_rad: float | None = None
        """Where the camera is turned to, in O (relative to the operator's heading), or None."""
        self.kind = ""
        """"lead", "search" or "" (the target's reason)."""

    @property
    def enabled(self) -> bool:
        return self.settings.rate_radps > 0.0

    def reset(self) -> None:
        self._operator_yaw = None
        self.offset_rad = 0.0
        self.target_rad = None
        self.kind = ""

    def begin_step(self, vehicle_yaw_rad: float, operator_yaw_rate_radps: float, dt_s: float) -> float:
        """Advance the operator's heading by its yaw rate; returns the offset (vehicle minus operator)."""
        if not self.enabled or self._operator_yaw is None:
            self._operator_yaw = vehicle_yaw_rad
        else:
            self._operator_yaw = wrap(self._operator_yaw + operator_yaw_rate_radps * max(dt_s, 0.0))
        self.offset_rad = wrap(vehicle_yaw_rad - self._operator_yaw)
        return self.offset_rad

    def to_h(self, x_o: float, y_o: float) -> tuple[float, float]:
        """A horizontal vector of O in H (the vehicle is turned by the offset from O)."""
        c, s = math.cos(self.offset_rad), math.sin(self.offset_rad)
        return c * x_o + s * y_o, -s * x_o + c * y_o

    def decide(self, moving: bool, command_h_rad: float, unknown_ahead: bool, stopped: bool,
               search_h_rad: float | None) -> None:
        """Choose the target from this step's avoidance: whether the operator commands a horizontal
        motion, its direction in H, whether that direction is limited by space not seen free, whether
        the avoidance stopped the vehicle horizontally, and where a way might be (H) while no way is
        known (None once one is: the plan through seen-free space found it)."""
        s = self.settings
        if not self.enabled or not moving:
            self.target_rad, self.kind = None, ""
            return
        command_o = wrap(command_h_rad + self.offset_rad)
        deadband = math.radians(s.deadband_deg)
        if search_h_rad is not None and (stopped or self.kind == "search"):
            # Look beside the operator's direction, never behind it: a way is wanted toward the goal.
            # Once in view, the camera stays: the vehicle explores toward it.
            side = math.radians(s.search_max_deg)
            wanted_h = search_h_rad if abs(search_h_rad) > deadband else 0.0
            self.target_rad = command_o + min(max(wrap(wanted_h + self.offset_rad - command_o), -side), side)
            self.kind = "search"
        elif search_h_rad is not None:
            pass  # blocked while still moving: no turn yet
        elif unknown_ahead and abs(command_h_rad) > deadband:
            self.target_rad, self.kind = command_o, "lead"
        elif self.kind == "search" and search_h_rad is None:
            self.target_rad, self.kind = None, ""  # a way is known: the planner takes over
        elif self.kind == "lead":
            if abs(wrap(command_o - (self.target_rad or 0.0))) > math.radians(s.release_deg):
                self.target_rad, self.kind = None, ""
            else:
                self.target_rad = command_o  # follow the operator's direction while it is this one
        if self.target_rad is not None:
            limit = math.radians(s.max_deg)
            self.target_rad = min(max(wrap(self.target_rad), -limit), limit)

    def yaw_rate(self, operator_yaw_rate_radps: float) -> float:
        """The yaw rate to command: the operator's, plus the turn of the offset toward its target."""
        if not self.enabled:
            return operator_yaw_rate_radps
        target = self.target_rad if self.target_rad is not None else 0.0
        # Not wrapped: both lie within +-max_deg, so the turn never flips side across the back.
        error = target - self.offset_rad
        if abs(error) < math.radians(1.0):
            error = 0.0
        turn = min(max(self.settings.gain_per_s * error, -self.settings.rate_radps), self.settings.rate_radps)
        return operator_yaw_rate_radps + turn
