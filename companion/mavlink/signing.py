"""MAVLink 2 signing keys: load a 32-byte secret from a private file.

The file holds either the raw 32 bytes or 64 hexadecimal characters (surrounding whitespace allowed). It must
not be readable or writable by group or others (``chmod 600``). Error messages name the file and the problem,
never the key.
"""

from __future__ import annotations

import os
import stat
import string
import time
from pathlib import Path

from companion.errors import LinkError

__all__ = ["KEY_LEN", "load_signing_key", "signing_timestamp_now"]

KEY_LEN = 32
_EPOCH_2015_S = 1420070400  # MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret in ``path``; raises LinkError (without the key) on any problem."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError as err:
        raise LinkError(f"{p}: signing key file not found") from err
    except OSError as err:
        raise LinkError(f"{p}: cannot stat signing key file: {err.strerror}") from err
    if not stat.S_ISREG(st.st_mode):
        raise LinkError(f"{p}: signing key is not a regular file")
    if st.st_mode & 0o077:
        mode = stat.S_IMODE(st.st_mode)
        raise LinkError(f"{p}: signing key file mode {mode:04o} allows group/other access; "
                        "run chmod 600 on it")
    try:
        data = p.read_bytes()
    except OSError as err:
        raise LinkError(f"{p}: cannot read signing key file: {err.strerror}") from err
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode("ascii"))
    raise LinkError(f"{p}: signing key must be {KEY_LEN} raw bytes or {2 * KEY_LEN} hex characters "
                    f"(file has {len(data)} bytes)")


def signing_timestamp_now(unix_time_s: float | None = None) -> int:
    """The MAVLink signing timestamp (10 us units since 2015-01-01) for a wall-clock time (default: now)."""
    t = time.time() if unix_time_s is None else unix_time_s
    return max(0, int((t - _EPOCH_2015_S) * 100_000))
