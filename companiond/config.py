"""The configuration tree: one frozen pydantic model, loaded from TOML, never silently defaulted.

Every field carries a description, a unit ("-" when dimensionless) and bounds; docs/config.md is
generated from these models (`python -m companiond.config_docs`). Reading a file is
companiond/config_files.py: one that is missing, unreadable, not UTF-8, larger than
MAX_CONFIG_BYTES, not valid TOML, or that fails validation raises ConfigError there, with one line
per problem naming the dotted path.

Types are taken at TOML's word (strict validation): a TOML string is never read as a number
(`imu_rate_hz = "500"`), an integer never as a boolean (`sensor_compensates = 1`), a float never as
an integer (`imu_rate_hz = 500.0`: integer fields count things, and a fraction there is a typo or a
misunderstanding), and a choice of numbers accepts only that number as an integer (`baud = "921600"`,
`baud = 921600.0` and `mount_yaw_deg = false` are refused). The one widening kept is an integer for
a float field (`request_timeout_s = 1`), which is how TOML is normally written. inf and nan are refused
everywhere. TOML arrays arrive as lists and become the tuples of the vector fields.

`config_files.check_runtime_dir(config)` is the filesystem half of validating `daemon.runtime_dir`: the model
checks what can be decided from the string alone; whether the directory can be used depends on the
machine and the user, so check-config and the daemon's start-up ask separately.
"""

from __future__ import annotations

import math
import posixpath
import typing
from dataclasses import replace
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from companiond.control import ControlSettings
from drivers.fc.messages import PARAM_BOUNDS, Param
from filters.estimator import EstimatorSettings
from occupancy.avoidance import AvoidanceSettings, check_opening_pass
from occupancy.geometry import DepthCamera, Region
from occupancy.map import BofSettings
from occupancy.registration import RegistrationSettings

EX_CONFIG = 78
"""sysexits.h: configuration error. systemd is told not to restart on it (RestartPreventExitStatus)."""

MAX_CONFIG_BYTES = 64 * 1024
"""Largest configuration file read. Every key written out is about 3 KB (config.toml, with comments,
2.5 KB); a larger file is not a configuration (a wrong path, a log, /dev/zero), and tomllib's time grows
with the square of a dotted key's depth, so the cap keeps a hostile file to about a second, not minutes."""


def setting(default: Any, description: str, unit: str, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None) -> Any:
    """A config field: default, description, unit and bounds (ge/gt/le/lt) in one place."""
    return Field(default, description=description, json_schema_extra={"unit": unit}, ge=ge, gt=gt, le=le, lt=lt)


# Vectors are spelled out (not built by a function) so that mypy sees real types.
_ScaleElement = Annotated[float, Field(ge=0.9, le=1.1)]
_OffsetGElement = Annotated[float, Field(ge=-0.2, le=0.2)]
_RateElement = Annotated[float, Field(ge=-0.5, le=0.5)]
_VelocityElement = Annotated[float, Field(ge=-2.0, le=2.0)]
Vector3Mps = tuple[_VelocityElement, _VelocityElement, _VelocityElement]
_PositionElement = Annotated[float, Field(ge=-1.0, le=1.0)]
_GainElement = Annotated[float, Field(gt=0.0, le=50.0)]
Scale3 = tuple[_ScaleElement, _ScaleElement, _ScaleElement]
OffsetG3 = tuple[_OffsetGElement, _OffsetGElement, _OffsetGElement]
Rate3 = tuple[_RateElement, _RateElement, _RateElement]
Position3 = tuple[_PositionElement, _PositionElement, _PositionElement]
Gain3 = tuple[_GainElement, _GainElement, _GainElement]


def _literal_expected(choices: tuple[Any, ...]) -> str:
    """The choices as pydantic's own literal_error spells them ("1, 2 or 3"), so both refusals read alike."""
    shown = [repr(choice) for choice in choices]
    return shown[0] if len(shown) == 1 else ", ".join(shown[:-1]) + " or " + shown[-1]


class Section(BaseModel):
    """Base of every section: frozen, no unknown keys, and TOML's types taken at their word.

    strict=True refuses str -> number, int -> bool and float -> int (and still widens int -> float).
    Two gaps of strict mode are closed by `_toml_types`: strict tuples refuse lists, which is what
    every TOML array is, and Literal matches by equality, so 921600.0 and False (== 0) would pass for
    integer choices.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True, strict=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _toml_types(cls, value: Any, info: ValidationInfo) -> Any:
        """Lists become tuples for vector fields; a Literal choice must have the exact type of the choices."""
        if info.field_name is None:
            return value
        annotation = cls.model_fields[info.field_name].annotation
        origin = typing.get_origin(annotation)
        if origin is tuple and isinstance(value, list):
            return tuple(value)
        if origin is Literal:
            choices = typing.get_args(annotation)
            if type(value) not in {type(choice) for choice in choices}:
                expected = _literal_expected(choices)
                raise PydanticCustomError("literal_error", "Input should be {expected}", {"expected": expected})
        return value


_FORBIDDEN_RUNTIME_ROOTS = ("/proc", "/sys", "/dev")


def runtime_dir_static_problem(value: str) -> str | None:
    """What is wrong with `value` as a runtime directory, judged from the string alone; None if nothing.

    Pure (no filesystem access) so it can live in the model validator: the same string is refused
    on every machine. Whether it can be created or written is check_runtime_dir's business.
    """
    if not value:
        return "is empty: give an absolute path such as /run/companiond"
    if "\0" in value:
        return "contains a NUL character"
    if not posixpath.isabs(value):
        return (f"{value!r} is a relative path: give an absolute one (a relative path would depend on the "
                "directory the daemon happens to be started from)")
    normalised = "/" + posixpath.normpath(value).lstrip("/")
    for root in _FORBIDDEN_RUNTIME_ROOTS:
        if normalised == root or normalised.startswith(root + "/"):
            return (f"{value} is under {root}, a kernel-managed filesystem, not a place for run-time files: "
                    "use e.g. /run/companiond or /tmp/companiond")
    return None


def optional_directory(value: str) -> str:
    """A directory setting that may be empty (the default place, or off): refused by the rules of
    runtime_dir_static_problem when set."""
    problem = runtime_dir_static_problem(value) if value else None
    if problem is not None:
        raise ValueError(problem)
    return value


class DaemonConfig(Section):
    log_level: Literal["debug", "info", "warning", "error"] = setting(
        "info", "Lowest severity written to stderr (journald).", "-")
    status_period_s: float = setting(
        1.0, "How often the health summary is logged and sent to systemd as STATUS=.", "s", ge=0.1, le=60.0)
    shutdown_timeout_s: float = setting(
        1.5, "Budget for the staged shutdown after SIGTERM/SIGINT before transports are closed regardless.",
        "s", ge=0.1, le=10.0)
    runtime_dir: str = setting(
        "/tmp/companiond", "Directory for run-time files (links to emulated devices): an absolute path, not "
        "under /proc, /sys or /dev; created if missing, so it or its nearest existing parent must be a "
        "writable directory (check-config and the daemon's start-up check).", "path")

    state_dir: str = setting(
        "", "Directory for state kept across restarts (the IMU offsets learned on the ground, "
        "imu-offsets.json): empty uses $STATE_DIRECTORY (systemd's StateDirectory=, /var/lib/companiond); with "
        "neither, nothing is kept. Not writable: a warning, and the daemon flies on.", "path")

    _state_dir_static = field_validator("state_dir")(optional_directory)

    @field_validator("runtime_dir")
    @classmethod
    def _runtime_dir_static(cls, value: str) -> str:
        """Refuse what no machine could use; check_runtime_dir looks at this machine's filesystem."""
        problem = runtime_dir_static_problem(value)
        if problem is not None:
            raise ValueError(problem)
        return value


