"""The error hierarchy. Every error the CLI reports is a CompanionError with a one-line message."""

from __future__ import annotations

__all__ = [
    "CameraError",
    "CompanionError",
    "ConfigError",
    "FrameTimeoutError",
    "LinkError",
    "ModelError",
    "RecordingError",
    "ScenarioError",
    "first_line",
]


class CompanionError(Exception):
    """Root of every error companion raises on purpose. ``str(err)`` is one line for the user."""


class ConfigError(CompanionError):
    """A configuration file or value is wrong (names the file, the key path and what was expected)."""


class CameraError(CompanionError):
    """A frame source failed (device missing, unplugged, unsupported stream)."""


class FrameTimeoutError(CameraError):
    """No frame arrived within the configured timeout."""


class RecordingError(CameraError):
    """A recording (MCAP, RealSense bag) is missing, foreign, truncated or lacks what we need."""


class ModelError(CompanionError):
    """A detector model is missing or does not have the layout we need (names the file and the shapes)."""


class LinkError(CompanionError):
    """The MAVLink link failed (bad URL, socket error, key file problem)."""


class ScenarioError(CompanionError):
    """A simulation scenario file or name is wrong."""


def first_line(err: BaseException, limit: int | None = None) -> str:
    """The first line of an exception's text (onnxruntime and librealsense raise several lines), at most
    ``limit`` characters; the exception's type name when it has no text."""
    text = str(err).strip()
    line = text.splitlines()[0] if text else type(err).__name__
    return line if limit is None else line[:limit]
