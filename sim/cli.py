"""`companiond-sim`: emulated devices on ptys, speaking the real wire protocols.

    companiond-sim devices --fc-link /tmp/companiond/fc --px4flow-link /tmp/companiond/px4flow
    companiond-sim fc --link /tmp/companiond/fc          (the flight controller alone)

All devices of one process share one motion source (`--motion`): `at-rest`, or a scripted
trajectory replayed from start-up (`hover`, `teleoperated`, or `tumble`: the vehicle turned onto
each face in turn, for `companiond calibrate accel`). stdout carries one JSON object per
line: first {"event": "ready", "ports": {...}}, then what the devices do (armed, disarmed,
failsafe, param_set), and {"event": "stopped", ...} on exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
import time

from drivers.fc.messages import Param
from sim import trajectory
from sim.fc_emulator import FcEmulator, FcEmulatorSettings
from sim.imu_model import ImuErrorModel, ImuErrors
from sim.motion import AtRest, MotionSource, Playback
from sim.px4flow_emulator import Px4FlowEmulator, Px4FlowEmulatorSettings
from sim.px4flow_model import Px4FlowModel
from sim.pty_port import PtyPort, serve

MOTIONS = ("at-rest", "hover", "teleoperated", "tumble")


def _emit(event: dict[str, object]) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def _motion(name: str, imu_rate_hz: int) -> MotionSource:
    if name == "at-rest":
        return AtRest()
    return Playback(getattr(trajectory, name)(rate_hz=imu_rate_hz))


async def _run(args: argparse.Namespace) -> int:
    motion = _motion(args.motion, args.imu_rate_hz)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    ports: dict[str, PtyPort] = {}
    served = []
    try:
        if args.fc_link:
            settings = FcEmulatorSettings(imu_rate_hz=args.imu_rate_hz, battery_v=args.battery_v)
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
        if not served:
            print("companiond-sim: no device to serve (give --fc-link and/or --px4flow-link)", file=sys.stderr)
            return 2
        t0 = time.monotonic()  # system-wide CLOCK_MONOTONIC: another process can place itself on this timeline
        _emit({"event": "ready", "motion": args.motion, "t0_monotonic_s": t0,
               "ports": {name: {"pty": port.path, "link": str(port.link_path)} for name, port in ports.items()}})
        if args.duration_s is not None:
            loop.call_later(args.duration_s, stop.set)
        async with asyncio.TaskGroup() as group:
            for device, port, period in served:
                group.create_task(serve(device, port, stop, period, t0=t0), name=f"serve-{port.path}")
        report: dict[str, object] = {"event": "stopped"}
        if args.fc_link:
            report.update(armed=fc.armed, rx=fc.rx_stats.as_dict())
        report["tx_bytes_dropped"] = {name: port.bytes_dropped for name, port in ports.items()}
        _emit(report)
    finally:
        for port in ports.values():
            port.close()
    return 0


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=1, help="noise seed")
    parser.add_argument("--motion", choices=MOTIONS, default="at-rest", help="what the vehicle does")
    parser.add_argument("--imu-rate-hz", type=int, default=500)
    parser.add_argument("--battery-v", type=float, default=12.4)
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
    _common(devices)
    fc = sub.add_parser("fc", help="the emulated flight controller alone")
    fc.add_argument("--link", dest="fc_link", help="symlink to create for the pty (the daemon's fc.port)")
    fc.set_defaults(px4flow_link=None)
    _common(fc)
    args = parser.parse_args(argv)
    try:
        return asyncio.run(_run(args))
    except KeyboardInterrupt:
        return 130
