"""The serial transport (``serial:DEVICE[:BAUD]``): raw 8N1 through termios and ``loop.add_reader``.

See ``companion.mavlink.transport`` for the interface all transports share.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import logging
import os
import termios

from companion.errors import LinkError
from companion.mavlink.transport import (
    MAX_PENDING_WRITE_BYTES,
    READ_SIZE,
    RECONNECT_MAX_S,
    RECONNECT_MIN_S,
    DataCallback,
    PeerCallback,
    _deliver,
    _Outage,
)
from companion.mavlink.urls import DEFAULT_BAUD, Addr, LinkUrl, check_baud, parse_url

__all__ = ["SerialTransport", "open_serial"]

log = logging.getLogger("companion.mavlink.transport")  # one logger for every transport


def open_serial(device: str, baud: int) -> int:
    """Open ``device`` raw 8N1, no flow control, non-blocking, exclusive; LinkError naming it on failure."""
    where = f"mavlink serial {device}"
    speed = check_baud(baud, where)
    try:
        fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except FileNotFoundError as err:
        raise LinkError(f"{where}: no such device (is the autopilot connected? see ls /dev/ttyACM* "
                        "/dev/ttyUSB* /dev/serial/by-id/)") from err
    except PermissionError as err:
        raise LinkError(f"{where}: permission denied; add the daemon's user to the dialout group "
                        "(sudo usermod -aG dialout USER, then log in again)") from err
    except OSError as err:
        if err.errno == errno.EBUSY:
            raise LinkError(f"{where}: device busy (another program, e.g. mavlink-router or ModemManager, "
                            "has it open)") from err
        raise LinkError(f"{where}: cannot open: {err.strerror or err}") from err
    try:
        try:
            fcntl.ioctl(fd, termios.TIOCEXCL)
            attrs = termios.tcgetattr(fd)
        except (termios.error, OSError) as err:
            raise LinkError(f"{where}: not a serial device (termios: {err})") from err
        iflag, oflag, cflag, lflag, _ispeed, _ospeed, cc = attrs
        iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                   | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY
                   | termios.INPCK)
        oflag &= ~termios.OPOST
        lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
        cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
        cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
        cc[termios.VMIN] = 1
        cc[termios.VTIME] = 0
        try:
            termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
            termios.tcflush(fd, termios.TCIOFLUSH)
        except termios.error as err:
            raise LinkError(f"{where}: cannot set {baud} baud raw mode: {err}") from err
    except BaseException:
        os.close(fd)
        raise
    return fd


class SerialTransport:
    """A serial device (see the module docstring); writes that would block are queued (bounded)."""

    stream = True

    def __init__(self, url: str | LinkUrl, on_data: DataCallback, on_new_peer: PeerCallback | None = None, *,
                 baud: int = DEFAULT_BAUD, reconnect_min_s: float = RECONNECT_MIN_S,
                 reconnect_max_s: float = RECONNECT_MAX_S) -> None:
        self.url = parse_url(url) if isinstance(url, str) else url
        if self.url.kind != "serial":
            raise LinkError(f"mavlink url {self.url}: not a serial device")
        self.baud = self.url.baud if self.url.baud is not None else baud
        self._on_data = on_data
        self._on_new_peer = on_new_peer
        self._min_s, self._max_s = reconnect_min_s, reconnect_max_s
        self._addr: Addr = (self.url.device, 0)
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending = bytearray()
        self._reopen_task: asyncio.Task[None] | None = None
        self._outage = _Outage(self.url)
        self._closed = False
        self.opens = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_drops = 0

    @property
    def connected(self) -> bool:
        return self._fd is not None

    async def open(self) -> None:
        """Open the device now; LinkError (naming the device) when it cannot be opened."""
        if self._fd is not None:
            return
        self._closed = False
        self._loop = asyncio.get_running_loop()
        self._attach(open_serial(self.url.device, self.baud))

    @property
    def local_port(self) -> int:
        raise LinkError(f"mavlink url {self.url}: a serial link has no port")

    def _attach(self, fd: int) -> None:
        assert self._loop is not None
        self._fd = fd
        self._pending.clear()
        self.opens += 1
        self._loop.add_reader(fd, self._readable)
        log.info("mavlink %s: open at %d baud", self.url, self.baud)
        if self._on_new_peer is not None:
            self._on_new_peer(self._addr)

    def _detach(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._pending.clear()
        with contextlib.suppress(OSError):
            os.close(fd)

    def _readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._lost(err.strerror or str(err))
            return
        if not data:
            self._lost("end of file (hang-up)")
            return
        self.bytes_in += len(data)
        _deliver(self._on_data, data, self._addr, self.url)

    def _lost(self, reason: str) -> None:
        self._detach()
        self._outage.lost(f"device lost ({reason})")
        if not self._closed and self._reopen_task is None and self._loop is not None:
            self._reopen_task = self._loop.create_task(self._reopen(), name=f"mavlink reopen {self.url}")

    async def _reopen(self) -> None:
        delay_s = self._min_s
        try:
            while not self._closed:
                await asyncio.sleep(delay_s)
                try:
                    fd = open_serial(self.url.device, self.baud)
                except LinkError as err:
                    self._outage.lost(str(err))
                    delay_s = min(2 * delay_s, self._max_s)
                    continue
                self._outage.back("reopened")
                self._reopen_task = None
                self._attach(fd)
                return
        finally:
            if self._reopen_task is asyncio.current_task():
                self._reopen_task = None

    def send(self, data: bytes, addr: Addr | None = None) -> None:
        fd = self._fd
        if fd is None:
            self.send_drops += 1
            return
        if self._pending:  # keep the byte order; drop whole frames when the device does not drain
            if len(self._pending) + len(data) > MAX_PENDING_WRITE_BYTES:
                self.send_drops += 1
            else:
                self._pending += data
            return
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as err:
            self._lost(err.strerror or str(err))
            self.send_drops += 1
            return
        self.bytes_out += n
        if n < len(data):
            self._pending += data[n:]
            assert self._loop is not None
            self._loop.add_writer(fd, self._writable)

    def _writable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._lost(err.strerror or str(err))
            return
        self.bytes_out += n
        del self._pending[:n]
        if not self._pending and self._loop is not None:
            self._loop.remove_writer(fd)

    def close(self) -> None:
        self._closed = True
        task, self._reopen_task = self._reopen_task, None
        if task is not None:
            task.cancel()
        self._detach()
