"""TCP and serial MAVLink links: URL parsing, stream reassembly, a real loopback TCP "autopilot" and a
pseudo-terminal standing in for the flight controller's serial port."""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import os
import tty
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import MavlinkConfig
from companion.domain import Setpoint
from companion.errors import LinkError
from companion.mavlink import MavLink
from companion.mavlink.codec import Codec, DecodedFrame
from companion.mavlink.px4 import MainMode, MavAutopilot, MavState, MavType, encode_custom_mode
from companion.mavlink.transport import StreamDecoder, make_transport, parse_url


def run_async(fn: Callable[..., Awaitable[None]]) -> Callable[..., None]:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        asyncio.run(asyncio.wait_for(fn(*args, **kwargs), 10.0))
    return wrapper


async def wait_until(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end and not cond():
        await asyncio.sleep(0.01)
    return cond()


def px4_heartbeat(codec: Codec) -> bytes:
    return codec.heartbeat(int(MavType.QUADROTOR), int(MavAutopilot.PX4), 1 | 128,
                           encode_custom_mode(int(MainMode.POSCTL)), int(MavState.ACTIVE))


def decode_all(codec: Codec, data: bytes) -> list[DecodedFrame]:
    return codec.decode(data)


# ------------------------------------------------------------------------------------------------ urls


def test_tcp_and_serial_urls_parse_like_mavproxy_spells_them() -> None:
    assert str(parse_url("tcp:127.0.0.1:5760")) == "tcp:127.0.0.1:5760"
    assert parse_url("tcpin:0.0.0.0:0").kind == "tcpin"
    assert parse_url("tcp:[::1]:5760").host == "::1"
    u = parse_url("serial:/dev/ttyACM0:921600")
    assert (u.kind, u.device, u.baud) == ("serial", "/dev/ttyACM0", 921600)
    assert parse_url("/dev/ttyTHS1:921600") == parse_url("serial:/dev/ttyTHS1:921600")
    assert parse_url("/dev/ttyUSB0,57600").baud == 57600
    assert parse_url("/dev/ttyUSB0").baud is None
    by_path = "/dev/serial/by-path/platform-3610000.usb-usb-0:2.1:1.0"
    assert parse_url(by_path).device == by_path
    assert str(parse_url("udp:0.0.0.0:14540")) == "udpin:0.0.0.0:14540"


@pytest.mark.parametrize("bad", ["tcp:127.0.0.1", "tcp:127.0.0.1:0", "tcp:host:x", "tcpin:a:b:1",
                                 "serial:ttyACM0", "/dev/ttyACM0:123", "serial:/dev/ttyACM0,fast", "COM3",
                                 "foo:1.2.3.4:5", "udpin:127.0.0.1"])
def test_bad_urls_raise_one_line_link_errors_naming_the_url(bad: str) -> None:
    with pytest.raises(LinkError, match="mavlink url") as info:
        parse_url(bad)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------------- stream framing


def sample_stream() -> tuple[bytes, int]:
    """Frames with stray markers and garbage between them; returns (bytes, number of frames)."""
    tx = Codec(1, 1)
    frames = [px4_heartbeat(tx), tx.statustext(6, "\xfd\xfe in the text"),
              tx.local_position_ned(10, (1.0, -2.0, -3.0), (0.0, 0.0, 0.0)),
              tx.attitude_quaternion(10, (1.0, 0.0, 0.0, 0.0))]
    garbage = [b"", b"\xfd\x09\x00", b"\x00\x01\xfe\xff", b"\xfd\xf0\x01junk"]
    # a stray marker holds the frames behind it until its own length has arrived: pad the end
    out = b"".join(g + f for g, f in zip(garbage, frames, strict=True)) + b"\x00" * 300
    return out, len(frames)


def test_frames_split_at_every_byte_are_each_decoded_once() -> None:
    data, n = sample_stream()
    dec = StreamDecoder(Codec(1, 191))
    got: list[DecodedFrame] = []
    for b in data:
        got += dec.feed(bytes([b]), ("dev", 0))
    assert [f.msg.get_type() for f in got] == ["HEARTBEAT", "STATUSTEXT", "LOCAL_POSITION_NED",
                                               "ATTITUDE_QUATERNION"]
    assert len(got) == n and dec.codec.stats.frames == n
    assert dec.pending(("dev", 0)) == 0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 400), max_size=8), st.binary(max_size=40))
