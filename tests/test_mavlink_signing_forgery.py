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


def test_a_signed_command_seen_on_one_port_is_a_replay_on_the_other() -> None:
    """The daemon's two ports (autopilot and ground station) share one replay table (``MavLink.start``)."""
    from companion.mavlink.signing import signing_timestamp_now

    key = bytes(range(32))
    table: dict[tuple[int, int, int], int] = {}
    main = Codec(1, 191, signing_key=key, signing_timestamp=signing_timestamp_now(), link_id=0,
                 signing_streams=table)
    gcs_port = Codec(1, 191, signing_key=key, signing_timestamp=signing_timestamp_now(), link_id=1,
                     signing_streams=table)
    gcs = Codec(255, 190, signing_key=key, signing_timestamp=signing_timestamp_now())
    arm = gcs.command_long(1, 191, 31010, 0, (1.0,))
    assert [f.msg.param1 for f in gcs_port.decode(arm)] == [1.0]
    assert gcs_port.decode(arm) == [] and main.decode(arm) == []
    assert main.stats.rejected_signature == 1


def test_our_signing_timestamp_follows_the_clock_so_an_old_capture_is_no_new_stream(caplog) -> None:  # type: ignore[no-untyped-def]
    """pymavlink accepts a new signed stream up to one minute behind *our* timestamp; if that only counted
    our frames since start-up, a capture from hours ago would pass on a fresh port."""
    from companion.mavlink.signing import signing_timestamp_now

    key = bytes(range(32))
    hours_ago = signing_timestamp_now() - 100_000 * 3600 * 3
    ours = Codec(1, 191, signing_key=key, signing_timestamp=hours_ago)  # started three hours ago
    for _ in range(10):
        ours.heartbeat(18, 8, 0, 0, 3)
    capture = Codec(255, 190, signing_key=key, signing_timestamp=hours_ago + 100_000 * 60,
                    signing_clock=False).command_long(1, 191, 31010, 0, (1.0,))
    with caplog.at_level("WARNING", logger="companion.mavlink.codec"):
        assert ours.decode(capture) == [] and ours.stats.rejected_signature == 1
    assert "behind ours" in caplog.text and "ground station's clock" in caplog.text
