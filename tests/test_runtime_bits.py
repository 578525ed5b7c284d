"""Clock, latest-wins mailbox and sd_notify, with real sockets."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

import pytest

from companion.clock import ManualClock
from companion.mailbox import Mailbox
from companion.systemd import Notifier


def test_manual_clock_refuses_to_go_backwards():
    c = ManualClock(10)
    c.advance_s(0.5)
    assert c.now_ns() == 500_000_010
    with pytest.raises(ValueError):
        c.set_ns(5)


def test_mailbox_keeps_only_the_newest_item_and_counts_drops():
    async def go() -> tuple[int, int, int]:
        box: Mailbox[int] = Mailbox()
        for i in range(5):
            box.put(i)
        got = await box.get()
        box.put(9)
        got2 = await box.get()
        return got, got2, box.dropped

    assert asyncio.run(go()) == (4, 9, 4)


def test_mailbox_get_waits_and_close_ends_it():
    async def go() -> list[object]:
        box: Mailbox[str] = Mailbox()
        out: list[object] = []

        async def reader() -> None:
            try:
                while True:
                    out.append(await box.get())
            except EOFError:
                out.append("eof")

        task = asyncio.create_task(reader())
        await asyncio.sleep(0.01)
        box.put("a")
        await asyncio.sleep(0.01)
        box.close()
        await task
        return out

    assert asyncio.run(go()) == ["a", "eof"]


def test_notifier_sends_datagrams_to_notify_socket(tmp_path: Path):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(1.0)
    n = Notifier(path)
    assert n.ready("camera, model and link up")
    assert srv.recv(1024) == b"READY=1\nSTATUS=camera, model and link up"
    assert n.watchdog()
    assert srv.recv(1024) == b"WATCHDOG=1"
    n.close()
    srv.close()


def test_a_notify_socket_that_is_gone_is_logged_once_not_every_tick(tmp_path: Path, caplog):
    import logging

    n = Notifier(str(tmp_path / "gone.sock"))  # NOTIFY_SOCKET names a socket nobody listens on
    with caplog.at_level(logging.WARNING, logger="companion.systemd"):
        sent = [n.watchdog() for _ in range(150)]
    assert not any(sent) and n.failures == 150
    assert len([r for r in caplog.records if "sd_notify failed" in r.message]) == 2  # the 1st and the 100th
    n.close()


def test_notifier_without_socket_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready()


def test_notifier_never_blocks_when_the_receiver_stops_reading(tmp_path: Path):
    """A unix datagram send blocks while the receiver's queue is full; the notifier must drop instead."""
    import time

    path = str(tmp_path / "full.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)  # never read
    n = Notifier(path)
    t0 = time.monotonic()
    sent = sum(n.watchdog() for _ in range(5000))
    assert time.monotonic() - t0 < 2.0
    assert sent < 5000 and n.dropped == 5000 - sent
    n.close()
    srv.close()
