"""The operator's frame and the look: where the avoidance may point the camera.

A forward camera sees +-29 degrees. Motion toward space not seen free is slow or refused (unknown is
not free, docs/occupancy.md), so a vehicle told to strafe, to back away, or to find the gap beside
the wall it stopped at, could only wait for the operator to turn it. The look turns it instead:

- The operator's commands are read in the **operator's frame** O: yaw-aligned with the operator's
  heading psi_op, which integrates the operator's yaw rate commands (heading hold). The vehicle's
  yaw is psi_op + offset; the offset is the look's. With the look off (rate 0) the offset is 0 and
  O is H, the paper's yaw-aligned frame.
- **Lead**: while the operator's horizontal direction is limited by unknown space (not by an
  obstacle) and lies outside the camera's central view, the camera turns toward it, the vehicle
  holding its place until the camera is within the deadband of it; latched while the operator keeps
  moving that way (within `release_deg`), so it does not turn back as soon as the space is seen.
  A lead first turns `lead_overshoot_deg` past its direction, then back: the turn itself swept the
  side it came from, the overshoot shows the other flank of the path before the vehicle moves (a
  box's corner 0.6 m away on that side stayed outside the view and was hit).
- **Search**: where no way through seen-free space is known and the vehicle has stopped, the camera
  looks `search_max_deg` to one side of the operator's direction (first the side where the plan
  through unknown space too would go, if there is one), holds there `dwell_s`, then the other side,
  and on, side to side, for as long as no way is known and the operator keeps the direction: what is
  near is seen again every few seconds (held still with the camera on one wall, a vehicle drifting
  with a biased estimate crabbed unseen into a dead end's side). The planner takes over as soon as
  a way is known (the camera stays where it saw it until the vehicle moves, at most `dwell_s`).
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
    rate_radps: float = 1.0
    """The largest yaw rate the look adds; 0 turns the look off (O is H, the offset stays 0)."""
    gain_per_s: float = 4.0
    """Yaw rate per radian between the offset and its target."""
    max_deg: float = 175.0
    """The camera is never turned further than this from the operator's heading."""
    deadband_deg: float = 15.0
    """A direction this close to the camera's axis is in view: no turn for it."""
    release_deg: float = 45.0
    """A lead is kept while the direction of motion stays this close to where it leads; a search ends
    once the operator's direction has moved further than this from where it began."""
    search_max_deg: float = 90.0
    """A search looks at most this far to the side of the operator's direction."""
    dwell_s: float = 1.0
    """A search holds each side this long; a way it found is held in view at most this long."""
    lead_overshoot_deg: float = 20.0
    """A lead turns this far past its direction first (on the side it turns toward), then back."""


