"""Reading a configuration file: size, encoding and TOML checks, validation into one line per problem,
the machine-side check of daemon.runtime_dir, and writing the effective configuration back as TOML.

The models themselves live in companiond/config.py; this module is what turns a path into a
Config or a ConfigError (exit 78), never a traceback.
"""

from __future__ import annotations

import os
import posixpath
import reprlib
import stat
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from companiond.config import MAX_CONFIG_BYTES, Config, runtime_dir_static_problem


class ConfigError(Exception):
    """The configuration cannot be used; `problems` holds one line per problem."""

    def __init__(self, source: str, problems: list[str]):
        super().__init__(f"{source}: invalid configuration\n" + "\n".join(problems))
        self.source = source
        self.problems = problems


_INPUT_REPR = reprlib.Repr()
_INPUT_REPR.maxstring = 60
_INPUT_REPR.maxother = 60
_INPUT_REPR.maxlevel = 3
_INPUT_REPR.maxlong = 40
"""The offending value in an error line: short and bounded, so a 60 KB string or an array nested
900 deep still gives one readable line (a plain repr of the latter would itself recurse too deep)."""


def _clip(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _describe(error: Any) -> str:
    """One line for one pydantic error: `dotted.path: what is wrong (got value)`."""
    path = ".".join(_clip(str(part)) for part in error["loc"]) or "(top level)"
    if error["type"] == "extra_forbidden":
        return f"{path}: unknown key"
    if error["type"] == "missing":
        return f"{path}: required"
    if error["type"] == "value_error":
        return f"{path}: {error['msg'].removeprefix('Value error, ')}"
    value = error["input"]
    if isinstance(value, tuple):  # only _toml_types makes tuples: the file had an array
        value = list(value)
    return f"{path}: {error['msg']} (got {_INPUT_REPR.repr(value)})"


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate parsed TOML (or an equivalent dict); ConfigError with one line per problem."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, [_describe(e) for e in exc.errors()]) from None


def _read_config_text(path: Path) -> str:
    """The file's text, or ConfigError saying in one line why it cannot be a configuration.

    Reads at most MAX_CONFIG_BYTES + 1 bytes, so /dev/zero or a huge file is refused at once.
    """
    source = str(path)
    try:
        with path.open("rb") as handle:
            data = handle.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(source, [f"{path}: no such file"]) from None
    except IsADirectoryError:
        raise ConfigError(source, [f"{path}: is a directory, not a configuration file"]) from None
    except PermissionError:
        raise ConfigError(source, [f"{path}: cannot read: permission denied (running as uid {os.getuid()})"]) \
            from None
    except OSError as exc:
        raise ConfigError(source, [f"{path}: cannot read: {exc.strerror or exc}"]) from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(source, [f"{path}: larger than {MAX_CONFIG_BYTES // 1024} KiB: not a configuration file "
                                   "(every key written out is about 3 KB)"])
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ConfigError(source, [f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line}): "
                                   "a configuration is a TOML file, which is UTF-8"]) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML file; ConfigError on any problem (never a silent default, never a traceback)."""
    path = Path(path)
    text = _read_config_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"{path}: TOML syntax error: {exc}"]) from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(str(path), [f"{path}: TOML nested too deeply (arrays or inline tables inside each other "
                                      "hundreds of levels deep); no configuration key nests more than one array"]) \
            from None
    return parse_config(data, str(path))


def _file_kind(mode: int) -> str:
    """What a non-directory is, for messages: "a regular file", "a character device", ..."""
    for test, kind in ((stat.S_ISREG, "a regular file"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a directory"


def check_runtime_dir(config: Config) -> list[str]:
    """Problems that would stop `daemon.runtime_dir` from being created or used here; empty when usable.

    The filesystem half of the check (the model validator did the part decidable from the string):
    the path exists and is not a directory; a missing directory whose nearest existing ancestor is a
    file, a dangling symbolic link or not writable (so it cannot be created); an existing directory
    not writable; a symbolic link that leads under /proc, /sys or /dev. Each problem starts with
    "daemon.runtime_dir: ". The answer holds for this machine and this user only, so check-config
    calls it and the daemon calls it again at start-up, before creating the directory (exit 78 on
    problems, rather than a traceback from mkdir). Nothing is created or changed.
    """
    return directory_problems("daemon.runtime_dir", config.daemon.runtime_dir)


def flight_log_directory_problems(config: Config) -> list[str]:
    """The same check for `flight_log.directory` when the log is on and the directory is set. The daemon
    flies on without a log when it cannot write one, so check-config reports these as warnings."""
    flight_log = config.flight_log
    if not flight_log.enabled or not flight_log.directory:
        return []
    return directory_problems("flight_log.directory", flight_log.directory)


def flight_log_replay_problems(config: Config) -> list[str]:
    """What a flight log of this configuration could not do: replay the map bit for bit, without the map's
    frames (`map_depth`) and without every camera frame (`depth_every = 1`). A warning: it is allowed."""
    flight_log = config.flight_log
    if flight_log.enabled and not flight_log.map_depth and flight_log.depth_every != 1:
        return ["flight_log.map_depth is off and flight_log.depth_every is not 1: `companiond replay` will not "
                "have every frame the map read, so it cannot replay the map and the avoidance bit for bit"]
    return []


def directory_problems(key: str, value: str) -> list[str]:
    """What would stop the directory `value` (the setting `key`) from being created or written here."""
    static = runtime_dir_static_problem(value)
    if static is not None:  # only for a Config built without validation (model_construct)
        return [f"{key}: {static}"]
    path = Path(value)
    problems: list[str] = []
    resolved = os.path.realpath(path)
    resolved_problem = runtime_dir_static_problem(resolved)
    if resolved != posixpath.normpath(value) and resolved_problem is not None:
        problems.append(f"{key}: {value} leads through a symbolic link to {resolved}, which "
                        + resolved_problem.removeprefix(f"{resolved} "))
    uid = os.getuid()
    for candidate in (path, *path.parents):
        try:
            status = os.stat(candidate)
        except FileNotFoundError:
            if os.path.islink(candidate):
                problems.append(f"{key}: {path} cannot be created: {candidate} is a symbolic link to a missing "
                                f"target ({os.readlink(candidate)})")
                break
            continue
        except NotADirectoryError:  # a file further up: reported when the loop reaches it
            continue
        except PermissionError:
            problems.append(f"{key}: cannot look at {candidate}: permission denied on a parent directory "
                            f"(running as uid {uid})")
            break
        except OSError as exc:
            problems.append(f"{key}: cannot use {candidate}: {exc.strerror or exc}")
            break
        is_target = candidate == path
        if not stat.S_ISDIR(status.st_mode):
            if is_target:
                problems.append(f"{key}: {path} exists and is {_file_kind(status.st_mode)}, not a directory")
            else:
                problems.append(f"{key}: {path} cannot be created: {candidate} is {_file_kind(status.st_mode)}, "
                                "not a directory")
        elif not os.access(candidate, os.W_OK | os.X_OK):
            if is_target:
                problems.append(f"{key}: {path} is not writable (running as uid {uid})")
            else:
                problems.append(f"{key}: {path} cannot be created: {candidate} is not writable "
                                f"(running as uid {uid})")
        break
    return problems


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
