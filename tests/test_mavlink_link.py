"""MavLink against the simulated vehicle and a ground-station client, over real loopback UDP."""

from __future__ import annotations

import asyncio
import itertools
import os
import random
import socket
import time
from pathlib import Path

import pytest
from fixtures.asyncio_helpers import run_async, wait_until

from companion.config import MavlinkConfig
from companion.domain import ApproachState, Setpoint
from companion.mavlink import MavLink
from companion.mavlink.codec import Codec
from companion.mavlink.commands import ApproachCommand
from companion.mavlink.gcs import GcsClient
from companion.mavlink.px4 import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    AutoSubMode,
    MainMode,
    MavCmd,
    MavResult,
    encode_custom_mode,
)
from companion.mavlink.signing import signing_timestamp_now
from companion.sim.vehicle import KinematicVehicle, Target, VehicleEndpoint


def vehicle() -> KinematicVehicle:
    return KinematicVehicle((0.0, 0.0, -10.0), 0.0)


async def stream(link: MavLink, n: int, p: tuple[float, float, float] = (0.0, 0.0, -10.0),
                 period_s: float = 0.05) -> None:
    for _ in range(n):
        await link.send_setpoint(Setpoint(0, p, 0.0))
        await asyncio.sleep(period_s)


def accept_all(cmd: ApproachCommand) -> tuple[int, str | None]:
    return int(MavResult.ACCEPTED), None


@run_async
async def test_offboard_is_denied_without_a_setpoint_stream_and_accepted_with_one() -> None:
    async with (
        VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep,
        MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link,
    ):
        assert await wait_until(lambda: link.vehicle_state_latest() is not None)
        assert await link.request_offboard(0.5) is False
        assert ep.mode == (MainMode.POSCTL, 0)
        await stream(link, 8)
        assert await link.request_offboard(0.5) is True
        assert ep.mode == (MainMode.OFFBOARD, 0)
        assert await wait_until(lambda: (s := link.autopilot_status()) is not None and s.offboard)


@pytest.mark.parametrize(("loss_mode", "name"), [((int(MainMode.POSCTL), 0), "POSCTL"),  # COM_OBL_RC_ACT 0
                                              ((int(MainMode.AUTO), int(AutoSubMode.LOITER)), "AUTO_LOITER")])
def test_offboard_loss_falls_back_to_the_configured_mode_after_one_second_of_sim_time(
        loss_mode: tuple[int, int], name: str) -> None:
    asyncio.run(_offboard_loss(loss_mode, name))


async def _offboard_loss(loss_mode: tuple[int, int], name: str) -> None:
    ep = VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0", lockstep=True, offboard_loss_mode=loss_mode)
    async with ep, MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}", clock=ep.now_ns) as link:
        async def tick(n: int, send: bool) -> None:
            for _ in range(n):
                if send:
                    await link.send_setpoint(Setpoint(0, (1.0, 0.0, -10.0), 0.0))
                await asyncio.sleep(0.002)  # let the datagram arrive before sim time moves on
                await ep.advance(0.05)
        await tick(10, send=True)
        assert await link.request_offboard(0.5)
        await tick(19, send=False)  # 0.95 s of sim time without a setpoint: still offboard
        assert ep.mode == (MainMode.OFFBOARD, 0)
        await tick(2, send=False)
        assert ep.mode == loss_mode
        assert ep.stats.offboard_losses == 1
        await asyncio.sleep(0.01)
        await ep.advance(1.0)  # the next heartbeat tells the companion
        assert await wait_until(lambda: link.autopilot_status(ep.now_ns()).mode_name == name)  # type: ignore[union-attr]


@run_async
async def test_pilot_mode_change_is_visible_in_the_autopilot_status() -> None:
    async with (
        VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep,
        MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link,
    ):
        await stream(link, 5)
        assert await link.request_offboard(0.5)
        ep.pilot_set_mode(int(MainMode.POSCTL))
        assert await wait_until(lambda: (s := link.autopilot_status()) is not None and not s.offboard)
        assert link.autopilot_status().mode_name == "POSCTL"  # type: ignore[union-attr]