class SupervisorConfig(Section):
    backoff_initial_s: float = setting(
        0.5, "Delay before the first restart of a failed restartable task.", "s", ge=0.01, le=60.0)
    backoff_max_s: float = setting(30.0, "Longest delay between restarts.", "s", ge=0.1, le=600.0)
    backoff_multiplier: float = setting(2.0, "Growth of the delay after each consecutive failure.", "-",
                                        ge=1.0, le=10.0)
    healthy_uptime_s: float = setting(
        10.0, "A task that ran this long before failing restarts with the initial delay again.", "s",
        ge=0.1, le=3600.0)

    @model_validator(mode="after")
    def _max_not_below_initial(self) -> SupervisorConfig:
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError(f"backoff_max_s ({self.backoff_max_s:g}) is below backoff_initial_s "
                             f"({self.backoff_initial_s:g})")
        return self


def _param_setting(param: Param, description: str, unit: str) -> Any:
    low, high = PARAM_BOUNDS[param]
    return setting(None, description + " Unset: keep the flight controller's value.", unit, ge=low, le=high)


class FcParamsConfig(Section):
    """Low-level settings written to the flight controller at connect and read back."""

    roll_kp: float | None = _param_setting(Param.ROLL_KP, "Roll attitude proportional gain.", "1/s^2")
    roll_kd: float | None = _param_setting(Param.ROLL_KD, "Roll attitude derivative gain.", "1/s")
    pitch_kp: float | None = _param_setting(Param.PITCH_KP, "Pitch attitude proportional gain.", "1/s^2")
    pitch_kd: float | None = _param_setting(Param.PITCH_KD, "Pitch attitude derivative gain.", "1/s")
    yaw_rate_kp: float | None = _param_setting(Param.YAW_RATE_KP, "Yaw-rate proportional gain.", "1/s")
    yaw_rate_ki: float | None = _param_setting(Param.YAW_RATE_KI, "Yaw-rate integral gain.", "1/s^2")
    command_timeout_ms: int | None = _param_setting(
        Param.COMMAND_TIMEOUT_MS, "The FC's own failsafe: armed and no attitude command this long -> land "
        "(an integer: the FC refuses fractions).", "ms")
    thrust_max_n: float | None = _param_setting(Param.THRUST_MAX_N, "Thrust ceiling the FC enforces (higher "
                                                "commands are clamped).", "N")
    low_battery_v: float | None = _param_setting(
        Param.LOW_BATTERY_V, "The FC's low-battery failsafe: below this voltage for 1 s it lands (and refuses "
        "to arm); 0 disables it. 3.5 V per cell is a common choice.", "V")

    def as_params(self) -> dict[Param, float]:
        return {Param[name.upper()]: float(value) for name, value in self if value is not None}


_CAM = DepthCamera()
_REGION = Region()
_BOF = BofSettings()
_REG = RegistrationSettings()
_AVOID = AvoidanceSettings()


class CameraConfig(Section):
    """The depth camera (Asus Xtion, OpenNI2): where it is, its mode, intrinsics, mounting in Q and usable range."""

    backend: Literal["openni2", "emulated", "disabled"] = setting(
        "openni2", 'Where the depth frames come from: "openni2" (the Xtion, or OpenNI2\'s Dummy device by '
        '`uri`), "emulated" (the simulator\'s camera, started with the other emulated devices), "disabled" '
        "(no camera: the obstacle memory only ages, and the avoidance flies on what it remembers).", "-")
    uri: str = setting("", 'OpenNI2 device URI; empty: the first device found; "Dummy": OpenNI2\'s hardware-free '
                       "test device (320x240 at 30 Hz).", "-")
    fps: Literal[30, 60] = setting(30, "Depth frame rate (60 only at 320x240).", "Hz")
    colour: bool = setting(True, "Stream colour too, for the operator's video.", "-")
    registration: bool = setting(False, "Register depth to colour in the device (30 Hz only; not every device "
                                 "supports it: the camera then fails to open, with the reason).", "-")
    stale_timeout_s: float = setting(1.0, "No depth frame this long: the camera counts as lost and is reopened "
                                     "(the map keeps propagating meanwhile).", "s", ge=0.1, le=10.0)
    openni2_dir: str = setting("", "Directory holding libOpenNI2.so and OpenNI2/Drivers; empty: Debian's "
                               "libopenni2-0 (/usr/lib/<multiarch>).", "path")
    width: Literal[320, 640] = setting(_CAM.width, "Depth image width (QVGA or VGA).", "px")
    height: Literal[240, 480] = setting(_CAM.height, "Depth image height.", "px")
    fx: float = setting(_CAM.fx, "Focal length along x.", "px", gt=10.0, le=5000.0)
    fy: float = setting(_CAM.fy, "Focal length along y.", "px", gt=10.0, le=5000.0)
    cx: float = setting(_CAM.cx, "Principal point x.", "px", ge=0.0, le=4096.0)
    cy: float = setting(_CAM.cy, "Principal point y.", "px", ge=0.0, le=4096.0)
    position_q_m: Position3 = setting(_CAM.p_q_c_m, "Camera position in Q (x forward, y right, z down).", "m")
    mount_roll_deg: float = setting(0.0, "Mounting roll about the optical axis's forward direction.", "deg",
                                    ge=-180.0, le=180.0)
    mount_pitch_deg: float = setting(0.0, "Mounting pitch, positive looking up.", "deg", ge=-90.0, le=90.0)
    mount_yaw_deg: float = setting(0.0, "Mounting yaw, positive looking right.", "deg", ge=-180.0, le=180.0)
    range_min_m: float = setting(_CAM.range_min_m, "Nearest depth trusted.", "m", ge=0.1, le=5.0)
    range_max_m: float = setting(_CAM.range_max_m, "Farthest depth trusted.", "m", ge=0.5, le=10.0)

    @model_validator(mode="after")
    def _consistent(self) -> CameraConfig:
        if self.height * 4 != self.width * 3:
            raise ValueError(f"{self.width}x{self.height} is not a 4:3 Xtion mode (320x240 or 640x480)")
        if self.range_min_m >= self.range_max_m:
            raise ValueError("range_min_m must be below range_max_m")
        if self.fps == 60 and self.width != 320:
            raise ValueError("fps = 60 needs width = 320 (the Xtion's VGA runs at 30 Hz)")
        if self.registration and self.fps != 30:
            raise ValueError("registration works at fps = 30 only")
        return self

    def to_camera(self) -> DepthCamera:
        from filters.frames import rot_x, rot_y, rot_z

        mount = rot_z(math.radians(self.mount_yaw_deg)) @ rot_y(math.radians(self.mount_pitch_deg)) @ rot_x(
            math.radians(self.mount_roll_deg))
        R_q_c = mount @ np.asarray(_CAM.R_q_c)
        rows = tuple((float(row[0]), float(row[1]), float(row[2])) for row in R_q_c)
        return DepthCamera(self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.position_q_m,
                           rows, self.range_min_m, self.range_max_m)


