"""The one interface of a depth camera, whatever is behind it (OpenNI2, or the simulator's stream).

The daemon's code after the source is the same for every backend: it enters the source, runs
`run()` as a restartable task (it raises `CameraLost` when frames stop), and takes frames from
`depth` (and `colour` for the video) as they come.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Protocol

from drivers.xtion.frames import ColourFrame, DepthFrame
from drivers.xtion.latest import LatestSlot


class CameraError(Exception):
    """The camera could not be opened or configured as asked (local: a missing library, a bad mode;
    remote: no device). The message says which."""


class CameraLost(CameraError):
    """Frames stopped: the device was unplugged, or nothing arrived for `stale_timeout_s`."""


@dataclass(frozen=True, slots=True)
class CameraStats:
    depth_frames: int
    """Depth frames handed to the daemon."""
    depth_dropped: int
    """Depth frames replaced before the daemon took them (it was busy: the newest wins)."""
    depth_gaps: int
    """Frames the device's counter skipped (lost before they reached the driver)."""
    colour_frames: int
    rejected: int
    """Frames refused at the edge (wrong size or format, a corrupt header), counted, not raised."""


class DepthSource(Protocol):
    depth: LatestSlot[DepthFrame]
    colour: LatestSlot[ColourFrame] | None
    """None when colour is not streamed."""

    async def __aenter__(self) -> DepthSource: ...

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        traceback: TracebackType | None) -> None: ...

    async def run(self) -> None:
        """Watch the stream; raises CameraLost when it stops (never returns otherwise)."""
        ...

    def stats(self) -> CameraStats: ...