@run_async
async def test_request_mode_hold_switches_the_vehicle_to_auto_loiter() -> None:
    async with (
        VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep,
        MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link,
    ):
        assert await link.request_mode(int(MainMode.AUTO), int(AutoSubMode.LOITER), 0.5)
        assert ep.mode == (MainMode.AUTO, AutoSubMode.LOITER)


@run_async
async def test_request_offboard_returns_false_when_nothing_answers() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        async with MavLink.from_url(f"udpout:127.0.0.1:{port}") as link:
            t0 = asyncio.get_running_loop().time()
            assert await link.request_offboard(0.3) is False
            assert asyncio.get_running_loop().time() - t0 < 0.6
            # the command was resent with an incremented confirmation
            silent.setblocking(False)
            n = 0
            with pytest.raises(BlockingIOError):
                while True:
                    silent.recv(1024)
                    n += 1
            assert n >= 2


@run_async
async def test_arm_and_abort_are_acknowledged_and_queued() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(accept_all)
        async with GcsClient(f"udpout:127.0.0.1:{link.local_port()}") as gcs:
            out = await gcs.send_approach(True, timeout_s=0.5, retries=1)
            assert out.result == MavResult.ACCEPTED and out.attempts == 1
            cmd = link.commands.get_nowait()
            assert cmd is not None and cmd.arm and cmd.source_system == 255 and cmd.source_component == 190
            out = await gcs.send_approach(False, timeout_s=0.5, retries=1)
            assert out.result == MavResult.ACCEPTED
            cmd = link.commands.get_nowait()
            assert cmd is not None and not cmd.arm


@run_async
async def test_denied_arm_carries_the_reason_in_a_statustext() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(lambda cmd: (int(MavResult.DENIED), "no target"))
        async with GcsClient(f"udpout:127.0.0.1:{link.local_port()}") as gcs:
            out = await gcs.send_approach(True, timeout_s=0.5, retries=0)
            assert out.result == MavResult.DENIED
            assert out.reason is not None and "no target" in out.reason
            assert link.commands.get_nowait() is None


@run_async
async def test_arm_or_abort_from_a_system_not_in_gcs_system_ids_is_denied() -> None:
    async with MavLink(MavlinkConfig(url="udpin:127.0.0.1:0", gcs_system_ids=(250,))) as link:
        link.set_command_handler(accept_all)
        async with GcsClient(f"udpout:127.0.0.1:{link.local_port()}", system_id=255) as gcs:
            out = await gcs.send_approach(True, timeout_s=0.5, retries=0)
            assert out.result == MavResult.DENIED
            out = await gcs.send_approach(False, timeout_s=0.5, retries=0)
            assert out.result == MavResult.DENIED and out.reason is not None and "may not abort" in out.reason
            assert link.commands.get_nowait() is None
        async with GcsClient(f"udpout:127.0.0.1:{link.local_port()}", system_id=250) as gcs:
            out = await gcs.send_approach(True, timeout_s=0.5, retries=0)
            assert out.result == MavResult.ACCEPTED


@run_async
async def test_without_a_handler_arming_is_temporarily_rejected() -> None:
    async with (
        MavLink.from_url("udpin:127.0.0.1:0") as link,
        GcsClient(f"udpout:127.0.0.1:{link.local_port()}") as gcs,
    ):
        out = await gcs.send_approach(True, timeout_s=0.5, retries=0)
        assert out.result == MavResult.TEMPORARILY_REJECTED


def raw_sender(port: int, system_id: int = 255, component_id: int = 190, key: bytes | None = None,
               ts: int = 0) -> tuple[socket.socket, Codec]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    s.settimeout(0.5)
    return s, Codec(system_id, component_id, signing_key=key, signing_timestamp=ts, signing_clock=False)


