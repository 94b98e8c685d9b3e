"""The openings the map remembers: doors and gaps measured in the depth frames, kept in the grid frame.

The map's bins cannot tell a 1.0 m door from a 1.1 m one: 6-degree sectors, 0.1 m rings, min-pooled
depth and re-centring blur each edge by up to a bin (a 1.1 m door is remembered 0.77-0.84 m wide, a
1.0 m one 0.70-0.75 m: `python -m sim.scenarios opening`). The depth frame itself measures a door
from the ends of the wall either side to a centimetre or two (Registration.openings). The avoidance
takes the passage's width from here: a door at least `opening_pass_m` wide is flown through, one
narrower is refused where the camera still sees both its sides (docs/occupancy.md, "Openings").

Openings move with the grid like the registration's keyframe: re-expressed at each re-centring,
moved with the vehicle by the registration's corrections (they are in the grid, the pose moves).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True, slots=True)
class OpeningSettings:
    band_m: float = 0.3
    """Openings are measured within this of the body's height (above and below its centre)."""
    merge_m: float = 0.3
    """A measurement whose centre lies within this of a remembered opening's renews it."""
    max_age_s: float = 120.0
    """An opening not measured again for this long is forgotten ..."""
    reach_m: float = 4.0
    """... as is one farther than this from the vehicle (beyond the region S)."""


@dataclass(slots=True)
class Opening:
    x_m: float
    y_m: float
    """Centre, grid frame."""
    width_m: float
    axis_x: float
    axis_y: float
    """Unit vector along the wall across the opening."""
    age_s: float = 0.0
    """Since last measured."""


class OpeningH(NamedTuple):
    """An opening seen from the vehicle (H)."""

    x_m: float
    y_m: float
    width_m: float
    axis_x: float
    axis_y: float
    age_s: float = 0.0
    """Since last measured."""

    def crossed_by(self, heading_rad: float, half_extra_m: float, within_m: float) -> bool:
        """Whether a straight line from the vehicle along heading_rad passes through the opening (its
        width widened by half_extra_m each side) within within_m: a motion into it, not one past it."""
        hx, hy = math.cos(heading_rad), math.sin(heading_rad)
        across = hx * self.axis_y - hy * self.axis_x
        if abs(across) < 1e-6:
            return False  # along the wall: never through it
        along = (self.x_m * self.axis_y - self.y_m * self.axis_x) / across
        lateral = (self.x_m * hy - self.y_m * hx) / across
        return 0.0 < along < within_m and abs(lateral) <= 0.5 * self.width_m + half_extra_m


class OpeningMemory:
    """The openings measured lately, in the grid frame."""

    def __init__(self, settings: OpeningSettings = OpeningSettings()) -> None:
        self.settings = settings
        self._openings: list[Opening] = []

    def __iter__(self) -> Iterator[Opening]:
        return iter(self._openings)

    def __len__(self) -> int:
        return len(self._openings)

    def clear(self) -> None:
        self._openings.clear()

    def renew(self, measured: Iterable[tuple[float, float, float, float, float]]) -> None:
        """Each measurement (centre x, centre y, width, axis x, axis y; grid frame) replaces the nearest
        remembered opening within merge_m, or is a new one."""
        for x, y, width, axis_x, axis_y in measured:
            if not (all(math.isfinite(v) for v in (x, y, width, axis_x, axis_y)) and width > 0.0):
                continue
            nearest, best = None, self.settings.merge_m
            for opening in self._openings:
                distance = math.hypot(opening.x_m - x, opening.y_m - y)
                if distance < best:
                    nearest, best = opening, distance
            if nearest is None:
                self._openings.append(Opening(x, y, width, axis_x, axis_y))
            else:
                nearest.x_m, nearest.y_m, nearest.width_m, nearest.age_s = x, y, width, 0.0
                nearest.axis_x, nearest.axis_y = axis_x, axis_y

    def age(self, dt_s: float, vehicle_x_m: float, vehicle_y_m: float) -> None:
        """dt_s has passed; the vehicle is at (vehicle_x_m, vehicle_y_m) in the grid."""
        s = self.settings
        for opening in self._openings:
            opening.age_s += dt_s
        self._openings = [o for o in self._openings if o.age_s < s.max_age_s
                          and math.hypot(o.x_m - vehicle_x_m, o.y_m - vehicle_y_m) < s.reach_m]

    def recentre(self, dx_m: float, dy_m: float, heading_rad: float) -> None:
        """The grid is re-centred on (dx_m, dy_m) and turned by heading_rad (as the map's predict):
        p' = R(-heading) (p - offset)."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        for opening in self._openings:
            x, y = opening.x_m - dx_m, opening.y_m - dy_m
            opening.x_m, opening.y_m = c * x + s * y, -s * x + c * y
            ax, ay = opening.axis_x, opening.axis_y
            opening.axis_x, opening.axis_y = c * ax + s * ay, -s * ax + c * ay
