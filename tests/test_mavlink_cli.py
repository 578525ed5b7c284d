"""``companion gcs`` and ``companion vehicle-sim`` end to end, against real loopback links."""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Iterator

import pytest

from companion.cli import main
from companion.domain import ApproachState
from companion.mavlink import MavLink
from companion.mavlink.commands import ApproachCommand
from companion.mavlink.px4 import MavResult


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    # cli.main points the root logger at the (captured) stdout; put it back for the tests that follow
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def accept_all(cmd: ApproachCommand) -> tuple[int, str | None]:
    return int(MavResult.ACCEPTED), None


async def _gcs_against_link(argv_tail: list[str], handler: bool) -> tuple[int, MavLink]:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        if handler:
            link.set_command_handler(accept_all)
        link.set_approach_state(ApproachState.HOVER_IDENTIFY)
        argv = [argv_tail[0], "--mavlink", f"udpout:127.0.0.1:{link.local_port()}", *argv_tail[1:]]
        rc = await asyncio.to_thread(main, ["gcs", *argv])
        return rc, link


def test_gcs_arm_prints_the_ack_and_the_companion_state(capsys: pytest.CaptureFixture[str]) -> None:
    rc, link = asyncio.run(_gcs_against_link(["arm", "--timeout", "0.5"], handler=True))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "COMMAND_ACK ACCEPTED (attempt 1" in out
    assert "companion state: HOVER_IDENTIFY" in out
    assert link.stats.commands_received == 1


def test_gcs_arm_exits_non_zero_on_refusal(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _ = asyncio.run(_gcs_against_link(["arm", "--timeout", "0.5"], handler=False))
    out = capsys.readouterr().out
    assert rc == 1
    assert "TEMPORARILY_REJECTED" in out and "companion not ready" in out


def test_gcs_abort_exits_non_zero_on_silence(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        rc = main(["gcs", "abort", "--mavlink", f"udpout:127.0.0.1:{silent.getsockname()[1]}",
                   "--timeout", "0.1", "--retries", "2"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "no COMMAND_ACK after 3 attempts" in out and "companion state: unknown" in out


def test_gcs_status_prints_the_state_from_our_heartbeat(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _ = asyncio.run(_gcs_against_link(["status", "--timeout", "1.2"], handler=True))
    assert rc == 0
    assert "companion state: HOVER_IDENTIFY" in capsys.readouterr().out


def test_gcs_with_a_bad_url_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["gcs", "arm", "--mavlink", "tcp:127.0.0.1:5760"]) == 2
    assert "serial and TCP links are not supported" in capsys.readouterr().err


async def _vehicle_sim_against_link(run: str) -> tuple[int, MavLink]:
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        rc = await asyncio.to_thread(main, ["vehicle-sim", "--run", run, "--mavlink",
                                            f"udpout:127.0.0.1:{link.local_port()}", "--duration", "1.2"])
        return rc, link


def test_vehicle_sim_hovers_armed_in_posctl_at_the_start_pose(capsys: pytest.CaptureFixture[str]) -> None:
    rc, link = asyncio.run(_vehicle_sim_against_link("table5-2"))
    assert rc == 0
    st = link.autopilot_status()
    assert st is not None and st.armed and st.mode_name == "POSCTL" and st.landed_state == 2
    s = link.vehicle_state_latest()
    assert s is not None and s.p_ned_m == pytest.approx((-14.5, 15.5, -15.5), abs=1e-4)
    assert "armed, in air" in capsys.readouterr().out


def test_vehicle_sim_with_an_unknown_run_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["vehicle-sim", "--run", "nope", "--duration", "0.1"]) == 2
    assert "no run 'nope'" in capsys.readouterr().err