def recv_one_ack(s: socket.socket, codec: Codec, timeout_s: float = 5.0) -> int | None:
    """The first COMMAND_ACK's result, as soon as it comes (None after ``timeout_s``)."""
    s.settimeout(timeout_s)
    try:
        while True:
            for f in codec.decode(s.recv(4096)):
                if f.msg.get_type() == "COMMAND_ACK":
                    return int(f.msg.result)
    except TimeoutError:
        return None


def recv_acks(s: socket.socket, codec: Codec, timeout_s: float = 0.3) -> list[int]:
    s.settimeout(timeout_s)
    out = []
    try:
        while True:
            for f in codec.decode(s.recv(4096)):
                if f.msg.get_type() == "COMMAND_ACK":
                    out.append(int(f.msg.result))
    except TimeoutError:
        pass
    return out


@run_async
async def test_commands_for_other_components_or_systems_are_ignored() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(accept_all)
        s, c = raw_sender(link.local_port())
        with s:
            s.send(c.command_long(1, 1, int(MavCmd.USER_1), 0, (1.0,)))  # the autopilot's component
            s.send(c.command_long(2, 191, int(MavCmd.USER_1), 0, (1.0,)))  # another vehicle
            s.send(c.command_long(1, 0, int(MavCmd.USER_1), 0, (1.0,)))  # broadcast component
            acks = await asyncio.to_thread(recv_acks, s, c)
            assert acks == []
            assert link.stats.commands_ignored == 3 and link.commands.qsize() == 0


@run_async
async def test_other_commands_to_us_are_answered_unsupported() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        s, c = raw_sender(link.local_port())
        with s:
            s.send(c.command_long(1, 191, 400, 0, (1.0,)))
            assert await asyncio.to_thread(recv_acks, s, c) == [MavResult.UNSUPPORTED]


@run_async
async def test_duplicate_retries_of_one_command_are_idempotent() -> None:
    calls: list[ApproachCommand] = []

    def handler(cmd: ApproachCommand) -> tuple[int, str | None]:
        calls.append(cmd)
        if len(calls) == 1:
            return int(MavResult.ACCEPTED), None
        return int(MavResult.DENIED), "already armed"

    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(handler)
        s, c = raw_sender(link.local_port())
        with s:
            for conf in (0, 0, 1, 2):  # a network duplicate, then two protocol retries
                s.send(c.command_long(1, 191, int(MavCmd.USER_1), conf, (1.0,)))
            acks = await asyncio.to_thread(recv_acks, s, c)
            assert acks == [MavResult.ACCEPTED] * 4
            assert len(calls) == 1 and link.commands.qsize() == 1
            assert link.stats.command_repeats == 3
            # a new arm (confirmation starts again at 0, after the duplicate window) is a new command
            await asyncio.sleep(0.55)
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,)))
            assert await asyncio.to_thread(recv_acks, s, c) == [MavResult.DENIED]
            assert len(calls) == 2


@run_async
async def test_an_abort_right_after_an_abort_and_an_arm_is_never_refused_as_superseded() -> None:
    """abort, arm, abort within the duplicate window, each a new command (confirmation 0, as every new
    `companion gcs` run or button press): the second abort used to be answered from the retry cache as a
    superseded repeat of the first (TEMPORARILY_REJECTED) and never reached the daemon, again on every resend
    within 0.5 s, while the approach flew on."""
    calls: list[bool] = []

    def handler(cmd: ApproachCommand) -> tuple[int, str | None]:
        calls.append(cmd.arm)
        return int(MavResult.ACCEPTED), None

    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(handler)
        s, c = raw_sender(link.local_port())
        with s:
            t0 = time.monotonic()
            for p1, conf in ((0.0, 0), (1.0, 0), (0.0, 0), (0.0, 1), (0.0, 0)):
                s.send(c.command_long(1, 191, int(MavCmd.USER_1), conf, (p1,)))
                assert await asyncio.to_thread(recv_one_ack, s, c) == MavResult.ACCEPTED
            if time.monotonic() - t0 < 0.5:  # (the case needs the duplicate window; a loaded machine may miss it)
                assert calls == [False, True, False, False, False]  # every abort reached the handler
            assert calls.count(False) == 4
            # an arm's repeat is still answered from the cache, not acted on twice
            await asyncio.sleep(0.55)  # (a new arm: past the duplicate window of the first)
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,)))
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 1, (1.0,)))
            assert await asyncio.to_thread(recv_acks, s, c) == [MavResult.ACCEPTED] * 2
            assert calls.count(True) == 2


