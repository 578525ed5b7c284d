"""The approach arm/abort command (MAV_CMD_USER_1) and the retry bookkeeping of the command protocol.

MAVLink command protocol: a sender that gets no COMMAND_ACK resends the same COMMAND_LONG with
``confirmation`` incremented. A receiver must treat those as one command: the first decides, the retries get
the same answer again. ``RetryCache`` does that bookkeeping (pure; time is an argument).
"""

from __future__ import annotations

import struct
from collections import OrderedDict
from dataclasses import dataclass

from companion.mavlink.px4 import MavResult

__all__ = ["SUPERSEDED", "ApproachCommand", "CommandDecision", "CommandKey", "RetryCache"]

# (source system, source component, command)
CommandKey = tuple[int, int, int]


@dataclass(frozen=True)
class ApproachCommand:
    """Arm (True) or abort (False) the approach, as received from a ground station."""

    arm: bool
    source_system: int
    source_component: int
    t_ns: int  # companion monotonic clock at receipt
    signed: bool = False


@dataclass(frozen=True)
class CommandDecision:
    result: int  # MAV_RESULT
    reason: str | None = None


SUPERSEDED = CommandDecision(int(MavResult.TEMPORARILY_REJECTED),
                             "superseded by a later command from this station: send it again")

_Entry = tuple[bytes, int, int, CommandDecision]  # params (canonical), confirmation, t_ns, decision


def _canonical(params: tuple[float, ...]) -> bytes:
    """The parameters as bytes, so that equal parameters compare equal: NaN, which ground stations send for
    unused parameters, is not equal to itself as a float (and hashes by object), so a retry of a command
    padded with NaN would never match its first copy."""
    return struct.pack(f"<{len(params)}d", *params)


class RetryCache:
    """Remembers the latest decision per (sender, command, parameters) so that repeats are answered identically.

    Keyed with the parameters: a late retry of an arm that arrives after an abort (the abort sent between the
    arm and its retry) is still the arm's repeat and is not acted on again, instead of re-arming; since the
    abort superseded it, it is answered TEMPORARILY_REJECTED ("superseded ..."), not with the arm's old
    ACCEPTED: the protocol cannot tell it from a new arm whose first copy was lost, and the station must not
    be told the approach is armed when it is not.

    A repeat is the same sender, command and parameters, and either a higher ``confirmation`` within
    ``retry_window_s`` of the previous copy (a protocol retry), or the same ``confirmation`` within
    ``duplicate_window_s`` (the network duplicated the datagram). Anything else is a new command: e.g. a new
    ``companion gcs arm`` run, which starts again at confirmation 0, or arm after abort.
    """

    def __init__(self, retry_window_s: float = 3.0, duplicate_window_s: float = 0.5,
                 max_entries: int = 32) -> None:
        self._retry_ns = int(retry_window_s * 1e9)
        self._dup_ns = int(duplicate_window_s * 1e9)
        self._max = max_entries
        self._entries: OrderedDict[tuple[CommandKey, bytes], _Entry] = OrderedDict()
        self._latest: OrderedDict[CommandKey, bytes] = OrderedDict()  # last decided params per key

    @staticmethod
    def _k(key: CommandKey, params: bytes) -> tuple[CommandKey, bytes]:
        return key, params

    def lookup(self, key: CommandKey, params: tuple[float, ...], confirmation: int,
               now_ns: int) -> CommandDecision | None:
        """The earlier decision if this is a repeat of the remembered command, else None."""
        p = _canonical(params)
        entry = self._entries.get(self._k(key, p))
        if entry is None:
            return None
        _params, conf, t_ns, decision = entry
        age_ns = now_ns - t_ns
        retry = confirmation > conf and age_ns <= self._retry_ns
        duplicate = confirmation == conf and age_ns <= self._dup_ns
        if not (retry or duplicate):
            return None
        self._entries[self._k(key, p)] = (p, max(conf, confirmation), now_ns, decision)
        if self._latest.get(key, p) != p:
            return SUPERSEDED
        return decision

    def remember(self, key: CommandKey, params: tuple[float, ...], confirmation: int, now_ns: int,
                 decision: CommandDecision) -> None:
        p = _canonical(params)
        k = self._k(key, p)
        self._entries[k] = (p, confirmation, now_ns, decision)
        self._entries.move_to_end(k)
        self._latest[key] = p
        self._latest.move_to_end(key)
        while len(self._entries) > self._max:
            self._entries.popitem(last=False)
        while len(self._latest) > self._max:
            self._latest.popitem(last=False)
