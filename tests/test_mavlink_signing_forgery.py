"""Signing: a forged frame must not poison the real sender's signing stream (pymavlink records the stream
timestamp before it verifies the signature; our codec checks the signature first)."""

from __future__ import annotations

from companion.mavlink.codec import Codec
from companion.mavlink.px4 import MavCmd

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))
T0 = 10_000_000  # signing timestamps, 10 us units


def test_a_forged_future_frame_does_not_block_the_real_ground_stations_signed_command():
    daemon = Codec(1, 191, signing_key=KEY, signing_timestamp=T0)
    forger = Codec(255, 190, signing_key=WRONG, signing_timestamp=T0 + 10_000_000)  # 100 s in the future
    gcs = Codec(255, 190, signing_key=KEY, signing_timestamp=T0 + 100)
    forged = forger.command_long(1, 191, int(MavCmd.USER_1), 0, (0.0,))
    real = gcs.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,))
    assert daemon.decode(forged) == []
    assert daemon.stats.rejected_signature == 1
    got = daemon.decode(real)
    assert len(got) == 1 and got[0].msg.get_type() == "COMMAND_LONG" and got[0].msg.param1 == 1.0


def test_a_forged_command_glued_before_a_real_one_does_not_hide_it():
    daemon = Codec(1, 191, signing_key=KEY, signing_timestamp=T0)
    forger = Codec(255, 190, signing_key=WRONG, signing_timestamp=T0 + 50)
    gcs = Codec(255, 190, signing_key=KEY, signing_timestamp=T0 + 100)
    data = forger.command_long(1, 191, int(MavCmd.USER_1), 0, (0.0,)) + gcs.command_long(
        1, 191, int(MavCmd.USER_1), 0, (1.0,))
    got = daemon.decode(data)
    assert [(f.msg.get_type(), f.msg.param1) for f in got] == [("COMMAND_LONG", 1.0)]


def test_forged_telemetry_in_the_future_does_not_block_later_signed_commands():
    """A wrongly keyed STATUSTEXT may pass as unsigned telemetry, but must not move the sender's stream."""
    daemon = Codec(1, 191, signing_key=KEY, signing_timestamp=T0)
    forger = Codec(255, 190, signing_key=WRONG, signing_timestamp=T0 + 10_000_000)
    gcs = Codec(255, 190, signing_key=KEY, signing_timestamp=T0 + 100)
    daemon.decode(forger.statustext(6, "forged"))
    got = daemon.decode(gcs.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,)))
    assert [f.msg.get_type() for f in got] == ["COMMAND_LONG"]
