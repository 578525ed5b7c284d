"""``companion run`` as a real process: systemd notify, arm -> HOLD over MAVLink, camera stall, SIGTERM.

Two processes are the whole system on a bench: ``companion vehicle-sim`` (the PX4-like vehicle on UDP
loopback, forwarding between its two ports like mavlink-router) and ``companion run`` with the synthetic
camera rendering the scenario from the pose the vehicle reports. The test is the ground station.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from companion.domain import ApproachState
from companion.mavlink.gcs import GcsClient
from companion.mavlink.px4 import MavResult

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 90


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Notify:
    """The systemd side of NOTIFY_SOCKET: reads continuously (as systemd does) in a thread."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError, OSError):
                self.messages.append(self.sock.recv(4096).decode())

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(needle in m for m in list(self.messages)):
                return True
            time.sleep(0.05)
        return any(needle in m for m in list(self.messages))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


def _default_hang_up() -> None:
    # a test runner started under nohup (or as a background job) passes SIGHUP on ignored, and an ignored
    # SIGHUP is honoured by the daemon: give the child the default disposition, as a terminal would
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "companion", *args], env=env, stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, preexec_fn=_default_hang_up)


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[dict[str, object]]:
    procs: list[subprocess.Popen[bytes]] = []
    notifies: list[Notify] = []

    def start(scenario: str) -> dict[str, object]:
        p1, p2 = _free_udp_port(), _free_udp_port()
        env = dict(os.environ)
        env.pop("NOTIFY_SOCKET", None)
        vs = _spawn(["vehicle-sim", "--scenario", scenario, "--mavlink", f"udpin:127.0.0.1:{p1}",
                     "--mavlink", f"udpin:127.0.0.1:{p2}"], env, tmp_path / "vehicle.log")
        procs.append(vs)
        # 10 fps and a 1 s staleness limit: the test must also pass on a busy 2-core CI machine
        cfg = {"camera": {"source": "synthetic", "scenario": scenario, "fps": 10},
               "guidance": {"frame_stale_s": 1.0},
               "mavlink": {"url": f"udpout:127.0.0.1:{p1}"}, "log_level": "info"}
        cfg_path = tmp_path / "config.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg))
        notify = Notify(tmp_path / "notify.sock")
        env_d = dict(env, NOTIFY_SOCKET=notify.path, WATCHDOG_USEC="1000000", WATCHDOG_PID="")
        env_d.pop("WATCHDOG_PID")
        d = _spawn(["run", "--config", str(cfg_path)], env_d, tmp_path / "daemon.log")
        procs.append(d)
        notifies.append(notify)
        return {"daemon": d, "notify": notify, "gcs_url": f"udpout:127.0.0.1:{p2}", "log": tmp_path / "daemon.log"}

    yield {"start": start}
    for n in notifies:
        n.close()
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


async def _arm_and_watch(gcs_url: str, until: set[ApproachState], timeout_s: float
                         ) -> tuple[int | None, list[ApproachState]]:
    seen: list[ApproachState] = []
    async with GcsClient(gcs_url) as gcs:
        assert await gcs.wait_companion(20.0) is not None, "no companion heartbeat"
        outcome = await gcs.send_approach(True, timeout_s=1.0, retries=5)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = gcs.companion.state if gcs.companion else None
            if st is not None and (not seen or seen[-1] is not st):
                seen.append(st)
            if st in until:
                break
            await asyncio.sleep(0.1)
        return outcome.result, seen


def test_daemon_notifies_ready_and_watchdog_docks_on_arm_and_stops_on_sigterm(bench):
    b = bench["start"]("paper-table5")
    notify: Notify = b["notify"]
    assert notify.wait_for("READY=1", 60), (b["log"].read_text()[-3000:])
    assert notify.wait_for("WATCHDOG=1", 5)
    result, seen = asyncio.run(_arm_and_watch(b["gcs_url"], {ApproachState.HOLD, ApproachState.ABORT},
                                              RUN_TIMEOUT_S))
    assert result == MavResult.ACCEPTED
    assert seen and seen[-1] is ApproachState.HOLD, (seen, b["log"].read_text()[-3000:])
    assert ApproachState.POSITION_ADJUST in seen and ApproachState.ALTITUDE_ADJUST in seen
    d: subprocess.Popen[bytes] = b["daemon"]
    d.send_signal(signal.SIGTERM)
    assert d.wait(15) == 0
    assert notify.wait_for("STOPPING=1", 2)
    log = b["log"].read_text()
    assert "Traceback" not in log


def test_camera_that_stops_delivering_leads_to_hold_then_abort_and_the_daemon_stays_up(bench, tmp_path):
    scenario = tmp_path / "stall.yaml"
    scenario.write_text(yaml.safe_dump({"runs": [{
        "name": "stall", "sleeve": {"position_ned_m": [-14.5, 14.5, -11.1], "yaw_deg": 90},
        "start": {"position_ned_m": [-12.5, 14.5, -15.5], "yaw_deg": 30},
        "camera_stall_after_s": 12.0, "camera_stall_duration_s": 60.0}]}))
    b = bench["start"](str(scenario))
    assert b["notify"].wait_for("READY=1", 60), b["log"].read_text()[-3000:]
    result, seen = asyncio.run(_arm_and_watch(b["gcs_url"], {ApproachState.ABORT}, 60))
    assert result == MavResult.ACCEPTED
    assert seen[-1] is ApproachState.ABORT, (seen, b["log"].read_text()[-3000:])
    d: subprocess.Popen[bytes] = b["daemon"]
    time.sleep(1.0)
    assert d.poll() is None, "the daemon must stay up when the camera stalls"
    log = b["log"].read_text()
    assert "no frame for" in log  # the frame timeout was seen and the source is being reconnected
    # a hang-up (an SSH session of a daemon started by hand dropped) stops it as SIGTERM does, handed back
    d.send_signal(signal.SIGHUP)
    assert d.wait(15) == 0, b["log"].read_text()[-3000:]
    assert b["notify"].wait_for("STOPPING=1", 2)


def test_a_daemon_started_under_nohup_ignores_the_hang_up(tmp_path: Path) -> None:
    """nohup ignores SIGHUP; the daemon's own SIGHUP handler (for a dropped SSH session) replaced that."""
    port = _free_udp_port()
    cfg_path = tmp_path / "config.yaml"
    cfg_path.write_text(yaml.safe_dump({"camera": {"source": "synthetic", "fps": 10},
                                        "mavlink": {"url": f"udpout:127.0.0.1:{port}"}, "log_level": "info"}))
    log = tmp_path / "daemon.log"
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    d = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg_path)], env=env,
                         stdout=log.open("wb"), stderr=subprocess.STDOUT,
                         preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 60
        while "ready: camera" not in log.read_text() and time.monotonic() < deadline and d.poll() is None:
            time.sleep(0.1)
        assert "ready: camera" in log.read_text(), log.read_text()[-2000:]
        d.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert d.poll() is None, "a hang-up stopped a daemon started under nohup"
        d.send_signal(signal.SIGTERM)
        assert d.wait(15) == 0, log.read_text()[-2000:]
    finally:
        if d.poll() is None:
            d.kill()