@run_async
async def test_garbage_and_truncated_frames_do_not_break_the_link() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(accept_all)
        s, c = raw_sender(link.local_port())
        with s:
            good = c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,))
            corrupt = bytearray(c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,)))
            corrupt[-3] ^= 0xFF
            rnd = random.Random(4)
            s.send(rnd.randbytes(300))
            s.send(b"\xfd\xff\x00\x00")  # a header that claims 255 bytes and stops
            s.send(good[:-5])  # truncated
            s.send(bytes(corrupt))  # bad CRC
            s.send(b"\xfd\xfe\xfd" + rnd.randbytes(40) + good + b"\xfe\x09")  # good frame between garbage
            acks = await asyncio.to_thread(recv_acks, s, c)
            assert acks == [MavResult.ACCEPTED]
            assert link.decode_stats["bad_frames"] >= 1


@run_async
async def test_heartbeat_loss_is_detected_within_the_timeout() -> None:
    ep = VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0", lockstep=True)
    async with ep:
        cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{ep.local_port()}", heartbeat_timeout_s=1.5)
        async with MavLink(cfg, clock=ep.now_ns) as link:
            await asyncio.sleep(0.05)  # our heartbeat teaches the endpoint where we are
            await ep.advance(1.0)
            assert await wait_until(lambda: getattr(link.autopilot_status(), "landed_state", 0) == 2)
            hb = link.autopilot_status()
            assert hb is not None and hb.connected and hb.armed and hb.landed_state == 2
            t_hb = hb.t_ns
            await ep.close()  # the autopilot goes silent
            assert link.autopilot_status(t_hb + 1_500_000_000).connected  # type: ignore[union-attr]
            assert not link.autopilot_status(t_hb + 1_500_000_001).connected  # type: ignore[union-attr]


@run_async
async def test_our_heartbeat_carries_the_approach_state_as_custom_mode() -> None:
    async with (
        VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep,
        MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link,
    ):
        assert await wait_until(lambda: ep.companion_custom_mode == ApproachState.IDLE)
        link.set_approach_state(ApproachState.POSITION_ADJUST)
        assert await wait_until(lambda: ep.companion_custom_mode == ApproachState.POSITION_ADJUST)
        await link.send_statustext("approach: POSITION_ADJUST")
        await link.send_named_float("sleeve_x", 1.5)
        assert await wait_until(lambda: any("POSITION_ADJUST" in t for *_, t in ep.texts_received))


@run_async
async def test_vehicle_state_follows_the_published_estimate_with_receipt_timestamps() -> None:
    async with (
        VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep,
        MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link,
    ):
        assert await wait_until(lambda: len(link._history) >= 5)
        a, b = link._history._states[-2], link._history._states[-1]
        assert 5e6 < b.t_ns - a.t_ns < 60e6  # ~50 Hz
        mid = link.vehicle_state_at((a.t_ns + b.t_ns) // 2)
        assert mid is not None and mid.p_ned_m[2] == pytest.approx(-10.0, abs=1e-3)
        assert link.last_time_boot_ms is not None


def write_key(tmp: Path, key: bytes, name: str = "key") -> Path:
    p = tmp / name
    p.write_bytes(key)
    p.chmod(0o600)
    return p


@run_async
async def test_signed_commands_are_accepted_and_unsigned_or_badly_signed_refused(tmp_path: Path) -> None:
    key = bytes(range(32))
    cfg = MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_file=str(write_key(tmp_path, key)))
    async with MavLink(cfg) as link:
        link.set_command_handler(accept_all)
        port = link.local_port()
        async with GcsClient(f"udpout:127.0.0.1:{port}") as unsigned:
            out = await unsigned.send_approach(True, timeout_s=0.2, retries=1)
            assert out.result is None
        async with GcsClient(f"udpout:127.0.0.1:{port}", signing_key=bytes(32)) as wrong:
            out = await wrong.send_approach(True, timeout_s=0.2, retries=0)
            assert out.result is None
        assert link.decode_stats["rejected_signature"] >= 3
        assert link.commands.qsize() == 0
        async with GcsClient(f"udpout:127.0.0.1:{port}", signing_key=key) as signed:
            out = await signed.send_approach(True, timeout_s=0.5, retries=0)
            assert out.result == MavResult.ACCEPTED
        cmd = link.commands.get_nowait()
        assert cmd is not None and cmd.signed


