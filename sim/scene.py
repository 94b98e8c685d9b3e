"""Obstacle scenes for the scenario suite: the TOML format, its strict loader, and the scene's geometry.

A scene (docs/scenarios.md) is written in the scene frame: x forward, y LEFT, z UP, z = 0 the floor,
the way a person measures a room. The renderer, the vehicle and the map work in NED (x north,
y east, z down). `ned_from_scene` and `yaw_ned_from_scene` are the one place that converts
(y and z flip sign, so does a yaw about the vertical); everything below the loader is NED.

The loader is as strict as the daemon's configuration (companiond/config.py), for the same
reason: a scene with a typo in a key would silently fly a different test. Unknown keys, missing
required fields and wrong types are refused with one line per problem naming the dotted field
(`obstacles.2.size_m: required`); the runner exits 78 on them, like `companiond check-config`.

The body of the vehicle for the clearance metric is the issue's vertical cylinder (radius
BODY_RADIUS_M, half-height BODY_HALF_HEIGHT_M) centred on the true position.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companiond.config_files import _describe as describe_error
from sim.depth_camera import Box, World

BODY_RADIUS_M = 0.35
BODY_HALF_HEIGHT_M = 0.15
CEILING_THICKNESS_M = 0.2
CEILING_HALF_SPAN_M = 100.0
"""The ceiling is rendered as a thin box this far in every direction from the start: a plane for
every purpose of a room-sized scene, and the same box enters the clearance check."""
MAX_SCENE_BYTES = 256 * 1024

_Positive = Annotated[float, Field(gt=0.0, le=1000.0)]
_Coordinate = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Vec3 = tuple[_Coordinate, _Coordinate, _Coordinate]
Size3 = tuple[_Positive, _Positive, _Positive]


def _tuples(value: Any) -> Any:
    """TOML arrays arrive as lists; the vector fields are (nested) tuples, which strict mode only takes as tuples."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


class _Strict(BaseModel):
    """Frozen, no unknown keys, TOML's types at their word (a string is never a number), no inf or nan."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _arrays(cls, value: Any) -> Any:
        return _tuples(value)


class Start(_Strict):
    """Where the vehicle rests before the flight."""

    position_m: Vec3 = Field(description="Start position in the scene frame (x forward, y left, z up). z is the "
                                         "height of the vehicle's centre; 0 (or anything up to the body's "
                                         "half-height) means resting on the floor.")
    yaw_rad: float = Field(default=0.0, ge=-2 * math.pi, le=2 * math.pi,
                           description="Start heading, from x towards y.")


class Room(_Strict):
    """The room's ceiling (the floor is always z = 0): rendered, and part of the clearance check."""

    ceiling_m: float = Field(gt=0.5, le=20.0, description="Height of the ceiling plane over the floor.")


class Obstacle(_Strict):
    """A box, turned about the vertical through its centre; walls, pillars, beams and poles are all boxes."""

    center_m: Vec3 = Field(description="Centre of the box in the scene frame.")
    size_m: Size3 = Field(description="Extents along the box's own x, y and z.")
    yaw_rad: float = Field(default=0.0, ge=-2 * math.pi, le=2 * math.pi,
                           description="Rotation about z (from x to y).")
    appear_s: float = Field(default=0.0, ge=0.0, le=3600.0,
                            description="Simulated time at which the box appears (0: always there); an "
                                        "extension of the issue's format, for obstacles that appear.")


class Operator(_Strict):
    """The scripted operator (sim/scripted_operator.py): it never looks at the obstacles."""

    altitude_m: float = Field(gt=BODY_HALF_HEIGHT_M, le=20.0, description="Climbs from the floor to this first.")
    speed_mps: float = Field(gt=0.0, le=2.0, description="Horizontal speed commanded toward the waypoint.")
    yaw_rate_max_radps: float = Field(default=0.8, gt=0.0, le=3.0, description="Limit of the yaw rate commanded.")
    heading: Literal["waypoint", "fixed"] = Field(default="waypoint",
                                                  description="waypoint: also yaws to face it; fixed: keeps the "
                                                              "start yaw (and strafes or backs up).")
    waypoints_m: tuple[Vec3, ...] = Field(min_length=1, max_length=1000, description="Visited in order.")
    reach_radius_m: float = Field(default=0.5, gt=0.0, le=10.0,
                                  description="A waypoint is reached this close, horizontally.")
    land: bool = Field(default=True, description="Descend to the floor after the last waypoint.")


class Scene(_Strict):
    """One scene file (docs/scenarios.md)."""

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = Field(default="", max_length=2000)
    duration_s: float = Field(gt=0.0, le=3600.0, description="Simulated-time limit.")
    seed: int = Field(default=0, ge=0, le=2**31, description="Seed of the first flight; flight k uses seed + k.")
    expect_complete: bool = Field(default=True, description="false: a trap, where stopping safely is right.")
    start: Start
    room: Room | None = None
    obstacles: tuple[Obstacle, ...] = Field(default=(), max_length=1000)
    operator: Operator

    @model_validator(mode="after")
    def _inside_the_room(self) -> Scene:
        if self.room is not None:
            top = self.room.ceiling_m - BODY_HALF_HEIGHT_M
            if self.operator.altitude_m >= top:
                raise ValueError(f"operator.altitude_m ({self.operator.altitude_m}) leaves no room under the "
                                 f"ceiling ({self.room.ceiling_m} m) for the body")
            if self.start.position_m[2] >= top:
                raise ValueError("start.position_m is above the ceiling")
        if self.start.position_m[2] < 0.0:
            raise ValueError("start.position_m: z below the floor")
        return self