class OccupancyConfig(Section):
    """The surveillance region S, the restricted area S_R and the bin-occupancy filter (section V-A)."""

    rho_max_m: float = setting(_REGION.rho_max_m, "Radius of S.", "m", gt=0.5, le=10.0)
    d_rho_m: float = setting(_REGION.d_rho_m, "Radial bin size.", "m", ge=0.02, le=1.0)
    n_psi: int = setting(_REGION.n_psi, "Azimuth sectors (pi/60 rad each by default).", "-", ge=8, le=360)
    z_min_m: float = setting(_REGION.z_min_m, "Top of S (H is z-down: negative is above).", "m", ge=-10.0, le=0.0)
    z_max_m: float = setting(_REGION.z_max_m, "Bottom of S.", "m", ge=0.0, le=10.0)
    d_z_m: float = setting(_REGION.d_z_m, "Vertical bin size.", "m", ge=0.02, le=1.0)
    restricted_rho_m: float = setting(_REGION.restricted_rho_m, "Radius of S_R (the vehicle).", "m", gt=0.05, le=3.0)
    restricted_z_min_m: float = setting(_REGION.restricted_z_min_m, "Top of S_R.", "m", ge=-3.0, le=0.0)
    restricted_z_max_m: float = setting(_REGION.restricted_z_max_m, "Bottom of S_R.", "m", ge=0.0, le=3.0)
    boundary_width_m: float = setting(_REGION.boundary_width_m, "Width of S_Rb, the outer ring of S_R.", "m",
                                      gt=0.0, le=1.0)
    p_detect: float = setting(_BOF.p_detect, "P_D of the bin-occupancy filter.", "-", gt=0.5, lt=1.0)
    p_false_alarm: float = setting(_BOF.p_false_alarm, "P_FA of the bin-occupancy filter.", "-", gt=0.0, lt=0.5)
    eps: float = setting(_BOF.eps, "Probabilities are kept in [eps, 1 - eps].", "-", gt=0.0, le=0.01)
    prior: float = setting(_BOF.prior, "Occupancy of bins entering S.", "-", gt=0.0, le=0.01)
    survival_per_s: float = setting(_BOF.survival_per_s, "Occupancy kept per second where the camera does not "
                                    "look: the length of the memory.", "1/s", gt=0.0, le=1.0)
    birth_per_s: float = setting(_BOF.birth_per_s, "Birth probability per second.", "1/s", ge=0.0, le=0.01)
    hit_fraction: float = setting(_BOF.hit_fraction, "Detection: this fraction of the pixels a bin's face covers.",
                                  "-", gt=0.0, le=1.0)
    min_hits: int = setting(_BOF.min_hits, "Detection: at least this many points in the bin.", "-", ge=1, le=10000)
    grid_width_px: Literal[80, 160, 320, 640] = setting(_BOF.grid_width_px, "Width the depth frame is min-pooled "
                                                        "to before binning.", "px")
    block_px: int = setting(_BOF.block_px, "Side of the free-space blocks, in pooled pixels.", "px", ge=1, le=64)
    min_valid_fraction: float = setting(_BOF.min_valid_fraction, "A block with fewer valid pixels observes "
                                        "nothing.", "-", ge=0.0, le=1.0)
    free_margin_m: float = setting(_BOF.free_margin_m, "A bin is free only this far in front of the nearest "
                                   "surface.", "m", ge=0.0, le=1.0)
    floor_margin_m: float = setting(_BOF.floor_margin_m, "Points this close to the floor are not obstacles.", "m",
                                    ge=0.0, le=1.0)
    ceiling_height_m: float | None = setting(_BOF.ceiling_height_m, "If set, points this far above the floor "
                                             "are not obstacles either.", "m", ge=0.5, le=20.0)
    blind_margin_m: float = setting(_BOF.blind_margin_m, "Bins closer to the vehicle than the camera's minimum "
                                    "range plus its offset plus this never decay (they cannot be seen).", "m",
                                    ge=0.0, le=2.0)
    recentre_nearest: bool = setting(_BOF.recentre_nearest, "Re-centre by nearest bin (true) rather than "
                                     "trilinear interpolation.", "-")
    recentre_m: float = setting(_BOF.recentre_m, "Distance from the grid's centre at which it is resampled "
                                "around the vehicle.", "m", gt=0.0, le=2.0)
    known_survival_per_s: float = setting(_BOF.known_survival_per_s, "Knowledge of free space kept per second "
                                          "where the camera does not renew it: free space not confirmed for long "
                                          "becomes unknown.", "1/s", gt=0.0, le=1.0)
    known_erosion_mps: float = setting(_BOF.known_erosion_mps, "Speed at which known free space not renewed by "
                                       "the camera is eroded from its edges: at least the velocity estimate's "
                                       "largest bias (the map's drift against the world); 0 disables it.", "m/s",
                                       ge=0.0, le=1.0)
    known_erosion_after_s: float = setting(_BOF.known_erosion_after_s, "Knowledge younger than this is not "
                                           "eroded (its drift is inside the avoidance's margin).", "s", ge=0.0,
                                           le=60.0)
    height_anchor_s: float = setting(_BOF.height_anchor_s, "Time constant with which the vehicle's height in "
                                     "the map follows the floor (the ground distance), against the vertical "
                                     "velocity's bias; 0 integrates the vertical velocity alone.", "s", ge=0.0,
                                     le=60.0)
    floor_step_m: float = setting(_BOF.floor_step_m, "A disagreement between the floor and the integrated "
                                  "height larger than this is a step of the floor, not drift.", "m", gt=0.0,
                                  le=2.0)
    no_return_free_m: float = setting(_BOF.no_return_free_m, "Pixels without a return count as knowledge of free "
                                      "space up to this depth (as occupancy evidence only through "
                                      "p_no_return_occupied); 0 keeps such space unknown.", "m", ge=0.0, le=10.0)
    p_no_return_occupied: float = setting(_BOF.p_no_return_occupied, "P(an image block returns nothing | an occupied "
                                          "bin is on its rays), where the view goes on past a visible floor and "
                                          "within no_return_free_m: weak evidence of an empty bin (clears occupancy "
                                          "carried into an opening from a coarse far bin); 1 makes it knowledge "
                                          "only.", "-", gt=0.0, le=1.0)
    register_frames: bool = setting(_REG.enabled, "Register each depth frame onto a keyframe and move the "
                                    "vehicle's pose in the map by the shift: the velocity estimate's drift taken "
                                    "out of the memory where the camera sees surfaces that fix it "
                                    "(docs/occupancy.md).", "-")
    register_range_max_m: float = setting(_REG.range_max_m, "Points beyond this are not registered (depth noise "
                                          "grows with the square of the range).", "m", gt=0.5, le=10.0)
    register_min_information: float = setting(_REG.min_information, "A direction is corrected only where at least "
                                              "this many paired points' normals fix it.", "-", ge=5.0, le=10000.0)
    register_max_step_m: float = setting(_REG.max_step_m, "Largest correction per frame.", "m", gt=0.0, le=0.2)
    register_keep_fraction: float = setting(_REG.keep_fraction, "The keyframe is kept while this fraction of its own "
                                            "surface points is still in view.", "-", gt=0.0, lt=1.0)

    def to_region(self) -> Region:
        return Region(self.rho_max_m, self.d_rho_m, self.n_psi, self.z_min_m, self.z_max_m, self.d_z_m,
                      self.restricted_rho_m, self.restricted_z_min_m, self.restricted_z_max_m, self.boundary_width_m)

    def to_settings(self) -> BofSettings:
        """The filter's settings; the body's size comes from [avoidance] (see companiond/perception.py)."""
        fields = {name for name in BofSettings.__dataclass_fields__} - {"registration"}
        registration = RegistrationSettings(enabled=self.register_frames, range_max_m=self.register_range_max_m,
                                            min_information=self.register_min_information,
                                            max_step_m=self.register_max_step_m,
                                            keep_fraction=self.register_keep_fraction)
        return BofSettings(registration=registration, **{name: value for name, value in self if name in fields})


