"""Where a MAVLink link goes: URLs in mavutil's / MAVProxy's spelling, peer addresses, baud rates.

See ``companion.mavlink.transport`` for what each URL kind does.
"""

from __future__ import annotations

import re
import termios
from dataclasses import dataclass

from companion.errors import LinkError

__all__ = ["DEFAULT_BAUD", "MAX_PEERS", "Addr", "LinkUrl", "check_baud", "parse_url"]

Addr = tuple[str, int]
MAX_PEERS = 8  # UDP peers, TCP clients and stream buffers kept at once
DEFAULT_BAUD = 921600


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # "udpin", "udpout", "tcp", "tcpin" or "serial"
    host: str  # the device path for serial
    port: int  # 0 for serial
    baud: int | None = None  # serial only; None: the configured default

    @property
    def device(self) -> str:
        return self.host

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.host}" + (f":{self.baud}" if self.baud is not None else "")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


_NET_KINDS = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}


def check_baud(baud: int, where: str) -> int:
    """``termios.B<baud>`` for a supported rate; LinkError naming ``where`` otherwise."""
    speed = getattr(termios, f"B{baud}", None)
    if not isinstance(speed, int) or baud <= 0:
        raise LinkError(f"{where}: baud rate {baud} is not supported by this system's termios "
                        "(e.g. 57600, 115200, 460800, 921600)")
    return speed


def _parse_serial(url: str, spec: str) -> LinkUrl:
    device, baud_s = spec, ""
    if "," in spec:
        device, baud_s = spec.rsplit(",", 1)
    elif ":" in spec:
        head, tail = spec.rsplit(":", 1)
        if tail.isdigit():  # /dev/serial/by-path/...:1.0 names keep their colons
            device, baud_s = head, tail
    if not device.startswith("/"):
        raise LinkError(f"mavlink url {url!r}: expected a device path such as serial:/dev/ttyACM0:921600")
    baud = None
    if baud_s:
        if not baud_s.isdigit():
            raise LinkError(f"mavlink url {url!r}: baud rate {baud_s!r} is not a number")
        baud = int(baud_s)
        check_baud(baud, f"mavlink url {url!r}")
    return LinkUrl("serial", device, 0, baud)


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVLink URL (see the module docstring); LinkError names the URL."""
    url = url.strip()
    if url.startswith("/"):
        return _parse_serial(url, url)
    if url.startswith("serial:"):
        return _parse_serial(url, url[len("serial:"):])
    if re.fullmatch(r"(?i)com\d+([:,]\d+)?", url):
        raise LinkError(f"mavlink url {url!r}: Windows serial ports are not supported; use /dev/tty... paths")
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise LinkError(f"mavlink url {url!r}: expected SCHEME:HOST:PORT (udpin, udpout, tcp, tcpin) "
                        "or a serial device such as /dev/ttyACM0:921600")
    kind = _NET_KINDS.get(scheme)
    if kind is None:
        raise LinkError(f"mavlink url {url!r}: unknown scheme {scheme!r} "
                        "(expected udpin, udp, udpout, tcp, tcpin, serial or a /dev/ path)")
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkError(f"mavlink url {url!r}: expected {scheme}:HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise LinkError(f"mavlink url {url!r}: expected {scheme}:HOST:PORT (IPv6 hosts go in brackets)")
    if not (port_s.isascii() and port_s.isdigit()):  # (int() would take "1_4540", " 14540" or "+14540")
        raise LinkError(f"mavlink url {url!r}: port {port_s!r} is not a number")
    port = int(port_s)
    if not (0 <= port <= 65535) or (kind in ("udpout", "tcp") and port == 0):
        raise LinkError(f"mavlink url {url!r}: port {port} out of range")
    if not host:
        raise LinkError(f"mavlink url {url!r}: missing host")
    return LinkUrl(kind, host, port)
