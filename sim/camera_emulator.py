"""The emulated Xtion: renders the scene from the emulated vehicle's motion and serves the frames
on a unix socket in the format of drivers/xtion/stream_codec.py (what the daemon's "emulated"
camera backend reads).

The vehicle's pose is integrated from the motion source the FC and PX4Flow emulators share
(velocity in H and the yaw rate from the body rates), so the three devices see one flight. The
depth frame is the project's renderer (sim/depth_camera.py) with the structured-light noise of the
scenario harness; colour is a grey shading of the depth, enough for a video channel. Rendering runs
in a worker thread (the kernels are nogil), so the 500 Hz IMU stream of the same process keeps its
schedule. A client that does not keep up loses frames (counted), never the emulator's time line.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.xtion.stream_codec import KIND_COLOUR, KIND_DEPTH, encode_frame
from filters.frames import rot_z
from occupancy.geometry import DepthCamera
from sim.depth_camera import Box, DepthRenderer, World
from sim.motion import MotionSource
from sim.pty_port import ticks

NOISE_M_PER_M2 = 0.0015
"""The renderer's structured-light noise (1 sigma at 1 m), as the scenario harness flies."""


def default_room(half_size_m: float = 4.0, height_m: float = 2.6) -> World:
    """Four walls around the start (the vehicle starts in the middle, facing one) and a ceiling."""
    h, t = half_size_m, 0.15
    walls = (Box((h, -h, -height_m), (h + t, h, 0.0)), Box((-h - t, -h, -height_m), (-h, h, 0.0)),
             Box((-h, h, -height_m), (h, h + t, 0.0)), Box((-h, -h - t, -height_m), (h, -h, 0.0)),
             Box((-h, -h, -height_m - t), (h, h, -height_m)))
    return World(walls, floor_z_m=0.0)


@dataclass
class CameraPose:
    """Position (NED) and yaw of the vehicle, integrated from the motion source's kinematics."""

    position_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    t_s: float | None = None

    def advance(self, motion: MotionSource, t_s: float) -> tuple[float, float]:
        """Move to t_s; (roll, pitch) at t_s."""
        k = motion.kinematics(t_s)
        if self.t_s is not None and t_s > self.t_s:
            dt = t_s - self.t_s
            self.position_ned_m[:2] += (rot_z(self.yaw_rad) @ np.asarray(k.velocity_h_mps, dtype=float))[:2] * dt
            _, q, r = k.angular_rate_q_radps
            self.yaw_rad += (q * math.sin(k.roll_rad) + r * math.cos(k.roll_rad)) / math.cos(k.pitch_rad) * dt
        self.position_ned_m[2] = -k.height_m
        self.t_s = t_s
        return k.roll_rad, k.pitch_rad


class CameraEmulator:
    """Frames of the scene at time t, encoded for the wire."""

    def __init__(self, motion: MotionSource, camera: DepthCamera, world: World | None = None, seed: int = 0,
                 colour: bool = True, start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 start_yaw_rad: float = 0.0):
        self._motion = motion
        self._renderer = DepthRenderer(camera, world or default_room(), NOISE_M_PER_M2, 0.0, seed)
        self._colour = colour
        self.pose = CameraPose(np.array(start_ned_m, dtype=float), start_yaw_rad)
        self.index = 0
        self._range_max_mm = camera.range_max_m * 1000.0

    def frames(self, t_s: float) -> list[bytes]:
        roll, pitch = self.pose.advance(self._motion, t_s)
        depth = self._renderer.render(self.pose.position_ned_m, self.pose.yaw_rad, roll, pitch)
        t_us = int(round(t_s * 1e6))
        out = [encode_frame(KIND_DEPTH, self.index, t_us, depth)]
        if self._colour:
            grey = np.where(depth > 0, 255.0 - depth * (200.0 / self._range_max_mm), 0.0).astype(np.uint8)
            out.append(encode_frame(KIND_COLOUR, self.index, t_us, np.repeat(grey[:, :, None], 3, axis=2)))
        self.index += 1
        return out


@dataclass
class CameraServeStats:
    sent: int = 0
    dropped: int = 0
    """Frames not written to a client whose socket still held the previous ones."""
    clients: int = 0
    paused: bool = False
    """Fault injection (the emulator's stdin, {"command": "camera", "on": false}): no frames, as unplugged."""


async def serve_camera(emulator: CameraEmulator, path: str | os.PathLike[str], stop: asyncio.Event, rate_hz: float,
                       now_s, t0: float, stats: CameraServeStats | None = None) -> None:
    """Serve frames at rate_hz on the unix socket `path` (replacing a stale one) until `stop`."""
    stats = stats or CameraServeStats()
    clients: set[asyncio.StreamWriter] = set()
    link = Path(path)
    link.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        link.unlink()

    async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        clients.add(writer)
        stats.clients += 1
        with contextlib.suppress(ConnectionError, OSError):
            await reader.read()  # the daemon sends nothing: this returns when it goes
        clients.discard(writer)
        writer.close()

    server = await asyncio.start_unix_server(on_client, path=str(link))
    try:
        async for t in ticks(stop, 1.0 / rate_hz, now_s, t0):
            if stats.paused:
                continue
            frames = await asyncio.to_thread(emulator.frames, t)
            size = sum(len(f) for f in frames)
            for writer in list(clients):
                if writer.transport.get_write_buffer_size() > size:  # still sending an older frame
                    stats.dropped += 1
                    continue
                for frame in frames:
                    writer.write(frame)
                stats.sent += 1
    finally:
        server.close()
        for writer in clients:
            writer.close()
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