class AvoidanceConfig(Section):
    """Passive avoidance (21) with the known-free speed limit and the way planner, active repulsion (22),
    output limits (docs/occupancy.md)."""

    w_psi: float = setting(_AVOID.w_psi, "Cost per radian of direction away from the planned way ((21)'s w_psi).",
                           "1/rad", ge=0.0, le=1000.0)
    w_z: float = setting(_AVOID.w_z, "Cost per m/s of vertical speed changed ((21)'s w_z).", "s/m", ge=0.0, le=1000.0)
    w_rho: float = setting(_AVOID.w_rho, "Cost of stopping, scaled by the fraction of speed given up.", "-",
                           ge=0.0, le=1000.0)
    w_rho_blocked: float = setting(_AVOID.w_rho_blocked, "Cost of stopping where no way exists (below w_rho: no "
                                   "slide to nowhere).", "-", ge=0.0, le=1000.0)
    w_cmd: float = setting(_AVOID.w_cmd, "Cost per radian away from the operator's own direction.", "1/rad",
                           ge=0.0, le=1000.0)
    w_switch: float = setting(_AVOID.w_switch, "Cost per radian of changing side from the last choice (no "
                              "ping-pong).", "1/rad", ge=0.0, le=1000.0)
    max_deflection_deg: float = setting(_AVOID.max_deflection_deg, "Largest deviation from the operator's "
                                        "direction.", "deg", ge=0.0, le=180.0)
    horizon_s: float = setting(_AVOID.horizon_s, "A climb candidate's vertical travel is its speed times this.",
                               "s", gt=0.0, le=10.0)
    p_min: float = setting(_AVOID.p_min, "Bins above this occupancy are obstacles.", "-", ge=0.0, lt=1.0)
    known_min: float = setting(_AVOID.known_min, "Bins whose knowledge of free space is below this are unknown.",
                               "-", gt=0.0, le=1.0)
    body_radius_m: float = setting(_AVOID.body_radius_m, "Radius of the vehicle's body (a vertical cylinder).", "m",
                                   gt=0.05, le=2.0)
    body_half_height_m: float = setting(_AVOID.body_half_height_m, "Half-height of the body.", "m", gt=0.02, le=1.0)
    clearance_margin_m: float = setting(_AVOID.clearance_margin_m, "Kept between the body and the obstacles (each "
                                        "bin inflated by its half-diagonal) when planning.", "m", ge=0.0, le=1.0)
    hard_margin_m: float = setting(_AVOID.hard_margin_m, "A vehicle already inside the clearance margin may move "
                                   "as long as it keeps this.", "m", ge=0.0, le=1.0)
    squeeze_mps: float = setting(_AVOID.squeeze_mps, "Speed through a passage the body passes with the squeeze "
                                 "margin but not the clearance margin (a door).", "m/s", gt=0.0, le=1.0)
    squeeze_margin_m: float = setting(_AVOID.squeeze_margin_m, "A passage narrower than the clearance margin is "
                                      "flown only where the body keeps this on both sides (at least the hard "
                                      "margin); narrower, the vehicle waits in front of it (the camera's standoff).",
                                      "m", ge=0.0, le=1.0)
    opening_gate: bool = setting(_AVOID.opening_gate, "The width of the opening ahead as the depth frame measures "
                                 "it (1-2 cm; the map's bins blur a door's edges by up to a bin each) decides "
                                 "whether it is flown through (docs/occupancy.md, Openings); needs "
                                 "register_frames.", "-")
    opening_pass_m: float = setting(_AVOID.opening_pass_m, "Narrowest measured opening flown through; a narrower "
                                    "one the command leads into is refused and held off where the camera still "
                                    "sees both its sides. At least the body's diameter plus twice the hard "
                                    "margin.", "m", gt=0.1, le=5.0)
    opening_mouth_m: float = setting(_AVOID.opening_mouth_m, "In front of a passable opening, sides this far ahead "
                                     "of the body count as beside it: the vehicle goes on through rather than "
                                     "stop in the mouth.", "m", ge=0.0, le=2.0)
    opening_edges_measured: bool = setting(_AVOID.opening_edges_measured, "In front of and inside a passable "
                                           "opening measured in the last few seconds, the bins blurred into it "
                                           "near its sides (at the current height) give way to its measured sides: "
                                           "a 1.1 m door is flown as 1.1 m, not the 0.83-0.89 m the bins remember.",
                                           "-")
    opening_hold_extra_m: float = setting(_AVOID.opening_hold_extra_m, "A refused opening is approached no nearer "
                                          "than where the camera's view spans it, plus this.", "m", ge=0.0, le=3.0)
    vertical_margin_m: float = setting(_AVOID.vertical_margin_m, "Vertical clearance above and below the body.",
                                       "m", ge=0.0, le=1.0)
    centre_line_m: float = setting(_AVOID.centre_line_m, "Half-width of the path that must have been seen free.",
                                   "m", ge=0.0, le=1.0)
    flank_from_deg: float = setting(_AVOID.flank_from_deg, "Moving at least this far from the heading (backward), "
                                    "the body's whole width must have been seen free, not only the centre line.",
                                    "deg", ge=0.0, le=180.0)
    latency_s: float = setting(_AVOID.latency_s, "From a depth frame to the vehicle decelerating.", "s",
                               ge=0.0, le=2.0)
    brake_mps2: float = setting(_AVOID.brake_mps2, "Deceleration counted on to stop inside known free space.",
                                "m/s^2", gt=0.1, le=20.0)
    standoff_extra_m: float = setting(_AVOID.standoff_extra_m, "Stop this much beyond the camera's blind range "
                                      "from an obstacle in view.", "m", ge=0.0, le=2.0)
    start_run_m: float = setting(_AVOID.start_run_m, "From rest, a direction must be clear and known free this "
                                 "far (no creeping toward what the camera cannot see).", "m", ge=0.0, le=3.0)
    floor_margin_m: float = setting(_AVOID.floor_margin_m, "Bins within this of the floor are the floor.", "m",
                                    ge=0.0, le=1.0)
    goal_distance_m: float = setting(_AVOID.goal_distance_m, "The way planner's goal lies this far along the "
                                     "operator's direction.", "m", gt=0.2, le=10.0)
    look_rate_radps: float = setting(_AVOID.look_rate_radps, "Largest yaw rate the look adds to turn the camera "
                                     "toward space it must see (the operator's direction when not seen free, or "
                                     "where a way might be); 0: off, commands are then in the vehicle's yaw frame.",
                                     "rad/s", ge=0.0, le=3.0)
    look_gain_per_s: float = setting(_AVOID.look_gain_per_s, "The look's yaw rate per radian from its target.",
                                     "1/s", gt=0.0, le=20.0)
    look_max_deg: float = setting(_AVOID.look_max_deg, "The camera is never turned further than this from the "
                                  "operator's heading.", "deg", ge=0.0, le=179.0)
    look_deadband_deg: float = setting(_AVOID.look_deadband_deg, "A direction this close to the camera's axis "
                                       "needs no turn.", "deg", ge=0.0, le=90.0)
    look_release_deg: float = setting(_AVOID.look_release_deg, "A turn toward the operator's direction is kept "
                                      "while that direction stays this close to it.", "deg", ge=0.0, le=180.0)
    look_search_max_deg: float = setting(_AVOID.look_search_max_deg, "Searching for a way where none is known, "
                                         "the camera turns at most this far beside the operator's direction.",
                                         "deg", ge=0.0, le=179.0)
    look_dwell_s: float = setting(_AVOID.look_dwell_s, "A search holds each side this long before the other.",
                                  "s", ge=0.0, le=10.0)
    look_lead_overshoot_deg: float = setting(_AVOID.look_lead_overshoot_deg, "A turn toward the direction of "
                                             "motion first goes this far past it, then back (the path's far flank "
                                             "is seen before moving).", "deg", ge=0.0, le=90.0)
    unknown_cost: float = setting(_AVOID.unknown_cost, "Where to look: the plan through unknown space counts an "
                                  "unknown cell this many times its length (a wall's seen end is likelier a way "
                                  "than its unseen rest).", "-", ge=1.0, le=100.0)
    viewpoints: bool = setting(_AVOID.viewpoints, "Where no way is seen free, go where the camera can see past "
                               "what blocks it (a gap behind a wall's end), and first out of an obstacle's margin. "
                               "Off, the 1.2 m zig-zag's second gap is never found (docs/occupancy.md, "
                               "Viewpoints).", "-")
    stuck_after_s: float = setting(_AVOID.stuck_after_s, "A way followed this long without the vehicle getting "
                                   "progress_m further counts as none for as long again: it holds and searches (the "
                                   "motion rules would not fly it, and held still the estimate's drift is unseen), "
                                   "then tries it again.", "s",
                                   gt=0.0, le=600.0)
    progress_m: float = setting(_AVOID.progress_m, "What counts as getting further along a way (odometry).", "m",
                                gt=0.0, le=5.0)
    active_gain_mps: float = setting(_AVOID.active_gain_mps, "a of (22).", "m/s", ge=0.0, le=2.0)
    active_p_min: float = setting(_AVOID.active_p_min, "S_O of (22): bins of S_Rb above this occupancy.", "-",
                                  ge=0.0, lt=1.0)
    active_max_mps: float = setting(_AVOID.active_max_mps, "Cap on the repulsion.", "m/s", ge=0.0, le=2.0)
    max_speed_xy_mps: float = setting(_AVOID.max_speed_xy_mps, "Hard limit on the horizontal output.", "m/s",
                                      gt=0.0, le=5.0)
    max_speed_z_mps: float = setting(_AVOID.max_speed_z_mps, "Hard limit on the vertical output.", "m/s",
                                     gt=0.0, le=3.0)
    max_accel_mps2: float = setting(_AVOID.max_accel_mps2, "Rate limit of the output.", "m/s^2", gt=0.0, le=20.0)

    @model_validator(mode="after")
    def _opening_fits_the_body(self) -> AvoidanceConfig:
        check_opening_pass(self.opening_pass_m, self.body_radius_m, self.hard_margin_m)
        return self

    def to_settings(self) -> AvoidanceSettings:
        return replace(AvoidanceSettings(), **dict(self))


