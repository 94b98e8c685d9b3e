"""`companiond-sim`: emulated devices on ptys, speaking the real wire protocols.

    companiond-sim fc --link /tmp/companiond/fc

prints one JSON object per line on stdout: first {"event": "ready", "pty": ..., "link": ...}, then
what the device does (armed, disarmed, failsafe, param_set), and {"event": "stopped", ...} on exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys

from drivers.fc.messages import Param
from sim.fc_emulator import FcEmulator, FcEmulatorSettings
from sim.imu_model import ImuErrorModel, ImuErrors
from sim.motion import AtRest
from sim.pty_port import PtyPort, serve


def _emit(event: dict[str, object]) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


async def _run_fc(args: argparse.Namespace) -> int:
    settings = FcEmulatorSettings(imu_rate_hz=args.imu_rate_hz, battery_v=args.battery_v)
    emulator = FcEmulator(settings, AtRest(), ImuErrorModel(ImuErrors(), settings.imu_rate_hz, args.seed),
                          on_event=_emit, start_armed=args.start_armed)
    emulator.params[Param.COMMAND_TIMEOUT_MS] = float(args.command_timeout_ms)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    with PtyPort(args.link) as port:
        _emit({"event": "ready", "pty": port.path, "link": str(args.link) if args.link else None})
        if args.duration_s is not None:
            loop.call_later(args.duration_s, stop.set)
        await serve(emulator, port, stop, period_s=1.0 / settings.imu_rate_hz)
        _emit({"event": "stopped", "armed": emulator.armed, "rx": emulator.rx_stats.as_dict(),
               "tx_bytes_dropped": port.bytes_dropped})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="companiond-sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="device", required=True)
    fc = sub.add_parser("fc", help="emulated flight controller on a pty")
    fc.add_argument("--link", help="create this symlink to the pty (the daemon's fc.port)")
    fc.add_argument("--seed", type=int, default=1, help="noise seed")
    fc.add_argument("--imu-rate-hz", type=int, default=500)
    fc.add_argument("--battery-v", type=float, default=12.4)
    fc.add_argument("--command-timeout-ms", type=int, default=500)
    fc.add_argument("--start-armed", action="store_true", help="boot armed, as after a companion restart")
    fc.add_argument("--duration-s", type=float, help="stop by itself after this long")
    args = parser.parse_args(argv)
    try:
        return asyncio.run(_run_fc(args))
    except KeyboardInterrupt:
        return 130