def wrap(angle: float) -> float:
    """An angle into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


UNBLOCKED_STEPS = 5
"""A search ends once a way has been known for this many steps in a row (the plan flickers at its edge)."""


class Look:
    """The operator's heading, the camera's offset from it and the look's target, one step at a time."""

    def __init__(self, settings: LookSettings = LookSettings()) -> None:
        self.settings = settings
        self._operator_yaw: float | None = None
        self._dt_s = 0.0
        self.offset_rad = 0.0
        """Vehicle yaw minus the operator's heading (the map's yaw estimate minus psi_op)."""
        self.target_rad: float | None = None
        """Where the camera is turned to, in O (relative to the operator's heading), or None."""
        self.kind = ""
        """"lead", "search", "found" (a search's way, held in view until the vehicle moves, dwell_s at
        most) or ""."""
        self._search_command_o = 0.0
        self._side = 1.0
        self._held_s = 0.0
        self._unblocked = 0
        self._sides_searched = 0
        self._overshoot_rad = 0.0
        """Where a lead's target lies past its direction while it overshoots (0 once it has turned back)."""

    @property
    def enabled(self) -> bool:
        return self.settings.rate_radps > 0.0

    @property
    def searched_around(self) -> bool:
        """The search has held both sides (dwell_s each) since it began: what a turn shows, it has seen."""
        return self.kind == "search" and self._sides_searched >= 2

    def reset(self) -> None:
        self._operator_yaw = None
        self.offset_rad = 0.0
        self._release()

    def begin_step(self, vehicle_yaw_rad: float, operator_yaw_rate_radps: float, dt_s: float) -> float:
        """Advance the operator's heading by its yaw rate; returns the offset (vehicle minus operator)."""
        self._dt_s = max(dt_s, 0.0)
        if not self.enabled or self._operator_yaw is None:
            self._operator_yaw = vehicle_yaw_rad
        else:
            self._operator_yaw = wrap(self._operator_yaw + operator_yaw_rate_radps * self._dt_s)
        self.offset_rad = wrap(vehicle_yaw_rad - self._operator_yaw)
        return self.offset_rad

    def turning_to_lead(self) -> bool:
        """The camera is still turning toward a lead's direction (further than the deadband from it): the
        vehicle waits, so that what its flanks will sweep has been seen first (moving while the camera
        swung, it went where it could see and passed a box's corner seen only at the edge of the view)."""
        return (self.kind == "lead" and self.target_rad is not None
                and (self._overshoot_rad != 0.0
                     or abs(self.target_rad - self.offset_rad) > math.radians(self.settings.deadband_deg)))

    def to_h(self, x_o: float, y_o: float) -> tuple[float, float]:
        """A horizontal vector of O in H (the vehicle is turned by the offset from O)."""
        c, s = math.cos(self.offset_rad), math.sin(self.offset_rad)
        return c * x_o + s * y_o, -s * x_o + c * y_o

    def decide(self, moving: bool, command_h_rad: float, motion_h_rad: float, unknown_ahead: bool, stopped: bool,
               blocked: bool, search_h_rad: float | None) -> None:
        """Choose the target from this step's avoidance: whether the operator commands a horizontal
        motion, its direction in H, the direction the avoidance wants to move in (the way; the
        command's where that is open), whether that is limited by space not seen free, whether the
        avoidance stopped the vehicle horizontally, whether no way is known, and where one might be
        (H; None if nowhere)."""
        s = self.settings
        if not self.enabled or not moving:
            self._release()
            return
        command_o = wrap(command_h_rad + self.offset_rad)
        turned = abs(wrap(command_o - self._search_command_o)) > math.radians(s.release_deg)
        if self.kind == "search":
            self._unblocked = 0 if blocked else self._unblocked + 1
            if turned:
                self._release()  # the operator wants another way
            elif self._unblocked >= UNBLOCKED_STEPS:
                # The planner has a way: keep looking where it was seen until the vehicle moves (turned
                # back at once, the start from rest found too little of it known free), dwell_s at most.
                self.kind, self.target_rad, self._held_s = "found", self.offset_rad, 0.0
        if self.kind == "found":
            self._held_s += self._dt_s
            if turned or blocked or not stopped or self._held_s > s.dwell_s:
                self._release()
            return
        if self.kind == "search":
            self._continue_search()
            return
        if blocked and stopped:
            self._start_search(command_o, search_h_rad)
            return
        motion_o = wrap(motion_h_rad + self.offset_rad)
        if self.kind == "lead":
            if abs(wrap(motion_o - self._lead_direction())) > math.radians(s.release_deg):
                self._release()
            else:
                self._lead(motion_o)  # follow the motion while it keeps this direction
        elif unknown_ahead and abs(motion_h_rad) > math.radians(s.deadband_deg):
            self.kind = "lead"
            self._overshoot_rad = math.copysign(math.radians(s.lead_overshoot_deg), motion_h_rad)
            self._lead(motion_o)

    def _lead_direction(self) -> float:
        """The direction the lead follows (its target, without the overshoot), in O."""
        return (self.target_rad or 0.0) - self._overshoot_rad

    def _lead(self, motion_o: float) -> None:
        """Target the direction of motion; at first past it by the overshoot, held there (the way the plan
        finds moves toward what the camera sees: following it, the overshoot chased itself) until the
        camera has got there."""
        if self.target_rad is None:
            self.target_rad = self._clamped(motion_o + self._overshoot_rad)
            return
        if self._overshoot_rad != 0.0:
            if abs(self.target_rad - self.offset_rad) >= math.radians(3.0):
                return
            self._overshoot_rad = 0.0  # the far flank has been seen: back to the direction itself
        # On the target's side of the back: a direction straight behind, wrapped, flips between +-180
        # degrees, and the camera swung 350 degrees round and back for as long as the operator backed.
        self.target_rad = self._clamped(self.target_rad + wrap(motion_o - self.target_rad))

    def _start_search(self, command_o: float, search_h_rad: float | None) -> None:
        """Look beside the operator's direction, first on the side where the plan through unknown space
        would go (never behind the direction: a way is wanted toward the goal); where there is no such
        plan, on the side searched last. Searched even then: held still and looking ahead, a vehicle
        whose estimate drifted 6 cm/s crabbed unseen into the corridor wall beside it."""
        self._search_command_o = command_o
        if search_h_rad is not None:
            self._side = 1.0 if wrap(search_h_rad + self.offset_rad - command_o) >= 0.0 else -1.0
        self._held_s = 0.0
        self._unblocked = 0
        self._sides_searched = 0
        self.kind = "search"
        self.target_rad = self._clamped(command_o + self._side * math.radians(self.settings.search_max_deg))

    def _continue_search(self) -> None:
        """Hold each side for dwell_s once there, then the other, and on."""
        assert self.target_rad is not None
        if abs(self.target_rad - self.offset_rad) < math.radians(3.0):
            self._held_s += self._dt_s
        if self._held_s < self.settings.dwell_s:
            return
        # Both sides and on: what is near is seen again every few seconds, so that a vehicle drifting with
        # a biased estimate sees the walls it drifts toward (held still, it crabbed into a dead end's side).
        self._side, self._held_s = -self._side, 0.0
        self._sides_searched += 1
        side = math.radians(self.settings.search_max_deg)
        self.target_rad = self._clamped(self._search_command_o + self._side * side)

    def _clamped(self, target_o: float) -> float:
        """Within +-max_deg of the operator's heading; not wrapped, so a search beside a direction behind
        stays on its side."""
        limit = math.radians(self.settings.max_deg)
        return min(max(target_o, -limit), limit)

    def _release(self) -> None:
        self.target_rad, self.kind = None, ""
        self._overshoot_rad = 0.0
        self._held_s = 0.0
        self._unblocked = 0

    def yaw_rate(self, operator_yaw_rate_radps: float) -> float:
        """The yaw rate to command: the operator's, plus the turn of the offset toward its target."""
        if not self.enabled:
            return operator_yaw_rate_radps
        target = self.target_rad if self.target_rad is not None else 0.0
        # Not wrapped: both lie within +-max_deg, so the turn never flips side across the back.
        error = target - self.offset_rad
        if abs(error) < math.radians(1.0):
            error = 0.0
        limit = self.settings.rate_radps
        turn = min(max(self.settings.gain_per_s * error, -limit), limit)
        return operator_yaw_rate_radps + turn
