"""PX4 custom modes and the MAVLink constants we use (no pymavlink needed).

PX4 packs its flight mode into HEARTBEAT.custom_mode as ``union px4_custom_mode { struct { uint16_t reserved;
uint8_t main_mode; uint8_t sub_mode; }; uint32_t data; }`` (PX4 ``src/modules/commander/px4_custom_mode.h``),
so on a little-endian wire the main mode is bits 16-23 and the sub mode bits 24-31.
"""

from __future__ import annotations

import enum

__all__ = [
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED",
    "MAV_MODE_FLAG_SAFETY_ARMED",
    "TYPE_MASK_POSITION_VELOCITY_YAW",
    "TYPE_MASK_POSITION_YAW",
    "AutoSubMode",
    "LandedState",
    "MainMode",
    "MavAutopilot",
    "MavCmd",
    "MavComponent",
    "MavFrame",
    "MavResult",
    "MavSeverity",
    "MavState",
    "MavType",
    "decode_custom_mode",
    "encode_custom_mode",
    "mode_name",
]


class MainMode(enum.IntEnum):
    """PX4_CUSTOM_MAIN_MODE_*."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8
    SIMPLE = 9
    TERMINATION = 10


class AutoSubMode(enum.IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO_* (sub modes of MainMode.AUTO)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


class MavCmd(enum.IntEnum):
    DO_SET_MODE = 176
    COMPONENT_ARM_DISARM = 400
    USER_1 = 31010  # our approach arm (param1 = 1) / abort (param1 = 0)


class MavResult(enum.IntEnum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


class MavSeverity(enum.IntEnum):
    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class MavType(enum.IntEnum):
    GENERIC = 0
    QUADROTOR = 2
    GCS = 6
    ONBOARD_CONTROLLER = 18


class MavAutopilot(enum.IntEnum):
    GENERIC = 0
    PX4 = 12
    INVALID = 8


class MavState(enum.IntEnum):
    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5


class MavComponent(enum.IntEnum):
    AUTOPILOT1 = 1
    MISSIONPLANNER = 190
    ONBOARD_COMPUTER = 191


class MavFrame(enum.IntEnum):
    LOCAL_NED = 1


class LandedState(enum.IntEnum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_VTOL_STATE_MC = 3

# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore".
_VX, _VY, _VZ = 8, 16, 32
_AX, _AY, _AZ = 64, 128, 256
_YAW_RATE = 2048
TYPE_MASK_POSITION_YAW = _VX | _VY | _VZ | _AX | _AY | _AZ | _YAW_RATE  # 0x09F8 = 2552
TYPE_MASK_POSITION_VELOCITY_YAW = _AX | _AY | _AZ | _YAW_RATE  # 0x09C0 = 2496
TYPE_MASK_X_IGNORE, TYPE_MASK_Y_IGNORE, TYPE_MASK_Z_IGNORE = 1, 2, 4
TYPE_MASK_VELOCITY_IGNORE = _VX | _VY | _VZ
TYPE_MASK_YAW_IGNORE = 1024


def encode_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode for a PX4 (main, sub) mode."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ValueError(f"PX4 modes are bytes, got main={main_mode} sub={sub_mode}")
    return (main_mode << 16) | (sub_mode << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """A readable PX4 mode name such as ``OFFBOARD``, ``POSCTL`` or ``AUTO_LOITER``."""
    try:
        main = MainMode(main_mode)
    except ValueError:
        return f"MODE_{main_mode}_{sub_mode}"
    if main is MainMode.AUTO:
        try:
            return f"AUTO_{AutoSubMode(sub_mode).name}"
        except ValueError:
            return f"AUTO_{sub_mode}"
    return main.name
