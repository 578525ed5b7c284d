"""A short history of vehicle states and interpolation between them (pure; no I/O)."""

from __future__ import annotations

import bisect
from collections import deque

from companion.domain import VehicleState
from companion.geometry import quat_slerp

__all__ = ["StateHistory", "interpolate_state"]


def interpolate_state(a: VehicleState, b: VehicleState, t_ns: int) -> VehicleState:
    """The state at ``t_ns`` between ``a`` and ``b``: position and velocity lerp, attitude slerp."""
    span = b.t_ns - a.t_ns
    if span <= 0:
        return b
    f = min(1.0, max(0.0, (t_ns - a.t_ns) / span))
    p = tuple(pa + f * (pb - pa) for pa, pb in zip(a.p_ned_m, b.p_ned_m, strict=True))
    v = tuple(va + f * (vb - va) for va, vb in zip(a.v_ned_mps, b.v_ned_mps, strict=True))
    q = quat_slerp(a.q_ned_frd, b.q_ned_frd, f)
    return VehicleState(t_ns, (p[0], p[1], p[2]), (v[0], v[1], v[2]), q)


class StateHistory:
    """The last ``maxlen`` states in arrival order (``t_ns`` non-decreasing; older arrivals are dropped)."""

    def __init__(self, maxlen: int = 100) -> None:
        self._states: deque[VehicleState] = deque(maxlen=maxlen)
        self._times: deque[int] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._states)

    def append(self, state: VehicleState) -> None:
        if self._times and state.t_ns < self._times[-1]:
            return
        self._states.append(state)
        self._times.append(state.t_ns)

    def replace_latest(self, state: VehicleState) -> None:
        """Replace the newest state (same time), e.g. to add the attitude that belongs to it."""
        if self._states and state.t_ns == self._times[-1]:
            self._states[-1] = state

    def latest(self) -> VehicleState | None:
        return self._states[-1] if self._states else None

    def at(self, t_ns: int, max_age_ns: int | None = None) -> VehicleState | None:
        """The state at ``t_ns``.

        Inside the history: interpolated (the result carries ``t_ns``), or None when the two states around
        ``t_ns`` are more than ``max_age_ns`` apart (positions were lost in between: a straight line across
        the gap is a guess). After the newest state: the newest state itself, unchanged (no extrapolation;
        its ``t_ns`` tells the caller how old it is), or None when it is more than ``max_age_ns`` older than
        ``t_ns``. Before the oldest state, or with no history: None.
        """
        if not self._states:
            return None
        if t_ns >= self._times[-1]:
            if max_age_ns is not None and t_ns - self._times[-1] > max_age_ns:
                return None
            return self._states[-1]
        if t_ns < self._times[0]:
            return None
        i = bisect.bisect_right(self._times, t_ns)  # deque supports indexing; bisect works on sequences
        a, b = self._states[i - 1], self._states[i]
        if a.t_ns == t_ns:
            return a
        if max_age_ns is not None and b.t_ns - a.t_ns > max_age_ns:
            return None
        return interpolate_state(a, b, t_ns)