@run_async
async def test_a_signed_command_with_a_stale_timestamp_is_refused(tmp_path: Path) -> None:
    key = os.urandom(32)
    cfg = MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_file=str(write_key(tmp_path, key)))
    async with MavLink(cfg) as link:
        link.set_command_handler(accept_all)
        s, c = raw_sender(link.local_port(), key=key, ts=signing_timestamp_now() - 100_000 * 120)  # 2 min old
        with s:
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,)))
            assert await asyncio.to_thread(recv_acks, s, c) == []


@run_async
async def test_a_replayed_signed_command_is_refused(tmp_path: Path) -> None:
    key = os.urandom(32)
    cfg = MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_file=str(write_key(tmp_path, key)))
    async with MavLink(cfg) as link:
        link.set_command_handler(accept_all)
        s, c = raw_sender(link.local_port(), key=key, ts=signing_timestamp_now())
        with s:
            frame = c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0,))
            s.send(frame)
            assert await asyncio.to_thread(recv_acks, s, c) == [MavResult.ACCEPTED]
            s.send(frame)  # the same bytes again: old timestamp
            assert await asyncio.to_thread(recv_acks, s, c) == []


@run_async
async def test_a_second_gcs_url_takes_commands_and_gets_our_heartbeat() -> None:
    async with VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep:
        cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{ep.local_port()}", gcs_url="udpin:127.0.0.1:0")
        async with MavLink(cfg) as link:
            link.set_command_handler(accept_all)
            async with GcsClient(f"udpout:127.0.0.1:{link.local_port('gcs')}") as gcs:
                out = await gcs.send_approach(True, timeout_s=0.5, retries=0)
                assert out.result == MavResult.ACCEPTED
                link.set_approach_state(ApproachState.HOVER_IDENTIFY)
                assert await wait_until(lambda: gcs.companion is not None
                                        and gcs.companion.state == ApproachState.HOVER_IDENTIFY)
            assert await wait_until(lambda: link.autopilot_status() is not None, 1.5)


@run_async
async def test_a_ground_station_reaches_the_companion_through_the_vehicle_forwarding() -> None:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(accept_all)
        async with (
            VehicleEndpoint(vehicle(), [f"udpout:127.0.0.1:{link.local_port()}", "udpin:127.0.0.1:0"]) as ep,
            GcsClient(f"udpout:127.0.0.1:{ep.local_port(1)}") as gcs,
        ):
            await asyncio.sleep(0.05)
            out = await gcs.send_approach(True, timeout_s=0.5, retries=2)
            assert out.result == MavResult.ACCEPTED
            assert ep.stats.forwarded > 0


@run_async
async def test_concurrent_mode_requests_both_get_the_answer_and_close_ends_a_pending_one() -> None:
    async with VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0") as ep:
        async with MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}") as link:
            a, b = await asyncio.gather(link.request_mode(int(MainMode.POSCTL)),
                                        link.request_mode(int(MainMode.POSCTL)))
            assert a and b
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
            silent.bind(("127.0.0.1", 0))
            link2 = MavLink.from_url(f"udpout:127.0.0.1:{silent.getsockname()[1]}")
            await link2.start()
            pending = asyncio.create_task(link2.request_offboard(5.0))
            await asyncio.sleep(0.05)
            await link2.close()
            assert await pending is False