_CONTROL = ControlSettings()


class PerceptionConfig(Section):
    """The live loop: each depth frame updates the obstacle map and re-runs the avoidance (docs/architecture.md)."""

    hold_period_s: float = setting(
        0.1, "Without a depth frame this long, the map is still propagated and the avoidance re-run on what it "
        "remembers (camera lost or disabled), at this period.", "s", ge=0.01, le=1.0)
    command_velocity_mps: Vector3Mps = setting(
        (0.0, 0.0, 0.0), "The operator's command until the ground link exists: a constant velocity in the "
        "operator's frame (x forward, y right, z down). Zero: hold, with the active repulsion only.", "m/s")
    command_yaw_rate_radps: float = setting(0.0, "The operator's yaw rate, likewise.", "rad/s", ge=-2.0, le=2.0)
    worker_nice: int = setting(
        10, "The perception worker thread runs this much nicer than the event loop (and, where the daemon runs "
        "real-time, as an ordinary thread), so that the 500 Hz IMU path goes first when the cores are busy "
        "(docs/architecture.md). 0: the loop's own priority.", "-", ge=0, le=19)


class FlightLogConfig(Section):
    """The flight log (MCAP, docs/flight-log.md): raw inputs, configuration, outputs, health and events."""

    enabled: bool = setting(True, "Write a flight log of every run.", "-")
    directory: str = setting(
        "", "Directory of the log files: empty uses $LOGS_DIRECTORY (systemd's LogsDirectory=, "
        "/var/log/companiond); with neither, no log is written (said at start).", "path")
    map_depth: bool = setting(
        True, "Record every depth frame as the map read it (min-pooled to the grid, 160x120 by default, "
        "lossless): what `companiond replay` needs to replay the map and the avoidance bit for bit, at a "
        "quarter of a QVGA frame's bytes.", "-")
    depth_every: int = setting(
        30, "Also record every n-th depth frame the map used at the camera's resolution (lossless): once a "
        "second by default, to look at; 1 records all (the replay then needs no map_depth, and can replay "
        "another pooling), 0 none.", "-",
        ge=0, le=1000)
    max_file_mib: int = setting(256, "A file is finished and the next one begun at this size.", "MiB",
                                ge=1, le=65536)
    max_total_mib: int = setting(4096, "The oldest log files are deleted to keep all of them under this (0: "
                                 "never delete).", "MiB", ge=0, le=1048576)
    flush_period_s: float = setting(0.5, "The file is flushed at least this often: a kill -9 loses at most "
                                    "about this much.", "s", ge=0.05, le=10.0)
    compression: Literal["zstd", "lz4", "none"] = setting(
        "zstd", "Chunk compression (lossless): zstd at level 1 costs about 0.3 ms of the writer thread per QVGA "
        "depth frame for 106 kB; lz4 is as fast with 144 kB (docs/flight-log.md).", "-")
    compression_level: int = setting(1, "zstd level (higher: smaller files, more CPU; 3 is 5x the CPU of 1 for "
                                     "18 % less).", "-", ge=1, le=22)

    _directory_static = field_validator("directory")(optional_directory)

    @model_validator(mode="after")
    def _total_holds_a_file(self) -> FlightLogConfig:
        if self.max_total_mib and self.max_total_mib < self.max_file_mib:
            raise ValueError(f"max_total_mib ({self.max_total_mib}) is below max_file_mib ({self.max_file_mib})")
        return self


