"""What leaves the camera driver: depth and colour frames with the device's and the daemon's time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class DepthFrame:
    """One depth image."""

    depth_mm: np.ndarray
    """(height, width) uint16 millimetres along the optical axis; 0 = no data. Read-only: the frame
    may be shared by several consumers (the map, the flight log)."""
    t_device_us: int
    """The camera's own timestamp (OpenNI2's frame timestamp, microseconds since its stream began)."""
    t_rx_s: float
    """When the daemon received it, on the daemon's clock (monotonic seconds)."""
    index: int
    """The device's frame counter: a jump of more than 1 is a frame the device or the transport lost."""


@dataclass(frozen=True, slots=True)
class ColourFrame:
    """One colour image, for the operator's video."""

    rgb: np.ndarray
    """(height, width, 3) uint8, RGB order. Read-only."""
    t_device_us: int
    """The camera's own timestamp, microseconds."""
    t_rx_s: float
    """When the daemon received it, monotonic seconds."""
    index: int
    """The device's frame counter."""


def read_only(array: np.ndarray) -> np.ndarray:
    """The same array, marked read-only (no copy)."""
    array.flags.writeable = False
    return array