@run_async
async def test_offboard_is_denied_when_the_stream_stopped_half_a_second_ago() -> None:
    ep = VehicleEndpoint(vehicle(), "udpin:127.0.0.1:0", lockstep=True)
    async with ep, MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}", clock=ep.now_ns) as link:
        for _ in range(10):
            await link.send_setpoint(Setpoint(0, (0.0, 0.0, -10.0), 0.0))
            await asyncio.sleep(0.002)
            await ep.advance(0.05)
        assert ep.stream_ok()
        await ep.advance(0.55)
        assert not ep.stream_ok()
        assert await link.request_offboard(0.3) is False
        assert ep.mode == (MainMode.POSCTL, 0)


@run_async
async def test_a_state_gets_the_attitude_sampled_with_its_position() -> None:
    v = vehicle()
    ep = VehicleEndpoint(v, "udpin:127.0.0.1:0", lockstep=True)
    async with ep, MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}", clock=ep.now_ns) as link:
        await asyncio.sleep(0.05)
        v.set_target(Target((0.0, 0.0, -10.0), 1.0))  # yaw, so the attitude changes every sample
        for _ in range(20):
            await ep.advance(0.02)
            await asyncio.sleep(0.002)
        s = link.vehicle_state_latest()
        assert s is not None
        assert s.yaw_rad == pytest.approx(v.truth().yaw_rad, abs=1e-6)


@run_async
async def test_with_px4s_separate_streams_a_state_gets_the_latest_attitude() -> None:
    """PX4's onboard link: positions at 30 Hz, attitude at 50 Hz, each with its own time_boot_ms (rarely
    equal): every position is recorded, with the newest attitude received before it (at most 20 ms old)."""
    v = vehicle()
    ep = VehicleEndpoint(v, "udpin:127.0.0.1:0", lockstep=True, publish_hz=30.0, attitude_hz=50.0)
    async with ep, MavLink.from_url(f"udpout:127.0.0.1:{ep.local_port()}", clock=ep.now_ns) as link:
        await asyncio.sleep(0.05)
        v.set_target(Target((0.0, 0.0, -10.0), 1.0))  # yaw, so the attitude changes every sample
        yaws = []
        for _ in range(150):  # 1.5 s
            await ep.advance(0.01)
            await asyncio.sleep(0.001)
            yaws.append(v.truth().yaw_rad)
        assert link.stats.positions_without_attitude <= 1  # (only before the very first attitude)
        assert 40 <= len(link._history) <= 50  # ~30 Hz for 1.5 s, none dropped
        s = link.vehicle_state_latest()
        assert s is not None
        yaw_rate = max(abs(b - a) for a, b in itertools.pairwise(yaws)) / 0.01
        assert abs(s.yaw_rad - v.truth().yaw_rad) <= yaw_rate * 0.035  # an attitude <= 20 ms (+ a step) old
        assert s.yaw_rad != pytest.approx(0.0, abs=1e-3)  # it did yaw