def test_any_split_of_a_stream_decodes_the_same_frames_as_the_whole(cuts: list[int], tail: bytes) -> None:
    data, _ = sample_stream()
    data += tail + b"\x00" * 300  # padding completes any candidate the tail started
    one_shot = Codec(1, 191)
    whole = [f.raw for f in decode_all(one_shot, data)]
    dec = StreamDecoder(Codec(1, 191))
    got: list[bytes] = []
    prev = 0
    for c in [*sorted(min(c, len(data)) for c in cuts), len(data)]:
        got += [f.raw for f in dec.feed(data[prev:c], ("a", 1))]
        prev = c
    assert got == whole
    # the counters mean what they mean for a datagram (garbage_bytes aside: Codec.decode counts the garbage
    # before an unknown-id frame twice)
    assert dataclasses.replace(dec.codec.stats, garbage_bytes=0) == dataclasses.replace(one_shot.stats,
                                                                                         garbage_bytes=0)


KEY_OURS, KEY_OTHER = bytes(range(32)), bytes(range(1, 33))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.binary(max_size=6)), min_size=1, max_size=6),
       st.lists(st.integers(0, 600), max_size=10))
def test_signed_commands_split_anywhere_are_accepted_once_and_foreign_ones_refused(
        parts: list[tuple[bool, bool, bytes]], cuts: list[int]) -> None:
    ours = Codec(255, 190, signing_key=KEY_OURS, signing_timestamp=10**9)
    other = Codec(254, 190, signing_key=KEY_OTHER, signing_timestamp=10**9)
    data = b"".join((ours if mine else other).command_long(1, 191, 31010, 0, (1.0,)) if cmd
                    else (ours if mine else other).statustext(6, "\xfd\xfe") + junk
                    for mine, cmd, junk in parts) + b"\x00" * 300
    one_shot = Codec(1, 191, signing_key=KEY_OURS)
    whole = [f.raw for f in one_shot.decode(data)]
    dec = StreamDecoder(Codec(1, 191, signing_key=KEY_OURS))
    got: list[bytes] = []
    prev = 0
    for c in [*sorted(min(c, len(data)) for c in cuts), len(data)]:
        got += [f.raw for f in dec.feed(data[prev:c], ("a", 1))]
        prev = c
    assert got == whole
    assert dec.codec.stats.rejected_signature == one_shot.stats.rejected_signature
    # commands must be signed with our key; other messages with a foreign signature pass as unsigned
    assert dec.codec.stats.rejected_signature == sum(1 for mine, cmd, _ in parts if cmd and not mine)
    assert sum(1 for f in got if f[7] == 76) == sum(1 for mine, cmd, _ in parts if cmd and mine)


def test_a_stray_marker_waits_for_its_bytes_and_then_does_not_hide_the_next_frame() -> None:
    frame = px4_heartbeat(Codec(1, 1))
    dec = StreamDecoder(Codec(1, 191))
    assert dec.feed(b"\xfd\xff\x00" + frame, ("a", 1)) == []  # 255-byte payload: cannot judge yet
    got = dec.feed(b"\x00" * 270, ("a", 1))
    assert [f.raw for f in got] == [frame]
    assert dec.codec.stats.bad_frames + dec.codec.stats.unknown_frames == 1  # the stray marker


def test_streams_of_two_connections_are_reassembled_separately() -> None:
    a, b = px4_heartbeat(Codec(1, 1)), px4_heartbeat(Codec(2, 1))
    dec = StreamDecoder(Codec(1, 191))
    assert dec.feed(a[:7], ("x", 1)) == [] and dec.feed(b[:5], ("y", 2)) == []
    assert [f.src_system for f in dec.feed(a[7:], ("x", 1)) + dec.feed(b[5:], ("y", 2))] == [1, 2]


# ------------------------------------------------------------------------------------------------- tcp


class FakeAutopilot:
    """A loopback TCP server that speaks for system 1 component 1 (as PX4 SITL / mavlink-router do)."""

    def __init__(self) -> None:
        self.codec = Codec(1, 1)
        self.rx = StreamDecoder(Codec(1, 1))
        self.frames: list[DecodedFrame] = []
        self.port = 0
        self.connections = 0
        self._server: asyncio.Server | None = None
        self._writers: list[asyncio.StreamWriter] = []
        self._hb: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._client, "127.0.0.1", self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._hb = asyncio.create_task(self._heartbeats())

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self._writers.append(writer)
        peer = writer.get_extra_info("peername")
        while data := await reader.read(4096):
            self.frames += self.rx.feed(data, peer)

    async def _heartbeats(self) -> None:
        while True:
            frame = px4_heartbeat(self.codec)
            for w in self._writers:  # split each frame across two writes: the link must reassemble it
                w.write(frame[:5])
                await w.drain()
                await asyncio.sleep(0.002)
                w.write(frame[5:])
            await asyncio.sleep(0.05)

    async def stop(self) -> None:
        if self._hb is not None:
            self._hb.cancel()
        if self._server is not None:
            self._server.close()
        for w in self._writers:
            w.close()
        self._writers.clear()
        if self._server is not None:
            await self._server.wait_closed()

    def types(self) -> list[str]:
        return [f.msg.get_type() for f in self.frames]


