"""`companiond-sim`: emulated devices on ptys, speaking the real wire protocols.

    companiond-sim devices --fc-link /tmp/companiond/fc --px4flow-link /tmp/companiond/px4flow
    companiond-sim fc --link /tmp/companiond/fc          (the flight controller alone)
    companiond-sim devices --fc-link ... --camera-link /tmp/companiond/camera [--scene scenarios/x.toml]

All devices of one process share one motion source (`--motion`): `at-rest`, or a scripted
trajectory replayed from start-up (`hover`, `teleoperated`, or `tumble`: the vehicle turned onto
each face in turn, for `companiond calibrate accel`). stdout carries one JSON object per
line: first {"event": "ready", "ports": {...}}, then what the devices do (armed, disarmed,
failsafe, param_set), and {"event": "stopped", ...} on exit.

The camera (--camera-link) is a unix socket serving depth (and colour) frames of the scene
(`--scene`, a scenario file of docs/scenarios.md, or four walls 4 m around the start) rendered
from the same motion (sim/camera_emulator.py; wire format in drivers/xtion/stream_codec.py).

With --control-stdin, stdin carries one JSON command per line, the emulator's fault-injection and
RC-switch hooks: {"command": "arm"} / {"command": "disarm"} (as the pilot's switch would, bypassing
the link), {"command": "battery", "volts": 10.2}, {"command": "camera", "on": false} (the camera
stops sending frames, as an unplugged one; "on": true resumes), {"command": "stop"}. Each is answered with
{"event": "control", "command": ..., "ok": true|false}. End of stdin stops the emulator: the
daemon that started it holds the other end, so the devices go away when the daemon does.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
import time

from drivers.fc.messages import Param
from occupancy.geometry import DepthCamera
from sim import trajectory
from sim.camera_emulator import CameraEmulator, CameraServeStats, serve_camera
from sim.depth_camera import warm_up as warm_up_renderer
from sim.fc_emulator import FcEmulator, FcEmulatorSettings
from sim.imu_model import ImuErrorModel, ImuErrors
from sim.motion import AtRest, MotionSource, Playback
from sim.pty_port import Device, PtyPort, serve
from sim.px4flow_emulator import Px4FlowEmulator, Px4FlowEmulatorSettings
from sim.px4flow_model import Px4FlowModel
from sim.scene import SceneError

MOTIONS = ("at-rest", "hover", "teleoperated", "tumble")


def _emit(event: dict[str, object]) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def _motion(name: str, imu_rate_hz: int) -> MotionSource:
    if name == "at-rest":
        return AtRest()
    return Playback(getattr(trajectory, name)(rate_hz=imu_rate_hz))


def _control(fc: FcEmulator | None, line: bytes, stop: asyncio.Event,
             camera: CameraServeStats | None = None) -> dict[str, object]:
    """Apply one stdin command; the answer event."""
    try:
        request = json.loads(line)
        command = request["command"]
    except (ValueError, KeyError, TypeError) as exc:
        return {"event": "control", "ok": False, "error": f"not a command: {exc}"}
    answer: dict[str, object] = {"event": "control", "command": command, "ok": True}
    if command == "stop":
        stop.set()
    elif command == "camera":
        if camera is None or not isinstance(request.get("on"), bool):
            answer.update(ok=False, error="no camera emulated" if camera is None else 'needs "on": true|false')
        else:
            camera.paused = not request["on"]
    elif fc is None:
        answer.update(ok=False, error="no flight controller emulated")
    elif command == "arm":
        answer["ok"] = fc.pilot_arm()
    elif command == "disarm":
        fc.pilot_disarm()
    elif command == "battery" and isinstance(request.get("volts"), (int, float)):
        fc.set_battery_v(float(request["volts"]))
    else:
        answer.update(ok=False, error=f"unknown command or arguments: {request!r}")
    return answer


async def _read_control(fc: FcEmulator | None, stop: asyncio.Event, camera: CameraServeStats | None) -> None:
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    while line := await reader.readline():
        if line.strip():
            _emit(_control(fc, line, stop, camera))
    stop.set()  # end of stdin: the daemon that started us is gone


async def _run(args: argparse.Namespace) -> int:
    motion = _motion(args.motion, args.imu_rate_hz)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    ports: dict[str, PtyPort] = {}
    served: list[tuple[Device, PtyPort, float]] = []
    fc: FcEmulator | None = None
    try:
        if args.fc_link:
            settings = FcEmulatorSettings(imu_rate_hz=args.imu_rate_hz, battery_v=args.battery_v,
                                          battery_drain_v_per_s=args.battery_drain_v_per_min / 60.0)
            fc = FcEmulator(settings, motion, ImuErrorModel(ImuErrors(), settings.imu_rate_hz, args.seed),
                            on_event=_emit, start_armed=args.start_armed)
            fc.params[Param.COMMAND_TIMEOUT_MS] = float(args.command_timeout_ms)
            ports["fc"] = PtyPort(args.fc_link)
            served.append((fc, ports["fc"], 1.0 / settings.imu_rate_hz))
        if args.px4flow_link:
            flow = Px4FlowEmulator(Px4FlowModel(motion, seed=args.seed + 1),
                                   Px4FlowEmulatorSettings(args.px4flow_rate_hz, messages=args.px4flow_messages))
            ports["px4flow"] = PtyPort(args.px4flow_link)
            served.append((flow, ports["px4flow"], 1.0 / args.px4flow_rate_hz))
        try:
            camera = _camera(args, motion) if args.camera_link else None
        except (OSError, ValueError, SceneError) as exc:
            print(f"companiond-sim: camera: {exc}", file=sys.stderr)
            return 78
        camera_stats = CameraServeStats()
        if not served and camera is None:
            print("companiond-sim: no device to serve (give --fc-link, --px4flow-link and/or --camera-link)",
                  file=sys.stderr)
            return 2
        if camera is not None:
            # before any device streams: a cold numba compile holds the GIL for a second or more, and the
            # first frame's would stall this process's 500 Hz IMU stream (the daemon then loses the FC)
            warm_up_renderer()
        t0 = time.monotonic()  # system-wide CLOCK_MONOTONIC: another process can place itself on this timeline
        _emit({"event": "ready", "motion": args.motion, "t0_monotonic_s": t0,
               "ports": {name: {"pty": port.path, "link": str(port.link_path)} for name, port in ports.items()}
               | ({"camera": {"link": args.camera_link}} if camera else {})})
        if args.duration_s is not None:
            loop.call_later(args.duration_s, stop.set)
        async with asyncio.TaskGroup() as group:
            for device, port, period in served:
                group.create_task(serve(device, port, stop, period, t0=t0), name=f"serve-{port.path}")
            if camera is not None:
                group.create_task(serve_camera(camera, args.camera_link, stop, args.camera_rate_hz, time.monotonic,
                                               t0, camera_stats), name="serve-camera")
            if args.control_stdin:
                control = group.create_task(_read_control(fc, stop, camera_stats if camera else None),
                                            name="control-stdin")
                await stop.wait()
                control.cancel()
        report: dict[str, object] = {"event": "stopped"}
        if fc is not None:
            report.update(armed=fc.armed, rx=fc.rx_stats.as_dict(), attitude_ignored=fc.attitude_ignored)
        report["tx_bytes_dropped"] = {name: port.bytes_dropped for name, port in ports.items()}
        if camera is not None:
            report["camera"] = {"sent": camera_stats.sent, "dropped": camera_stats.dropped,
                                "clients": camera_stats.clients}
        _emit(report)
    finally:
        for port in ports.values():
            port.close()
    return 0


def _camera(args: argparse.Namespace, motion: MotionSource) -> CameraEmulator:
    """The emulated Xtion over the scene file's obstacles present from the start (or the default room)."""
    from sim.scene import load_scene, ned_from_scene, scene_obstacles, world_epochs, yaw_ned_from_scene

    camera = DepthCamera.xtion(args.camera_width)
    if not args.scene:
        return CameraEmulator(motion, camera, seed=args.seed + 2, colour=args.camera_colour)
    scene = load_scene(args.scene)
    start = ned_from_scene(scene.start.position_m)
    return CameraEmulator(motion, camera, world_epochs(scene_obstacles(scene))[0][1], seed=args.seed + 2,
                          colour=args.camera_colour, start_ned_m=(float(start[0]), float(start[1]), 0.0),
                          start_yaw_rad=yaw_ned_from_scene(scene.start.yaw_rad))


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=1, help="noise seed")
    parser.add_argument("--motion", choices=MOTIONS, default="at-rest", help="what the vehicle does")
    parser.add_argument("--imu-rate-hz", type=int, default=500)
    parser.add_argument("--battery-v", type=float, default=12.4, help="battery voltage at boot")
    parser.add_argument("--battery-drain-v-per-min", type=float, default=0.0,
                        help="how fast the battery voltage falls while armed")
    parser.add_argument("--control-stdin", action="store_true",
                        help="read JSON commands from stdin (arm, disarm, battery, stop); end of stdin stops")
    parser.add_argument("--command-timeout-ms", type=int, default=500)
    parser.add_argument("--start-armed", action="store_true", help="FC boots armed, as after a companion restart")
    parser.add_argument("--px4flow-rate-hz", type=float, default=50.0, help="BFLOW_RATE")
    parser.add_argument("--px4flow-messages", choices=("rad", "flow", "both"), default="rad")
    parser.add_argument("--duration-s", type=float, help="stop by itself after this long")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond-sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    devices = sub.add_parser("devices", help="emulated FC and/or PX4Flow sharing one motion source")
    devices.add_argument("--fc-link", help="symlink to create for the FC's pty (the daemon's fc.port)")
    devices.add_argument("--px4flow-link", help="symlink for the PX4Flow's pty (px4flow.port)")
    devices.add_argument("--camera-link", help="unix socket to serve the depth camera on (camera.port)")
    devices.add_argument("--camera-width", type=int, choices=(320, 640), default=320, help="QVGA or VGA")
    devices.add_argument("--camera-rate-hz", type=float, default=30.0)
    devices.add_argument("--no-camera-colour", dest="camera_colour", action="store_false",
                         help="depth only (no colour frames)")
    devices.add_argument("--scene", help="scenario file whose obstacles the camera sees (default: a 8 m room)")
    _common(devices)
    fc = sub.add_parser("fc", help="the emulated flight controller alone")
    fc.add_argument("--link", dest="fc_link", help="symlink to create for the pty (the daemon's fc.port)")
    fc.set_defaults(px4flow_link=None, camera_link=None)
    _common(fc)
    args = parser.parse_args(argv)
    try:
        return asyncio.run(_run(args))
    except KeyboardInterrupt:
        return 130