class ControlConfig(Section):
    """The near-hovering velocity controller and the attitude command loop (companiond/control.py)."""

    rate_hz: float = setting(_CONTROL.rate_hz, "Attitude commands per second while the FC is armed; must "
                             "keep well inside fc.params.command_timeout_ms.", "Hz", ge=10.0, le=500.0)
    mass_kg: float = setting(_CONTROL.mass_kg, "Vehicle mass.", "kg", gt=0.1, le=20.0)
    velocity_gain_per_s: Gain3 = setting(_CONTROL.velocity_gain_per_s, "K_d of a = K_d (v_d - v) on x, y, z of H.",
                                         "1/s")
    max_tilt_deg: float = setting(_CONTROL.max_tilt_deg, "Saturation of the roll and pitch "
                                  "set-points.", "deg", gt=1.0, le=45.0)
    airborne_distance_m: float = setting(_CONTROL.airborne_distance_m, "Estimated ground distance above which "
                                         "the vehicle counts as flying; below it the loop commands idle thrust.",
                                         "m", ge=0.0, le=5.0)
    idle_thrust_n: float = setting(_CONTROL.idle_thrust_n, "Thrust commanded while armed on the ground.", "N",
                                   ge=0.0, le=20.0)

    def to_settings(self) -> ControlSettings:
        return ControlSettings(self.rate_hz, self.mass_kg, self.velocity_gain_per_s, self.max_tilt_deg,
                               self.airborne_distance_m, self.idle_thrust_n)


class EmulatorConfig(Section):
    """Used by the "emulated" backends: the daemon starts `companiond-sim devices` itself."""

    seed: int = setting(1, "Noise seed of the emulated sensors.", "-", ge=0, le=2**31 - 1)
    motion: Literal["at-rest", "hover", "teleoperated", "tumble"] = setting(
        "at-rest", "What the emulated vehicle does: stand still, or replay from start-up a scripted flight "
        "(hover, or the paper's Fig. 7-like teleoperated profile) or the calibration tumble.", "-")
    battery_v: float = setting(12.4, "Battery voltage the emulated FC reports.", "V", ge=0.0, le=60.0)
    px4flow_messages: Literal["rad", "flow", "both"] = setting(
        "rad", "Which flow messages the emulated PX4Flow sends (OPTICAL_FLOW_RAD, OPTICAL_FLOW or both).", "-")
    start_timeout_s: float = setting(20.0, "How long to wait for the emulator to publish its ptys.", "s",
                                     ge=0.5, le=120.0)
    scene: str = setting("", "Scenario file (docs/scenarios.md) whose obstacles the emulated camera sees; empty: "
                         "four walls 4 m around the start.", "path")


class FcConfig(Section):
    backend: Literal["serial", "emulated"] = setting(
        "serial", 'Where the flight controller is: "serial" opens `port`; "emulated" starts the emulator '
        "on a pty and connects to it.", "-")
    port: str = setting("/dev/ttyUSB0", "Serial device of the flight controller (serial backend).", "path")
    baud: Literal[115200, 230400, 460800, 921600, 1000000, 1500000, 2000000] = setting(
        921600, "Serial baud rate; 500 Hz of 24-byte IMU frames need at least 230400.", "baud")
    imu_rate_hz: int = setting(500, "IMU rate the flight controller is expected to stream.", "Hz",
                               ge=50, le=2000)
    handshake_timeout_s: float = setting(2.0, "How long to wait for the FC's HelloAck and first IMU sample.",
                                         "s", ge=0.1, le=30.0)
    request_timeout_s: float = setting(0.1, "Wait for the answer to one request attempt.", "s",
                                       ge=0.005, le=5.0)
    request_retries: int = setting(3, "Further attempts after a request times out.", "-", ge=0, le=10)
    imu_timeout_s: float = setting(
        0.1, "IMU silence after which the link counts as lost and the daemon exits for systemd to restart.",
        "s", ge=0.01, le=5.0)
    max_write_buffer_bytes: int = setting(
        2048, "Attitude commands are dropped (and counted) while this much is still unsent.", "bytes",
        ge=64, le=65536)
    max_buffered_rx_bytes: int = setting(4096, "Cap on received bytes awaiting decoding.", "bytes",
                                         ge=128, le=1048576)
    params: FcParamsConfig = Field(default_factory=FcParamsConfig, description="Low-level FC settings.")


class Px4FlowConfig(Section):
    backend: Literal["serial", "emulated", "disabled"] = setting(
        "serial", 'Where the PX4Flow is: "serial" opens `port`, "emulated" uses the emulator, '
        '"disabled" flies without flow (the velocity estimate then drifts: for bench tests only).', "-")
    port: str = setting("/dev/ttyACM0", "Serial device of the PX4Flow (USB CDC-ACM, or a UART).", "path")
    baud: Literal[57600, 115200, 230400, 460800, 921600] = setting(
        115200, "UART baud rate (ignored over USB).", "baud")
    expected_rate_hz: float = setting(
        50.0, "BFLOW_RATE set on the sensor; longer gaps are counted. The firmware default of 10 Hz "
        "costs accuracy (docs/estimation.md).", "Hz", ge=1.0, le=400.0)
    stale_timeout_s: float = setting(1.0, "No flow message this long: the link is restarted.", "s",
                                     ge=0.1, le=10.0)
    mount_yaw_deg: Literal[0, 90, 180, 270] = setting(
        0, "Rotation of the sensor's x axis from the body x axis about Z_Q (clockwise seen from above).", "deg")
    sensor_compensates: bool = setting(
        False, "True if the firmware already removes rotation (BFLOW_GYRO_COM = 1): the integrated gyro is "
        "then not subtracted again.", "-")
    rad_timeout_s: float = setting(
        0.5, "OPTICAL_FLOW is used only when no OPTICAL_FLOW_RAD arrived for this long.", "s", ge=0.05, le=10.0)