class SceneError(Exception):
    """A scene file cannot be used; `problems` holds one line per problem (the runner exits 78)."""

    def __init__(self, source: str, problems: list[str]):
        super().__init__(f"{source}: invalid scene\n" + "\n".join(problems))
        self.source = source
        self.problems = problems


def parse_scene(data: dict[str, Any], source: str = "<scene>") -> Scene:
    """Validate parsed TOML; SceneError with one line per problem, each naming the dotted field."""
    try:
        return Scene.model_validate(data)
    except ValidationError as exc:
        raise SceneError(source, [describe_error(e) for e in exc.errors()]) from None


def load_scene(path: str | Path) -> Scene:
    """Read and validate one scene file; SceneError on any problem, never a traceback."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            raw = handle.read(MAX_SCENE_BYTES + 1)
    except OSError as exc:
        raise SceneError(str(path), [f"{path}: cannot read: {exc.strerror or exc}"]) from None
    if len(raw) > MAX_SCENE_BYTES:
        raise SceneError(str(path), [f"{path}: larger than {MAX_SCENE_BYTES // 1024} KiB: not a scene file"])
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise SceneError(str(path), [f"{path}: not UTF-8 text"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(str(path), [f"{path}: TOML syntax error: {exc}"]) from None
    return parse_scene(data, str(path))


# --- the one conversion between the scene frame (x forward, y left, z up) and NED ---------------------

def ned_from_scene(point_m: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """A point (or vector) of the scene frame in NED: x kept, y and z flip sign (a rotation by pi about x)."""
    p = np.asarray(point_m, dtype=float)
    return np.array([p[0], -p[1], -p[2]])


def scene_from_ned(point_ned_m: np.ndarray) -> np.ndarray:
    """The inverse of ned_from_scene (the same rotation: its own inverse)."""
    return ned_from_scene(point_ned_m)


def yaw_ned_from_scene(yaw_rad: float) -> float:
    """A heading about z-up (x towards y-left) as a heading about z-down (north towards east)."""
    return -yaw_rad


def box_ned(obstacle: Obstacle) -> Box:
    """The renderer's box for an obstacle: centre converted, extents kept, yaw flipped."""
    centre = ned_from_scene(obstacle.center_m)
    half = np.asarray(obstacle.size_m, dtype=float) / 2.0
    lo, hi = centre - half, centre + half
    return Box((float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1]), float(hi[2])),
               yaw_rad=yaw_ned_from_scene(obstacle.yaw_rad))


def ceiling_obstacle(scene: Scene) -> Obstacle | None:
    """The room's ceiling as a thin, wide box resting on the ceiling plane (None without a room)."""
    if scene.room is None:
        return None
    x, y, _ = scene.start.position_m
    span = 2.0 * CEILING_HALF_SPAN_M
    return Obstacle(center_m=(x, y, scene.room.ceiling_m + CEILING_THICKNESS_M / 2),
                    size_m=(span, span, CEILING_THICKNESS_M))


def scene_obstacles(scene: Scene, with_obstacles: bool = True) -> tuple[Obstacle, ...]:
    """Every box of the flight: the obstacles (unless flying the obstacle-free reference) and the ceiling."""
    ceiling = ceiling_obstacle(scene)
    return (scene.obstacles if with_obstacles else ()) + ((ceiling,) if ceiling is not None else ())


def world_epochs(obstacles: tuple[Obstacle, ...]) -> list[tuple[float, World]]:
    """(from_s, world) for each distinct appearance time, in order: the renderer's world changes only there."""
    times = sorted({0.0, *(o.appear_s for o in obstacles)})
    return [(t, World(tuple(box_ned(o) for o in obstacles if o.appear_s <= t), floor_z_m=0.0)) for t in times]


def box_table(obstacles: tuple[Obstacle, ...]) -> np.ndarray:
    """(n, 9) NED rows for the vectorised clearance: centre (3), half extents (3), cos, sin of the yaw, appear_s."""
    rows = []
    for o in obstacles:
        c, yaw = ned_from_scene(o.center_m), yaw_ned_from_scene(o.yaw_rad)
        half = np.asarray(o.size_m, dtype=float) / 2.0
        rows.append((*c, *half, math.cos(yaw), math.sin(yaw), o.appear_s))
    return np.array(rows, dtype=float).reshape(-1, 9)


def clearances_m(table: np.ndarray, position_ned_m: np.ndarray, radius_m: float = BODY_RADIUS_M,
                 half_height_m: float = BODY_HALF_HEIGHT_M) -> np.ndarray:
    """Per box, the issue's clearance of the body cylinder at `position_ned_m` (negative: overlap).

    In the box's frame: g_h = horizontal distance from the body's axis to the footprint rectangle
    minus the radius; g_v = |z_body - z_box| - (size_z / 2 + half-height). Both negative: the
    overlap, max(g_h, g_v); only g_h negative (the body is above or below the box): g_v; only g_v
    negative (beside it): g_h; neither: the distance between the cylinder's rim and the box,
    sqrt(g_h^2 + g_v^2). Frame-free: NED or the scene frame give the same numbers.
    """
    d = position_ned_m[None, :] - table[:, 0:3]
    c, s = table[:, 6], table[:, 7]
    bx, by = c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]  # into the box's own axes
    g_h = np.hypot(np.maximum(np.abs(bx) - table[:, 3], 0.0), np.maximum(np.abs(by) - table[:, 4], 0.0)) - radius_m
    g_v = np.abs(d[:, 2]) - (table[:, 5] + half_height_m)
    both = (g_h < 0.0) & (g_v < 0.0)
    return np.where(both, np.maximum(g_h, g_v),
                    np.where(g_h < 0.0, g_v, np.where(g_v < 0.0, g_h, np.hypot(g_h, g_v))))
