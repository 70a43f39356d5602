"""Errors a user can act on.

Every error the program raises on purpose is a ``LioError``. The CLI prints its message on
one line (no traceback) and exits with ``exit_code``. Messages say what was wrong, where,
and what to change.
"""

from __future__ import annotations


class LioError(Exception):
    """Base of every error we raise on purpose."""

    exit_code = 2


class BagError(LioError):
    """The bag cannot be opened or read: missing path, not a bag, unsupported storage."""


class TopicError(LioError):
    """A required topic is not in the bag, or has the wrong message type."""


class LaserScanBag(TopicError):
    """The bag's LiDAR topic is a 2D sensor_msgs/LaserScan: ``lio run`` hands it to the 2D pipeline."""

    def __init__(self, message: str, topic: str) -> None:
        super().__init__(message)
        self.topic = topic


class LayoutError(LioError):
    """A PointCloud2 layout we cannot decode (big-endian, no x/y/z, sizes inconsistent)."""


class ConfigError(LioError):
    """The configuration is invalid: unknown key, bad value, unreadable file."""


class SensorError(LioError):
    """Sensor data contradicts the config: IMU units, gravity direction, extrinsics."""


class OutputError(LioError):
    """The output folder cannot be used: not writable, holds results, disk full."""


class TrajectoryError(LioError):
    """A trajectory file (TUM, KITTI) cannot be read or scored: the message names the line."""


class NothingMapped(LioError):
    """The run read the bag but mapped no scan: a failed run, not an empty success."""


class Interrupted(LioError):
    """A command was stopped by SIGINT (exit 130) or SIGTERM (exit 143), after saving what it could."""

    def __init__(self, message: str, signum: int = 2) -> None:
        super().__init__(message)
        self.signum = int(signum)
        self.exit_code = 128 + self.signum


class Cancelled(LioError):
    """The command that started a run (``lio batch``, ``lio tune``) asked it to stop: the run
    writes nothing and leaves its folder as it was."""