_E = EstimatorSettings()


class CalibrationConfig(Section):
    """IMU calibration of model (3)-(4); `companiond calibrate accel` writes accel_scale and accel_offset_g."""

    accel_scale: Scale3 = setting(_E.accel_scale, "Accelerometer scale b_as per axis (1: no correction; the "
                                  "paper's Table I is [0.9963, 1.0053, 1.0098], for its own board only).", "-")
    accel_offset_g: OffsetG3 = setting(_E.accel_offset_g, "Accelerometer offset b_ao per axis (Table I: "
                                       "[0.0028, 0.0096, 0.0517]).", "g")
    fc_calibrated: bool = setting(_E.fc_calibrated, "The FC already sends calibrated accelerometer readings "
                                  "(PX4, ArduPilot): without a correction here it is not reported uncalibrated.",
                                  "-")
    gyro_offset_radps: Rate3 = setting(_E.gyro_offset_radps, "Gyro offset used until the first on-ground "
                                       "average completes.", "rad/s")


_RENAMED_ATTITUDE_KEYS = {
    "complementary_gain": "a per-sample gain; set time_constant_s in seconds instead (0.0015 at 500 Hz = 1.33 s)",
    "complementary_gain_ground": "set time_constant_ground_s in seconds instead (0.02 at 500 Hz = 0.1 s)",
    "acceleration_compensation_tau_s": "removed (it only ever echoed flow corrections); the accelerometer is "
                                       "discounted while |f| departs from g: accel_trusted_within_g",
    "acceleration_compensation_max_mps2": "removed with acceleration_compensation_tau_s",
}


def _refuse_renamed(data: Any, renamed: dict[str, str]) -> Any:
    """A key an earlier version had: say what replaced it rather than only "unknown key"."""
    if isinstance(data, dict):
        for key, hint in renamed.items():
            if key in data:
                raise ValueError(f"{key} is no longer a setting: {hint}")
    return data


class AttitudeConfig(Section):
    """The complementary filter (7)-(11), as time constants (any IMU rate)."""

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        return _refuse_renamed(data, _RENAMED_ATTITUDE_KEYS)

    time_constant_s: float = setting(_E.time_constant_s, "Time constant of the complementary filter (11) in "
                                     "flight: the per-step gain is dt / (tau + dt), at any IMU rate.", "s",
                                     gt=0.0, le=100.0)
    time_constant_ground_s: float = setting(_E.time_constant_ground_s, "On the ground while still: the vehicle "
                                            "is static, the accelerometer is trusted more.", "s", gt=0.0, le=100.0)
    still_s: float = setting(_E.still_s, "On the ground, motors off, this long without the gyro window seeing "
                             "motion counts as still.", "s", ge=0.0, le=60.0)
    accel_trusted_within_g: float = setting(_E.accel_trusted_within_g, "The accelerometer's tilt gets full weight "
                                            "while | |f| - g | is below this fraction of g...", "g", ge=0.0, le=1.0)
    accel_ignored_beyond_g: float = setting(_E.accel_ignored_beyond_g, "...and none beyond this (linear between).",
                                            "g", gt=0.0, le=2.0)
    gyro_bias_time_constant_s: float = setting(_E.gyro_bias_time_constant_s, "In flight the roll and pitch gyro "
                                               "offsets are also learned slowly from the tilt corrections (a "
                                               "restart in flight has no ground phase); 0 disables.", "s",
                                               ge=0.0, le=3600.0)
    correction_limit_deg: float = setting(_E.correction_limit_deg, "(11) acts on the difference between the "
                                          "accelerometer's tilt and the prediction limited to this: a short "
                                          "acceleration is mostly ignored, a slow error corrected at up to this / "
                                          "time_constant_s per second.", "deg", gt=0.0, le=90.0)

    @model_validator(mode="after")
    def _trust_band(self) -> AttitudeConfig:
        if self.accel_ignored_beyond_g <= self.accel_trusted_within_g:
            raise ValueError(f"accel_ignored_beyond_g ({self.accel_ignored_beyond_g:g}) must exceed "
                             f"accel_trusted_within_g ({self.accel_trusted_within_g:g})")
        return self


class VelocityConfig(Section):
    """Noise and gates of the velocity Kalman filter (13)-(19)."""

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        return _refuse_renamed(data, {"sonar_rate_max_gap_s": "removed: no rate is derived from successive sonar "
                                      "readings any more (it counted their noise twice)"})

    sigma_accel_xy_mps2: float = setting(_E.sigma_accel_xy_mps2, "Process noise of the horizontal acceleration "
                                         "input (vibration, attitude error).", "m/s^2", gt=0.0, le=20.0)
    sigma_accel_z_mps2: float = setting(_E.sigma_accel_z_mps2, "Process noise of the vertical acceleration input.",
                                        "m/s^2", gt=0.0, le=20.0)
    sigma_d_rate_mps: float = setting(_E.sigma_d_rate_mps, "Process noise of the ground distance (floor steps).",
                                      "m/s", gt=0.0, le=5.0)
    sigma_accel_offset_mps2_rtsec: float = setting(
        _E.sigma_accel_offset_mps2_rtsec, "Random walk of the accelerometer offsets in the on-ground form.",
        "m/s^2/sqrt(s)", gt=0.0, le=1.0)
    flow_sigma_mps: float = setting(_E.flow_sigma_mps, "Noise of one flow velocity (16) independent of the "
                                    "range (attitude error, vibration).", "m/s", gt=0.0, le=2.0)
    flow_sigma_radps: float = setting(_E.flow_sigma_radps, "Angular noise of the flow rate: adds this times "
                                      "the range; the total is scaled by sqrt(255 / quality).", "rad/s",
                                      ge=0.0, le=5.0)
    flow_min_quality: int = setting(_E.flow_min_quality, "Flow with a lower PX4Flow quality is not used.", "-",
                                    ge=0, le=255)
    flow_gate_chi2: float = setting(_E.flow_gate_chi2, "Chi-square gate on the flow innovation (2 dof); "
                                    "0 disables.", "-", ge=0.0, le=1000.0)
    flow_reacquire_after: int = setting(_E.flow_reacquire_after, "Consecutive gated-out flow measurements "
                                        "after which the velocity covariance is re-inflated.", "-", ge=1, le=10000)
    reacquire_sigma_v_mps: float = setting(_E.reacquire_sigma_v_mps, "Standard deviation the velocity is "
                                           "re-inflated to (flow or sonar re-acquisition, a long IMU gap).", "m/s",
                                           gt=0.0, le=10.0)
    sonar_min_m: float = setting(_E.sonar_min_m, "Sonar readings below this are not used.", "m", ge=0.0, le=5.0)
    sonar_max_m: float = setting(_E.sonar_max_m, "Sonar readings above this are not used.", "m", ge=0.1, le=10.0)
    sonar_sigma_m: float = setting(_E.sonar_sigma_m, "Noise of one sonar distance (18).", "m", gt=0.0, le=1.0)
    sonar_max_age_s: float = setting(_E.sonar_max_age_s, "A reading older than this (by the PX4Flow's clock) "
                                     "is not used; younger ones are applied at their own time.", "s",
                                     gt=0.0, le=5.0)
    sonar_reacquire_after: int = setting(_E.sonar_reacquire_after, "Consecutive gated-out sonar readings after "
                                         "which v_z and the distance are re-inflated.", "-", ge=1, le=10000)
    sonar_gate_chi2: float = setting(_E.sonar_gate_chi2, "Chi-square gate on the sonar innovation; 0 disables.",
                                     "-", ge=0.0, le=1000.0)
    max_dt_s: float = setting(_E.max_dt_s, "Longest IMU step integrated whole (the gyro at the new sample's "
                              "rate); a longer gap counts as this long.", "s", gt=0.0, le=5.0)
    gap_reset_s: float = setting(_E.gap_reset_s, "An IMU gap this long re-inflates the velocity and distance "
                                 "covariances (the prediction across it is meaningless).", "s", gt=0.0, le=10.0)

    @model_validator(mode="after")
    def _sonar_window(self) -> VelocityConfig:
        if self.sonar_min_m >= self.sonar_max_m:
            raise ValueError(f"sonar_min_m ({self.sonar_min_m:g}) must be below sonar_max_m ({self.sonar_max_m:g})")
        return self