@run_async
async def test_tcp_link_sees_the_autopilot_and_its_setpoints_reach_the_server() -> None:
    ap = FakeAutopilot()
    await ap.start()
    try:
        async with MavLink.from_url(f"tcp:127.0.0.1:{ap.port}") as link:
            assert await wait_until(lambda: (s := link.autopilot_status()) is not None and s.connected)
            assert link.autopilot_status().mode_name == "POSCTL"  # type: ignore[union-attr]
            assert await wait_until(lambda: "HEARTBEAT" in ap.types())  # introduced itself on connect
            await link.send_setpoint(Setpoint(0, (1.5, -2.0, -10.0), 0.5))
            assert await wait_until(lambda: "SET_POSITION_TARGET_LOCAL_NED" in ap.types())
            sp = next(f.msg for f in ap.frames if f.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
            assert (sp.x, sp.y, sp.z, sp.yaw) == pytest.approx((1.5, -2.0, -10.0, 0.5))
            assert link.decode_stats["bad_frames"] == 0 and link.decode_stats["garbage_bytes"] == 0
    finally:
        await ap.stop()


@run_async
async def test_tcp_link_reconnects_when_the_server_comes_back_and_logs_the_outage_once(
        caplog: pytest.LogCaptureFixture) -> None:
    ap = FakeAutopilot()
    await ap.start()
    cfg = MavlinkConfig(url=f"tcp:127.0.0.1:{ap.port}", heartbeat_timeout_s=0.3)
    try:
        async with MavLink(cfg) as link:
            assert await wait_until(lambda: (s := link.autopilot_status()) is not None and s.connected)
            with caplog.at_level(logging.INFO, logger="companion.mavlink.transport"):
                await ap.stop()
                assert await wait_until(lambda: not link.autopilot_status().connected)  # type: ignore
                await asyncio.sleep(0.5)  # several refused reconnects
                await link.send_setpoint(Setpoint(0, (0.0, 0.0, -5.0), 0.0))  # dropped, no error
                await ap.start()  # same port
                assert await wait_until(lambda: link.autopilot_status().connected, 3.0)  # type: ignore
                assert await wait_until(lambda: "HEARTBEAT" in ap.types())
            warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
            assert len(warnings) == 1 and "connection lost" in warnings[0].getMessage()
            assert any("connected after" in r.getMessage() for r in caplog.records)
            assert ap.connections == 2
    finally:
        await ap.stop()


@run_async
async def test_tcp_link_started_before_its_server_connects_when_the_server_appears() -> None:
    ap = FakeAutopilot()
    await ap.start()
    await ap.stop()  # a port that nobody listens on now
    async with MavLink.from_url(f"tcp:127.0.0.1:{ap.port}") as link:
        assert link.autopilot_status() is None
        await ap.start()
        try:
            assert await wait_until(lambda: link.autopilot_status() is not None, 4.0)
        finally:
            await ap.stop()


@run_async
async def test_tcpin_link_greets_a_client_and_hears_its_heartbeat() -> None:
    async with MavLink.from_url("tcpin:127.0.0.1:0") as link:
        reader, writer = await asyncio.open_connection("127.0.0.1", link.local_port())
        rx = StreamDecoder(Codec(1, 1))
        got: list[DecodedFrame] = []
        while not got:
            got += rx.feed(await asyncio.wait_for(reader.read(4096), 2.0), ("s", 0))
        assert got[0].msg.get_type() == "HEARTBEAT" and got[0].src_component == 191
        writer.write(px4_heartbeat(Codec(1, 1)))
        assert await wait_until(lambda: link.autopilot_status() is not None)
        writer.close()


# ---------------------------------------------------------------------------------------------- serial


@run_async
async def test_serial_link_on_a_pty_exchanges_frames_with_the_other_end() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    ap = Codec(1, 1)
    rx = StreamDecoder(Codec(1, 1))
    got: list[DecodedFrame] = []
    loop = asyncio.get_running_loop()

    def readable() -> None:
        got.extend(rx.feed(os.read(master, 4096), ("pty", 0)))

    loop.add_reader(master, readable)
    try:
        async with MavLink.from_url(f"serial:{path}:115200") as link:
            frame = px4_heartbeat(ap)
            for i in range(0, len(frame), 4):  # a UART hands over a few bytes at a time
                os.write(master, frame[i:i + 4])
                await asyncio.sleep(0.001)
            assert await wait_until(lambda: link.autopilot_status() is not None)
            await link.send_setpoint(Setpoint(0, (3.0, 4.0, -8.0), 1.0))
            assert await wait_until(lambda: any(f.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                                                for f in got))
            assert any(f.msg.get_type() == "HEARTBEAT" and f.src_component == 191 for f in got)
            with pytest.raises(LinkError, match="no port"):
                link.local_port()
    finally:
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


@run_async
async def test_a_missing_serial_device_gives_a_one_line_link_error_naming_it() -> None:
    link = MavLink.from_url("/dev/ttyNOSUCH-companion-test:921600")
    with pytest.raises(LinkError, match="/dev/ttyNOSUCH-companion-test: no such device") as info:
        await link.start()
    assert "\n" not in str(info.value)


@run_async
async def test_a_file_that_is_not_a_terminal_is_refused_as_a_serial_device(tmp_path: Path) -> None:
    f = tmp_path / "ttyFAKE"
    f.write_bytes(b"")
    t = make_transport(str(f), lambda d, a: None)
    with pytest.raises(LinkError, match="not a serial device"):
        await t.open()


@run_async
async def test_an_unreadable_serial_device_mentions_the_dialout_group(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("root can open any file")
    f = tmp_path / "ttyLOCKED"
    f.write_bytes(b"")
    f.chmod(0)
    t = make_transport(f"serial:{f}", lambda d, a: None)
    with pytest.raises(LinkError, match="dialout"):
        await t.open()


@run_async
async def test_a_serial_device_that_goes_away_is_reopened_when_it_comes_back(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    link_path = tmp_path / "ttyAUTOPILOT"  # as /dev/serial/by-id/... points at the current ttyACM<n>

    def new_pty() -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(master)
        link_path.unlink(missing_ok=True)
        link_path.symlink_to(os.ttyname(slave))
        return master, slave

    master, slave = new_pty()
    cfg = MavlinkConfig(url=str(link_path), heartbeat_timeout_s=0.3)
    ap = Codec(1, 1)
    async with MavLink(cfg) as link:
        os.write(master, px4_heartbeat(ap))
        assert await wait_until(lambda: (s := link.autopilot_status()) is not None and s.connected)
        with caplog.at_level(logging.INFO, logger="companion.mavlink.transport"):
            os.close(master)  # unplugged: the link reads EIO
            os.close(slave)
            assert await wait_until(lambda: not link.autopilot_status().connected)  # type: ignore
            master, slave = new_pty()
            try:
                await asyncio.sleep(0.3)  # let the transport's back-off reopen the new device
                for _ in range(100):
                    os.write(master, px4_heartbeat(ap))
                    if link.autopilot_status().connected:  # type: ignore[union-attr]
                        break
                    await asyncio.sleep(0.05)
                assert link.autopilot_status().connected  # type: ignore[union-attr]
            finally:
                os.close(master)
                os.close(slave)
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "device lost" in warnings[0]
        assert any("reopened after" in r.getMessage() for r in caplog.records)


def test_a_flood_of_start_markers_costs_a_bounded_number_of_decode_tries() -> None:
    """Hostile bytes on a reachable port must not hold the event loop: each read or datagram tries at most
    MAX_FAILED_CANDIDATES candidates that are not frames (counted in bad/unknown_frames), the rest is garbage;
    and the next good frame still decodes."""
    from companion.mavlink.codec import failed_budget

    good = Codec(1, 1).heartbeat(2, 12, 0, 0, 4)
    for marker in (b"\xfd", b"\xfe"):
        codec = Codec(1, 191)
        assert codec.decode(marker * 65507) == []
        tried = codec.stats.bad_frames + codec.stats.unknown_frames
        assert tried == failed_budget(65507) + 1 < 65507 // 10
        assert codec.stats.garbage_bytes + tried == 65507
        assert len(codec.decode(good)) == 1
        dec = StreamDecoder(Codec(1, 191))
        assert dec.feed(marker * 16384, ("peer", 1)) == []
        tried = dec.codec.stats.bad_frames + dec.codec.stats.unknown_frames
        assert tried == failed_budget(16384) + 1 and dec.codec.stats.garbage_bytes + tried == 16384
        assert len(dec.feed(good, ("peer", 1))) == 1


def test_frames_outside_the_dialect_between_good_ones_do_not_exhaust_the_budget() -> None:
    """A read after a stall holds many frames; ids outside ``common`` (another dialect) fail as candidates."""
    other = bytearray(Codec(1, 1).heartbeat(2, 12, 0, 0, 4))
    other[7:10] = (60000).to_bytes(3, "little")  # an id that is not in the dialect (CRC irrelevant)
    good = Codec(1, 1).heartbeat(2, 12, 0, 0, 4)
    data = (bytes(other) * 2 + good) * 60
    dec = StreamDecoder(Codec(1, 191))
    assert len(dec.feed(data, ("peer", 1))) == 60
    assert len(Codec(1, 191).decode(data)) == 60
