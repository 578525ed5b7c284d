"""sd_notify without libsystemd: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1 on $NOTIFY_SOCKET.

When the daemon does not run under systemd (no NOTIFY_SOCKET), every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket

__all__ = ["Notifier", "watchdog_interval_s"]

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET")
        self.dropped = 0  # messages not sent because the receiver's queue was full
        self.failures = 0  # messages not sent for another error (a socket gone): logged the first time, then 1 in 100
        self._sock: socket.socket | None = None
        self._addr: str | bytes | None = None
        if addr:
            if addr.startswith("@"):  # abstract namespace
                self._addr = "\0" + addr[1:]
            else:
                self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            # Never block the event loop: a unix datagram send blocks while the receiver's queue is full
            # (a systemd that is busy, or a test that stopped reading); then the message is dropped.
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        if self._sock is None or self._addr is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
            return True
        except BlockingIOError:
            self.dropped += 1
            return False
        except OSError as err:
            self.failures += 1
            if self.failures == 1 or self.failures % 100 == 0:  # not once a tick: say it, then now and then
                log.warning("sd_notify failed (%d times): %s", self.failures, err)
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *( [f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s() -> float | None:
    """A quarter of systemd's WatchdogSec (from $WATCHDOG_USEC), or None when no watchdog is configured.

    The daemon withholds a ping while something is wrong, so one withheld check must not let the gap reach
    WatchdogSec (at half of it, a single late tick meant a restart): at a quarter, a problem has to persist
    for about three quarters of WatchdogSec or more before systemd restarts the service."""
    usec = os.environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = os.environ.get("WATCHDOG_PID")
    if pid and pid != str(os.getpid()):
        return None
    try:
        return max(0.05, int(usec) / 4e6)
    except ValueError:
        return None