@run_async
async def test_positions_are_not_recorded_without_a_fresh_attitude() -> None:
    """No made-up heading: no state before the first ATTITUDE_QUATERNION, none once it is stale."""
    now = [10_000_000_000]
    async with MavLink(MavlinkConfig(url="udpin:127.0.0.1:0", heartbeat_timeout_s=1.5),
                       clock=lambda: now[0]) as link:
        s, ap = raw_sender(link.local_port(), system_id=1, component_id=1)
        with s:
            s.send(ap.local_position_ned(100, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: link.stats.positions_without_attitude == 1)
            assert link.vehicle_state_latest() is None
            # its own attitude (same time_boot_ms) arrives: the waiting position is recorded with it
            yaw_q = (0.7071067811865476, 0.0, 0.0, 0.7071067811865476)  # yaw +90 deg
            s.send(ap.attitude_quaternion(100, yaw_q))
            assert await wait_until(lambda: link.vehicle_state_latest() is not None)
            st = link.vehicle_state_latest()
            assert st is not None and st.p_ned_m == (1.0, 2.0, -5.0)
            assert st.yaw_rad == pytest.approx(1.5707963, abs=1e-6)
            # the attitude stream stops; positions keep coming: for 0.2 s they use the last attitude
            now[0] += 150_000_000
            s.send(ap.local_position_ned(250, (1.5, 2.0, -5.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: link.vehicle_state_latest().p_ned_m[0] == 1.5)  # type: ignore[union-attr]
            # beyond it they are not recorded, so the state goes stale and guidance holds (before, a 1.4 s old
            # attitude, within the heartbeat timeout, was still paired: a stale heading passing as fresh)
            now[0] += 100_000_000
            s.send(ap.local_position_ned(350, (2.0, 2.0, -5.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: link.stats.positions_without_attitude == 2)
            st = link.vehicle_state_latest()
            assert st is not None and st.p_ned_m[0] == 1.5
            # an attitude for another sample does not attach to the waiting position; the next position is used
            s.send(ap.attitude_quaternion(340, yaw_q))
            s.send(ap.local_position_ned(370, (2.5, 2.0, -5.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: link.vehicle_state_latest().p_ned_m[0] == 2.5)  # type: ignore[union-attr]
            assert len(link._history) == 3


@run_async
async def test_a_retried_arm_padded_with_nan_after_an_abort_does_not_arm_again() -> None:
    """arm (its ACK lost), abort, the arm's protocol retry: with NaN in the unused parameters the retry used
    to be taken for a new arm and restarted the approach the operator had just aborted."""
    calls: list[bool] = []

    def handler(cmd: ApproachCommand) -> tuple[int, str | None]:
        calls.append(cmd.arm)
        return int(MavResult.ACCEPTED), None

    nan6 = (float("nan"),) * 6
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        link.set_command_handler(handler)
        s, c = raw_sender(link.local_port())
        with s:
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 0, (1.0, *nan6)))
            assert await asyncio.to_thread(recv_one_ack, s, c) == MavResult.ACCEPTED
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 0, (0.0, *nan6)))
            assert await asyncio.to_thread(recv_one_ack, s, c) == MavResult.ACCEPTED
            s.send(c.command_long(1, 191, int(MavCmd.USER_1), 1, (1.0, *nan6)))
            assert await asyncio.to_thread(recv_one_ack, s, c) == MavResult.TEMPORARILY_REJECTED
            assert calls == [True, False]
            assert link.stats.command_repeats == 1


@run_async
async def test_an_older_or_repeated_position_is_dropped_and_a_restart_starts_afresh() -> None:
    """time_boot_ms orders the autopilot's samples: a reordered or duplicated datagram, stamped on arrival,
    would otherwise pass as the current pose."""
    q = (1.0, 0.0, 0.0, 0.0)
    t = 100_000  # ms since the autopilot booted
    async with MavLink(MavlinkConfig(url="udpin:127.0.0.1:0")) as link:
        s, ap = raw_sender(link.local_port(), system_id=1, component_id=1)
        with s:
            s.send(ap.attitude_quaternion(t, q))
            s.send(ap.local_position_ned(t, (5.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
            s.send(ap.local_position_ned(t + 20, (5.25, 0.0, -10.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: len(link._history) == 2)
            s.send(ap.local_position_ned(t - 100, (4.0, 0.0, -10.0), (0.0, 0.0, 0.0)))  # reordered
            s.send(ap.local_position_ned(t + 20, (9.0, 0.0, -10.0), (0.0, 0.0, 0.0)))  # the same stamp again
            s.send(ap.attitude_quaternion(t - 10, (0.0, 0.0, 0.0, 1.0)))  # an older attitude (yaw 180 deg)
            s.send(ap.local_position_ned(t - 9_000, (3.0, 0.0, -10.0), (0.0, 0.0, 0.0)))  # 9 s back: still old
            assert await wait_until(lambda: link.stats.samples_out_of_order == 4)
            st = link.vehicle_state_latest()
            assert st is not None and st.p_ned_m == (5.25, 0.0, -10.0) and st.yaw_rad == pytest.approx(0.0)
            assert len(link._history) == 2 and link.stats.autopilot_restarts == 0
            # the autopilot restarts (time_boot_ms from 100 s to 20 ms): nothing from before is kept, and its
            # new positions wait for its new attitude
            s.send(ap.local_position_ned(20, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
            assert await wait_until(lambda: link.stats.autopilot_restarts == 1)
            assert link.vehicle_state_latest() is None
            s.send(ap.attitude_quaternion(20, q))
            assert await wait_until(lambda: link.vehicle_state_latest() is not None)
            st = link.vehicle_state_latest()
            assert st is not None and st.p_ned_m == (0.0, 0.0, -1.0) and len(link._history) == 1
            assert link.stats.samples_out_of_order == 4


def _autopilot_heartbeat(ap: Codec, main_mode: int, sub_mode: int = 0) -> bytes:
    return ap.heartbeat(2, 12, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_SAFETY_ARMED,
                        encode_custom_mode(main_mode, sub_mode), 4)  # quadrotor, PX4, active


def _set_mode_requests(s: socket.socket, codec: Codec, window_s: float) -> int:
    """DO_SET_MODE commands received in the next ``window_s`` (our heartbeats keep arriving meanwhile)."""
    end = time.monotonic() + window_s
    n = 0
    while (left := end - time.monotonic()) > 0:
        s.settimeout(left)
        try:
            data = s.recv(4096)
        except TimeoutError:
            break
        for f in codec.decode(data):
            if f.msg.get_type() == "COMMAND_LONG" and f.msg.command == 176:  # MAV_CMD_DO_SET_MODE
                n += 1
    return n


@run_async
async def test_a_mode_request_is_resent_only_after_a_heartbeat_shows_nothing_changed() -> None:
    """No ACK: a resend needs a heartbeat newer than the last send still showing the mode at the request (POSCTL
    here) or OFFBOARD (ours); anything else ends resending for good; OFFBOARD itself is never resent."""
    loiter = (MainMode.AUTO, int(AutoSubMode.LOITER))
    P, OFF, A = (MainMode.POSCTL, 0), (MainMode.OFFBOARD, 0), (MainMode.ALTCTL, 0)
    # (mode asked for, heartbeats PX4 sends after the first send (0.3 s apart), resends expected after each)
    cases = [
        ((MainMode.OFFBOARD, 0), [], []), ((MainMode.OFFBOARD, 0), [P, P], [0, 0]),  # never resent
        (loiter, [], []),  # no heartbeat since: PX4 may have switched, or a pilot: wait
        (loiter, [P, P], [1, 1]),  # still as at the request: lost, resent once per heartbeat
        (loiter, [OFF], [1]),  # a hand-back from OFFBOARD (our own request, not a pilot's switch)
        (loiter, [A, P], [0, 0]),  # the pilot's switch (and back): never again
        (loiter, [loiter, P], [0, 0]),  # taken effect (its ACK lost): never again
    ]
    for asked, beats, resends in cases:
        async with MavLink.from_url("udpin:127.0.0.1:0") as link:
            s, ap = raw_sender(link.local_port(), system_id=1, component_id=1)
            with s:
                s.send(_autopilot_heartbeat(ap, *P))
                assert await wait_until(lambda: link.autopilot_status() is not None)
                request = asyncio.create_task(link.request_mode_result(int(asked[0]), asked[1], timeout_s=1.0))
                first = await asyncio.to_thread(_set_mode_requests, s, ap, 0.1)  # the first send, no ACK
                assert first == 1
                got = []
                for mode in beats:
                    s.send(_autopilot_heartbeat(ap, *mode))
                    got.append(await asyncio.to_thread(_set_mode_requests, s, ap, 0.3))
                rest = await asyncio.to_thread(_set_mode_requests, s, ap, max(0.0, 1.0 - 0.3 * len(beats)))
                assert await request is None  # never acknowledged
                assert (got, rest) == (resends, 0), (asked, beats, got, rest)