class GroundConfig(Section):
    """The on-ground phase: form (19), zero-velocity pseudo-measurements, gyro-offset averaging."""

    zero_velocity_sigma_mps: float = setting(_E.zero_velocity_sigma_mps, "Noise of the zero-velocity "
                                             "pseudo-measurement.", "m/s", gt=0.0, le=1.0)
    zero_velocity_every: int = setting(_E.zero_velocity_every, "IMU samples between pseudo-measurements.", "-",
                                       ge=1, le=1000)
    ground_clearance_m: float = setting(_E.ground_clearance_m, "Sonar-to-floor distance when landed.", "m",
                                        ge=0.0, le=1.0)
    gyro_average_s: float = setting(_E.gyro_average_s, "tau_s: length of the gyro-offset average.", "s",
                                    ge=0.1, le=60.0)
    gyro_spread_radps: float = setting(_E.gyro_spread_radps, "Peak-to-peak gyro reading per axis above which "
                                       "the vehicle counts as moved and the average restarts.", "rad/s",
                                       gt=0.0, le=5.0)
    accel_spread_mps2: float = setting(_E.accel_spread_mps2, "Peak-to-peak |a| above which the average "
                                       "restarts.", "m/s^2", gt=0.0, le=50.0)


class EstimatorHealthConfig(Section):
    imu_stale_s: float = setting(_E.imu_stale_s, "IMU older than this is stale.", "s", gt=0.0, le=5.0)
    flow_stale_s: float = setting(_E.flow_stale_s, "In flight, no accepted flow for this long is stale.", "s",
                                  gt=0.0, le=60.0)
    range_stale_s: float = setting(_E.range_stale_s, "In flight, no accepted sonar for this long is stale.", "s",
                                   gt=0.0, le=60.0)
    divergence_sigma_v_mps: float = setting(_E.divergence_sigma_v_mps, "Velocity standard deviation above "
                                            "which the filter counts as diverged.", "m/s", gt=0.0, le=100.0)
    divergence_nis: float = setting(_E.divergence_nis, "Average normalised innovation above which the filter "
                                    "counts as diverged (consistent: about 1 for the sonar, 2 for the flow); "
                                    "below twice the gates, or it could never fire.", "-", gt=0.0, le=1e6)
    below_floor_m: float = setting(_E.below_floor_m, "A ground distance this far below ground_clearance_m "
                                   "counts as diverged.", "m", gt=0.0, le=5.0)
    nis_average_samples: float = setting(_E.nis_average_samples, "Length of that average.", "samples",
                                         ge=1.0, le=1e5)


class EstimatorConfig(Section):
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig, description="IMU calibration.")
    attitude: AttitudeConfig = Field(default_factory=AttitudeConfig, description="Complementary filter.")
    velocity: VelocityConfig = Field(default_factory=VelocityConfig, description="Velocity Kalman filter.")
    ground: GroundConfig = Field(default_factory=GroundConfig, description="On-ground phase.")
    health: EstimatorHealthConfig = Field(default_factory=EstimatorHealthConfig, description="Health bounds.")

    @model_validator(mode="after")
    def _divergence_can_fire(self) -> EstimatorConfig:
        # Each NIS enters the average clipped at twice its gate: at or above that, never diverged.
        for name in ("flow_gate_chi2", "sonar_gate_chi2"):
            gate = getattr(self.velocity, name)
            if gate > 0.0 and self.health.divergence_nis >= 2.0 * gate:
                raise ValueError(f"health.divergence_nis ({self.health.divergence_nis:g}) must be below twice "
                                 f"velocity.{name} ({2.0 * gate:g}): the average of clipped NIS values never "
                                 "reaches it, so divergence could never be detected")
        return self

    def to_settings(self, imu_rate_hz: float) -> EstimatorSettings:
        values: dict[str, Any] = {"imu_rate_hz": float(imu_rate_hz)}
        for _, section in self:
            values.update(dict(section))
        return EstimatorSettings(**values)  # a key the settings lack is a programming error: TypeError


class Config(Section):
    """The whole configuration of companiond."""

    @model_validator(mode="after")
    def _grid_fits_the_camera(self) -> Config:
        pooled = (self.camera.width // self.occupancy.grid_width_px
                  if self.occupancy.grid_width_px <= self.camera.width else 0)
        if not pooled or self.camera.width % self.occupancy.grid_width_px or \
                (self.occupancy.grid_width_px % self.occupancy.block_px) or \
                ((self.camera.height // pooled) % self.occupancy.block_px):
            raise ValueError(f"occupancy.grid_width_px ({self.occupancy.grid_width_px}) and block_px "
                             f"({self.occupancy.block_px}) must divide the camera's "
                             f"{self.camera.width}x{self.camera.height}")
        return self

    daemon: DaemonConfig = Field(default_factory=DaemonConfig, description="Process-wide settings.")
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig,
                                         description="Restart policy of restartable tasks.")
    fc: FcConfig = Field(default_factory=FcConfig, description="Flight-controller link.")
    px4flow: Px4FlowConfig = Field(default_factory=Px4FlowConfig, description="Optical flow and sonar.")
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig, description="State estimation.")
    camera: CameraConfig = Field(default_factory=CameraConfig, description="Depth camera.")
    occupancy: OccupancyConfig = Field(default_factory=OccupancyConfig, description="Obstacle state.")
    avoidance: AvoidanceConfig = Field(default_factory=AvoidanceConfig, description="Avoidance.")
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig, description="The perception loop.")
    control: ControlConfig = Field(default_factory=ControlConfig, description="Velocity control.")
    flight_log: FlightLogConfig = Field(default_factory=FlightLogConfig, description="The flight log.")
    emulator: EmulatorConfig = Field(default_factory=EmulatorConfig, description="Emulated devices.")
