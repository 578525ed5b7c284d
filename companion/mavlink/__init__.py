"""The MAVLink link to PX4 and the ground station (pymavlink stays inside this package).

Public surface: ``MavLink`` (the daemon's link), ``ApproachCommand``, PX4 mode helpers in ``px4``, the
ground-station client ``GcsClient``. pymavlink itself is imported on first use, never at import time, and no
environment variable is read or set (see ``codec``).
"""

from companion.mavlink.commands import ApproachCommand
from companion.mavlink.gcs import GcsClient
from companion.mavlink.link import CommandQueue, MavLink
from companion.mavlink.px4 import (
    AutoSubMode,
    MainMode,
    MavResult,
    MavSeverity,
    decode_custom_mode,
    encode_custom_mode,
)

__all__ = ["ApproachCommand", "AutoSubMode", "CommandQueue", "GcsClient", "MainMode", "MavLink", "MavResult",
           "MavSeverity", "decode_custom_mode", "encode_custom_mode"]
