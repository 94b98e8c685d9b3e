"""companiond: the on-board daemon of a self-contained teleoperated quadrotor."""

__version__ = "0.1.0"
