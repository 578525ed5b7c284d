"""Pure parts of the MAVLink package: PX4 modes, framing, signing keys, retry cache, state interpolation."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.domain import VehicleState
from companion.errors import LinkError
from companion.geometry import quat_from_euler, yaw_from_quat
from companion.mavlink.codec import Codec, iter_frame_spans
from companion.mavlink.commands import CommandDecision, RetryCache
from companion.mavlink.history import StateHistory, interpolate_state
from companion.mavlink.px4 import (
    TYPE_MASK_POSITION_VELOCITY_YAW,
    TYPE_MASK_POSITION_YAW,
    AutoSubMode,
    MainMode,
    decode_custom_mode,
    encode_custom_mode,
    mode_name,
)
from companion.mavlink.signing import load_signing_key
from companion.mavlink.transport import parse_url

# ------------------------------------------------------------------------------------------------ px4


@pytest.mark.parametrize("main", list(MainMode))
def test_custom_mode_round_trips_every_main_mode(main: MainMode) -> None:
    assert decode_custom_mode(encode_custom_mode(main, 0)) == (main, 0)


@pytest.mark.parametrize("sub", list(AutoSubMode))
def test_custom_mode_round_trips_every_auto_sub_mode(sub: AutoSubMode) -> None:
    assert decode_custom_mode(encode_custom_mode(MainMode.AUTO, sub)) == (MainMode.AUTO, sub)


def test_custom_mode_puts_main_in_bits_16_to_23_and_sub_in_24_to_31() -> None:
    assert encode_custom_mode(6, 0) == 0x00060000  # OFFBOARD
    assert encode_custom_mode(4, 3) == 0x03040000  # AUTO_LOITER
    assert mode_name(*decode_custom_mode(0x03040000)) == "AUTO_LOITER"
    assert mode_name(3) == "POSCTL" and mode_name(6) == "OFFBOARD" and mode_name(77, 1) == "MODE_77_1"


@given(st.integers(0, 255), st.integers(0, 255))
def test_custom_mode_round_trips_any_byte_pair(main: int, sub: int) -> None:
    assert decode_custom_mode(encode_custom_mode(main, sub)) == (main, sub)


def test_type_masks_ignore_velocity_acceleration_and_yaw_rate_only() -> None:
    assert TYPE_MASK_POSITION_YAW == 0b0000_1001_1111_1000 == 2552
    assert TYPE_MASK_POSITION_VELOCITY_YAW == 0b0000_1001_1100_0000 == 2496


# ------------------------------------------------------------------------------------------------ urls


def test_urls_parse_and_bad_ones_raise_a_link_error_naming_the_url() -> None:
    assert str(parse_url("udp:0.0.0.0:14540")) == "udpin:0.0.0.0:14540"
    assert parse_url("udpout:127.0.0.1:14550").kind == "udpout"
    for bad in ("udpin:127.0.0.1", "tcp:127.0.0.1", "serial:ttyACM0", "udpin:127.0.0.1:x",
                "udpout:127.0.0.1:0", "foo:1.2.3.4:5", "udpout:127.0.0.1:1_4540", "udpout:127.0.0.1:+14540",
                "udpout:127.0.0.1: 14540", "udpout:127.0.0.1:\u0661\u0664\u0665\u0664\u0660"):  # (int() takes these)
        with pytest.raises(LinkError, match="mavlink url"):
            parse_url(bad)


# ------------------------------------------------------------------------------------------------ codec


def test_codec_round_trips_a_setpoint_and_counts_garbage() -> None:
    tx, rx = Codec(1, 191), Codec(1, 1)
    frame = tx.set_position_target_local_ned(1234, 1, 1, 1, TYPE_MASK_POSITION_YAW, (1.0, -2.0, -3.5),
                                              (0.0, 0.0, 0.0), 0.25)
    frames = rx.decode(b"\x00\x01garbage" + frame + frame[:7])
    assert len(frames) == 1
    m = frames[0].msg
    assert (m.x, m.y, m.z, m.yaw, m.type_mask, m.coordinate_frame) == (1.0, -2.0, -3.5, 0.25, 2552, 1)
    assert (frames[0].src_system, frames[0].src_component) == (1, 191)
    assert rx.stats.garbage_bytes >= 9


@given(st.binary(max_size=400), st.binary(max_size=40))
def test_a_good_frame_survives_any_garbage_around_it(before: bytes, after: bytes) -> None:
    rx = Codec(1, 1)
    good = Codec(255, 190).statustext(6, "hello")
    frames = rx.decode(before + good + after)
    assert any(f.msg.get_type() == "STATUSTEXT" and f.raw == good for f in frames)


def test_a_stray_marker_claiming_an_unknown_message_does_not_swallow_the_next_frame() -> None:
    good = Codec(255, 190).statustext(6, "hello")
    # v2 header: payload length 20, no flags, seq, sys, comp, msg id 0xABCDEF (not in the dialect)
    stray = bytes([0xFD, 20, 0, 0, 0, 1, 1, 0xEF, 0xCD, 0xAB])
    frames = Codec(1, 1).decode(stray + good + b"\x00" * 20)
    assert [f.msg.get_type() for f in frames] == ["STATUSTEXT"]


def test_frame_spans_skip_a_marker_whose_frame_would_run_past_the_end() -> None:
    assert list(iter_frame_spans(b"\xfd\xff" + b"\x00" * 20)) == []


def test_importing_companion_mavlink_does_not_touch_the_environment() -> None:
    code = ("import os, sys; before = dict(os.environ); import companion.mavlink; "
            "assert 'pymavlink' not in sys.modules; "
            "from companion.mavlink.codec import Codec; Codec(1, 191); "
            "assert dict(os.environ) == before; assert 'pymavlink.mavutil' not in sys.modules")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


# ------------------------------------------------------------------------------------------------ signing


def _key_file(tmp: Path, data: bytes, mode: int = 0o600) -> Path:
    p = tmp / "k"
    p.write_bytes(data)
    p.chmod(mode)
    return p


def test_signing_key_loads_from_raw_bytes_and_from_hex(tmp_path: Path) -> None:
    key = bytes(range(32))
    assert load_signing_key(_key_file(tmp_path, key)) == key
    assert load_signing_key(_key_file(tmp_path, key.hex().encode() + b"\n")) == key


def test_signing_key_readable_by_others_is_refused_without_showing_the_key(tmp_path: Path) -> None:
    key = b"\x41" * 32
    with pytest.raises(LinkError, match=r"0644.*chmod 600") as info:
        load_signing_key(_key_file(tmp_path, key.hex().encode(), 0o644))
    assert key.hex() not in str(info.value) and "AAAA" not in str(info.value)


def test_signing_key_of_the_wrong_length_or_missing_is_refused(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="32 raw bytes or 64 hex"):
        load_signing_key(_key_file(tmp_path, b"short"))
    with pytest.raises(LinkError, match="not found"):
        load_signing_key(tmp_path / "nope")


# ------------------------------------------------------------------------------------------------ retries


def test_retry_cache_answers_retries_and_duplicates_but_not_new_commands() -> None:
    c = RetryCache(retry_window_s=3.0, duplicate_window_s=0.5)
    key, p = (255, 190, 31010), (1.0, 0, 0, 0, 0, 0, 0)
    d = CommandDecision(0)
    assert c.lookup(key, p, 0, 0) is None
    c.remember(key, p, 0, 0, d)
    assert c.lookup(key, p, 0, 400_000_000) == d  # duplicate
    assert c.lookup(key, p, 1, 1_000_000_000) == d  # retry
    assert c.lookup(key, p, 0, 2_000_000_000) is None  # confirmation restarted: new command
    assert c.lookup(key, (0.0, 0, 0, 0, 0, 0, 0), 2, 1_100_000_000) is None  # other params
    assert c.lookup(key, p, 5, 9_000_000_000) is None  # too late


def test_a_late_arm_retry_after_an_abort_is_still_a_repeat_of_the_arm() -> None:
    c = RetryCache(retry_window_s=3.0, duplicate_window_s=0.5)
    key = (255, 190, 31010)
    arm, abort = (1.0, 0, 0, 0, 0, 0, 0), (0.0, 0, 0, 0, 0, 0, 0)
    c.remember(key, arm, 0, 0, CommandDecision(0))
    c.remember(key, abort, 0, 200_000_000, CommandDecision(0))
    late = c.lookup(key, arm, 1, 400_000_000)  # not acted on, and not told "accepted": the abort came after
    assert late is not None and late.result == 1 and late.reason is not None and "superseded" in late.reason
    assert c.lookup(key, abort, 0, 300_000_000) == CommandDecision(0)  # the abort's own duplicate


def test_a_retry_of_a_command_padded_with_nan_is_still_a_repeat() -> None:
    """Ground stations fill unused parameters with NaN; NaN != NaN as floats, so a retry never matched its
    first copy and a late arm retry after an abort re-armed."""
    c = RetryCache(retry_window_s=3.0, duplicate_window_s=0.5)
    key = (255, 190, 31010)
    nan6 = (float("nan"),) * 6

    def arm() -> tuple[float, ...]:
        return (1.0, *(float(x) for x in nan6))  # new float objects each time, as decoded from the wire

    c.remember(key, arm(), 0, 0, CommandDecision(0))
    assert c.lookup(key, arm(), 1, 100_000_000) == CommandDecision(0)
    c.remember(key, (0.0, *nan6), 0, 200_000_000, CommandDecision(0))
    late = c.lookup(key, arm(), 2, 400_000_000)
    assert late is not None and late.reason is not None and "superseded" in late.reason


# ------------------------------------------------------------------------------------------------ history


def _state(t_ns: int, x: float, yaw: float) -> VehicleState:
    return VehicleState(t_ns, (x, 2.0 * x, -10.0), (x, 0.0, 0.0), quat_from_euler(0.0, 0.0, yaw))


@given(st.floats(0.0, 1.0), st.floats(-3.0, 3.0), st.floats(-1.5, 1.5))
def test_interpolation_lerps_position_and_slerps_yaw(f: float, yaw0: float, dyaw: float) -> None:
    a, b = _state(1_000, 0.0, yaw0), _state(2_000, 1.0, yaw0 + dyaw)
    t = 1_000 + round(f * 1_000)
    s = interpolate_state(a, b, t)
    frac = (t - 1_000) / 1_000
    assert s.t_ns == t
    assert s.p_ned_m[0] == pytest.approx(frac, abs=1e-9) and s.p_ned_m[1] == pytest.approx(2 * frac, abs=1e-9)
    err = math.remainder(yaw_from_quat(s.q_ned_frd) - (yaw0 + frac * dyaw), 2 * math.pi)
    assert abs(err) < 1e-6


def test_history_returns_none_before_its_start_and_the_newest_state_after_its_end() -> None:
    h = StateHistory(maxlen=3)
    assert h.at(5) is None and h.latest() is None
    for i in range(5):
        h.append(_state(i * 100, float(i), 0.0))
    h.append(_state(50, 99.0, 0.0))  # out of order: dropped
    assert len(h) == 3 and h.latest().t_ns == 400  # type: ignore[union-attr]
    assert h.at(199) is None
    assert h.at(250).p_ned_m[0] == pytest.approx(2.5)  # type: ignore[union-attr]
    assert h.at(300).p_ned_m[0] == 3.0  # type: ignore[union-attr]
    assert h.at(10_000).t_ns == 400  # type: ignore[union-attr]
    # with an age limit, a frame later than the newest state by more than the limit gets no pose at all
    assert h.at(500, max_age_ns=100).t_ns == 400  # type: ignore[union-attr]
    assert h.at(501, max_age_ns=100) is None
    # inside the history it interpolates only across a gap no longer than the limit (positions lost in between
    # would make the straight line a guess)
    assert h.at(250, max_age_ns=100).p_ned_m[0] == pytest.approx(2.5)  # type: ignore[union-attr]
    assert h.at(250, max_age_ns=99) is None
    assert h.at(300, max_age_ns=1).p_ned_m[0] == 3.0  # type: ignore[union-attr]  # (a sample itself)
