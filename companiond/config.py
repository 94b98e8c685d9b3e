"""The configuration tree: one frozen pydantic model, loaded from TOML, never silently defaulted.

Every field carries a description, a unit ("-" when dimensionless) and bounds; docs/config.md is
generated from these models (`python -m companiond.config_docs`). A file that is missing, not valid
TOML, or that fails validation raises ConfigError with one line per problem, naming the dotted path.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.fc.messages import PARAM_BOUNDS, Param

EX_CONFIG = 78
"""sysexits.h: configuration error. systemd is told not to restart on it (RestartPreventExitStatus)."""


def setting(default: Any, description: str, unit: str, **bounds: float) -> Any:
    """A config field: default, description, unit and bounds (ge/gt/le/lt) in one place."""
    return Field(default, description=description, json_schema_extra={"unit": unit}, **bounds)


class Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class DaemonConfig(Section):
    log_level: Literal["debug", "info", "warning", "error"] = setting(
        "info", "Lowest severity written to stderr (journald).", "-")
    status_period_s: float = setting(
        1.0, "How often the health summary is logged and sent to systemd as STATUS=.", "s", ge=0.1, le=60.0)
    shutdown_timeout_s: float = setting(
        1.5, "Budget for the staged shutdown after SIGTERM/SIGINT before transports are closed regardless.",
        "s", ge=0.1, le=10.0)
    runtime_dir: str = setting(
        "/tmp/companiond", "Directory for run-time files (links to emulated devices).", "path")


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
    command_timeout_ms: float | None = _param_setting(
        Param.COMMAND_TIMEOUT_MS, "The FC's own failsafe: armed and no attitude command this long -> land.", "ms")
    thrust_max_n: float | None = _param_setting(Param.THRUST_MAX_N, "Thrust ceiling the FC enforces.", "N")

    def as_params(self) -> dict[Param, float]:
        return {Param[name.upper()]: value for name, value in self if value is not None}


class FcEmulatorConfig(Section):
    """Used only with fc.backend = "emulated": the daemon starts `companiond-sim fc` itself."""

    seed: int = setting(1, "Noise seed of the emulated IMU.", "-", ge=0, le=2**31 - 1)
    battery_v: float = setting(12.4, "Battery voltage the emulator reports.", "V", ge=0.0, le=60.0)
    start_timeout_s: float = setting(10.0, "How long to wait for the emulator to publish its pty.", "s",
                                     ge=0.5, le=60.0)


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
    emulator: FcEmulatorConfig = Field(default_factory=FcEmulatorConfig, description="Emulated FC backend.")


class Config(Section):
    """The whole configuration of companiond."""

    daemon: DaemonConfig = Field(default_factory=DaemonConfig, description="Process-wide settings.")
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig,
                                         description="Restart policy of restartable tasks.")
    fc: FcConfig = Field(default_factory=FcConfig, description="Flight-controller link.")


class ConfigError(Exception):
    """The configuration cannot be used; `problems` holds one line per problem."""

    def __init__(self, source: str, problems: list[str]):
        super().__init__(f"{source}: invalid configuration\n" + "\n".join(problems))
        self.source = source
        self.problems = problems


def _describe(error: dict[str, Any]) -> str:
    path = ".".join(str(part) for part in error["loc"]) or "(top level)"
    if error["type"] == "extra_forbidden":
        return f"{path}: unknown key"
    if error["type"] == "missing":
        return f"{path}: required"
    if error["type"] == "value_error":
        return f"{path}: {error['msg'].removeprefix('Value error, ')}"
    return f"{path}: {error['msg']} (got {error['input']!r})"


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, [_describe(e) for e in exc.errors()]) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML file; ConfigError on any problem (never a silent default)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), [f"{path}: no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), [f"{path}: cannot read: {exc}"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"{path}: TOML syntax error: {exc}"]) from None
    return parse_config(data, str(path))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(config: BaseModel) -> str:
    """The effective configuration as TOML; unset optional values are written as comments."""
    lines: list[str] = []

    def section(model: BaseModel, prefix: str) -> None:
        scalars = [(k, v) for k, v in model if not isinstance(v, BaseModel)]
        if prefix:
            lines.extend(["", f"[{prefix}]"])
        for key, value in scalars:
            lines.append(f"# {key} = (unset)" if value is None else f"{key} = {_toml_value(value)}")
        for key, value in model:
            if isinstance(value, BaseModel):
                section(value, f"{prefix}.{key}" if prefix else key)

    section(config, "")
    return "\n".join(lines).lstrip("\n") + "\n"
