"""Fusing per-frame observations of the (static) sleeve into one estimate with its uncertainty.

The state is the sleeve centre in NED with a per-axis variance and the *doubled* yaw angle ``2 yaw`` with its
variance: a line's heading is defined modulo pi, and doubling it makes it an ordinary angle modulo 2 pi, so
innovations are wrapped once and 89 deg and -89 deg average to 90 deg, not 0. Each axis is a scalar Kalman
filter for a constant with a process noise: the sleeve is fixed in the world but not in PX4's local frame,
which drifts with the vehicle's position estimate (``tracker_drift_m_per_sqrt_s``, 1 cm per sqrt(s): enough
for a GNSS estimate that the EKF smooths over seconds, the ``estimator`` scenario; an estimate that moves
several cm within a second outruns it, gates the sleeve out and re-seeds the tracker over and over, and needs
about 3 cm, at the cost of confidence: a sleeve 7 m away is then never confident, and one unseen loses
confidence within 0.4-2.5 s instead of ~20 s). So the filter keeps listening and the reported sigma grows
while no observation arrives.

Measurement noise: ``tracker_meas_sigma_m`` scaled by ``max(1, (distance / 2 m)^2)`` (depth noise grows as
Z^2), combined with the observation's own depth spread, tripled for unrefined (coarse-box) observations
(``observe`` makes none: a box the depth does not refine gives no observation; the tripling stays for
observations from elsewhere);
``tracker_meas_sigma_yaw_deg`` scaled by ``max(1, 50 px / length_px)`` (short boxes give poor angles).

Gating: an observation whose Mahalanobis distance exceeds ``tracker_gate_sigma`` in position or in yaw is
rejected. (Re-)initialisation is by consensus: observations are held until
``min(3, tracker_min_observations)`` of them agree within the gate, then fused; after
``tracker_reset_after_rejects`` consecutive rejections the filter restarts from the rejected observations, if
they agree among themselves (the sleeve was mistaken, or the vehicle's position estimate jumped). A fresh
state counts its founding group as ``min(3, tracker_min_observations)`` observations, so it reaches
``tracker_min_observations`` (confidence) only with gated observations after it. ``tracker_gates`` tells
the pipeline which of a frame's candidate boxes is the sleeve being tracked.

``tracker_step`` and ``estimate_of`` are pure functions of a frozen ``TrackerState``; ``SleeveTracker`` is the
thin object that holds the state for the pipeline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from companion.config import LocalizationConfig
from companion.domain import SleeveEstimate, SleeveObservation, Vec3
from companion.geometry import wrap_half_pi, wrap_pi

__all__ = ["SleeveTracker", "TrackerState", "estimate_of", "measurement_sigma", "tracker_gates", "tracker_step"]

_Q_YAW2_RAD2_PER_S = math.radians(0.4) ** 2  # process noise of the doubled yaw, per second
_PENDING_MAX = 12


@dataclass(frozen=True)
class TrackerState:
    initialized: bool = False
    p_ned_m: Vec3 = (0.0, 0.0, 0.0)
    var_p_m2: Vec3 = (0.0, 0.0, 0.0)
    yaw2_rad: float = 0.0  # doubled yaw
    var_yaw2_rad2: float = 0.0
    length_m: float = 0.0
    diameter_m: float = 0.0
    n_size: int = 0  # observations averaged into length / diameter
    n_accepted: int = 0
    n_rejected_in_row: int = 0
    t_update_ns: int = 0  # time the variances refer to
    t_last_observation_ns: int = 0
    pending: tuple[SleeveObservation, ...] = ()  # held for (re-)initialisation


def measurement_sigma(obs: SleeveObservation, cfg: LocalizationConfig) -> tuple[float, float]:
    """(sigma_p_m per axis, sigma_yaw_rad) of one observation."""
    scale = max(1.0, (obs.distance_m / 2.0) ** 2)
    s_p = cfg.tracker_meas_sigma_m * scale
    s_p = math.sqrt(s_p * s_p + obs.depth_spread_m**2 / max(obs.n_depth_samples, 1))
    s_y = math.radians(cfg.tracker_meas_sigma_yaw_deg) * max(1.0, 50.0 / max(obs.box_fine.length_px, 1.0))
    if not obs.refined:
        s_p *= 3.0
        s_y *= 3.0
    return s_p, s_y


def _agree(a: SleeveObservation, b: SleeveObservation, cfg: LocalizationConfig) -> bool:
    sa_p, sa_y = measurement_sigma(a, cfg)
    sb_p, sb_y = measurement_sigma(b, cfg)
    d2 = sum((x - y) ** 2 for x, y in zip(a.p_ned_m, b.p_ned_m, strict=True)) / (sa_p**2 + sb_p**2)
    dy = wrap_pi(2.0 * a.yaw_rad - 2.0 * b.yaw_rad)
    dy2 = dy * dy / (4.0 * (sa_y**2 + sb_y**2))
    g2 = cfg.tracker_gate_sigma**2
    return d2 <= g2 and dy2 <= g2


def _fuse(group: list[SleeveObservation], need: int, cfg: LocalizationConfig) -> TrackerState:
    """A fresh state from agreeing observations (inverse-variance weighted).

    They count as ``need`` accepted observations at most: a group held while the filter rejected it was never
    gated against a filter, so confidence (``tracker_min_observations``) needs fresh gated ones after it.
    """
    w_p = np.array([1.0 / measurement_sigma(o, cfg)[0] ** 2 for o in group])
    w_y = np.array([1.0 / (2.0 * measurement_sigma(o, cfg)[1]) ** 2 for o in group])
    P = np.array([o.p_ned_m for o in group])
    p = (w_p[:, None] * P).sum(0) / w_p.sum()
    var_p = 1.0 / float(w_p.sum())
    # doubled angles averaged as unit vectors
    a2 = np.array([2.0 * o.yaw_rad for o in group])
    yaw2 = math.atan2(float((w_y * np.sin(a2)).sum()), float((w_y * np.cos(a2)).sum()))
    var_y2 = 1.0 / float(w_y.sum())
    sized = [o for o in group if o.refined] or group
    t_last = max(o.t_ns for o in group)
    return TrackerState(
        initialized=True, p_ned_m=(float(p[0]), float(p[1]), float(p[2])), var_p_m2=(var_p, var_p, var_p),
        yaw2_rad=yaw2, var_yaw2_rad2=var_y2,
        length_m=float(np.mean([o.length_m for o in sized])),
        diameter_m=float(np.mean([o.diameter_m for o in sized])),
        n_size=len(sized), n_accepted=min(len(group), need), n_rejected_in_row=0, t_update_ns=t_last,
        t_last_observation_ns=t_last, pending=(),
    )


def _consensus(pending: tuple[SleeveObservation, ...], need: int, cfg: LocalizationConfig
               ) -> list[SleeveObservation] | None:
    best: list[SleeveObservation] = []
    for cand in pending:
        group = [o for o in pending if _agree(cand, o, cfg)]
        if len(group) > len(best):
            best = group
    return best if len(best) >= need else None


@dataclass(frozen=True)
class _Innovation:
    var_p: tuple[float, ...]  # predicted position variances
    var_y2: float  # predicted doubled-yaw variance
    nu: list[float]  # position innovation
    S: list[float]  # its variances
    nu_y: float  # doubled-yaw innovation (wrapped)
    S_y: float
    gated: bool  # within tracker_gate_sigma in position and in yaw


def _innovation(state: TrackerState, obs: SleeveObservation, cfg: LocalizationConfig) -> _Innovation:
    # predict: a static target with a little process noise
    dt_s = max(0.0, (obs.t_ns - state.t_update_ns) * 1e-9)
    q_p = cfg.tracker_drift_m_per_sqrt_s**2
    var_p = tuple(v + q_p * dt_s for v in state.var_p_m2)
    var_y2 = state.var_yaw2_rad2 + _Q_YAW2_RAD2_PER_S * dt_s
    s_p, s_y = measurement_sigma(obs, cfg)
    nu = [z - x for z, x in zip(obs.p_ned_m, state.p_ned_m, strict=True)]
    S = [v + s_p * s_p for v in var_p]
    d2 = sum(n * n / s for n, s in zip(nu, S, strict=True))
    nu_y = wrap_pi(2.0 * obs.yaw_rad - state.yaw2_rad)
    S_y = var_y2 + (2.0 * s_y) ** 2
    g2 = cfg.tracker_gate_sigma**2
    return _Innovation(var_p, var_y2, nu, S, nu_y, S_y, d2 <= g2 and nu_y * nu_y / S_y <= g2)


def tracker_gates(state: TrackerState, obs: SleeveObservation, cfg: LocalizationConfig) -> bool:
    """Would ``tracker_step`` accept ``obs`` as the sleeve being tracked? (False before initialisation.)"""
    return state.initialized and _innovation(state, obs, cfg).gated


def tracker_step(state: TrackerState, obs: SleeveObservation, cfg: LocalizationConfig
                 ) -> tuple[TrackerState, bool]:
    """The state after ``obs``, and whether ``obs`` was accepted."""
    need = max(1, min(3, cfg.tracker_min_observations))
    if not state.initialized:
        pending = (*state.pending, obs)[-_PENDING_MAX:]
        group = _consensus(pending, need, cfg)
        if group is None:
            return replace(state, pending=pending), False
        return _fuse(group, need, cfg), any(o is obs for o in group)

    inn = _innovation(state, obs, cfg)
    var_p, var_y2, nu, S, nu_y, S_y = inn.var_p, inn.var_y2, inn.nu, inn.S, inn.nu_y, inn.S_y
    if not inn.gated:
        rejected = state.n_rejected_in_row + 1
        pending = (*state.pending, obs)[-_PENDING_MAX:]
        if rejected >= cfg.tracker_reset_after_rejects:
            group = _consensus(pending, need, cfg)
            if group is not None:
                return _fuse(group, need, cfg), any(o is obs for o in group)
        return replace(state, n_rejected_in_row=rejected, pending=pending), False

    K = [v / s for v, s in zip(var_p, S, strict=True)]
    p = tuple(x + k * n for x, k, n in zip(state.p_ned_m, K, nu, strict=True))
    var_new = tuple((1.0 - k) * v for k, v in zip(K, var_p, strict=True))
    k_y = var_y2 / S_y
    yaw2 = wrap_pi(state.yaw2_rad + k_y * nu_y)
    length, diameter, n_size = state.length_m, state.diameter_m, state.n_size
    if obs.refined:
        n_size += 1
        length += (obs.length_m - length) / n_size
        diameter += (obs.diameter_m - diameter) / n_size
    return TrackerState(
        initialized=True, p_ned_m=(float(p[0]), float(p[1]), float(p[2])),
        var_p_m2=(float(var_new[0]), float(var_new[1]), float(var_new[2])), yaw2_rad=yaw2,
        var_yaw2_rad2=(1.0 - k_y) * var_y2, length_m=length, diameter_m=diameter, n_size=n_size,
        n_accepted=state.n_accepted + 1, n_rejected_in_row=0, t_update_ns=max(obs.t_ns, state.t_update_ns),
        t_last_observation_ns=max(obs.t_ns, state.t_last_observation_ns), pending=(),
    ), True


def estimate_of(state: TrackerState, now_ns: int, cfg: LocalizationConfig) -> SleeveEstimate | None:
    """The estimate at ``now_ns`` (uncertainty grown by the process noise since the last update)."""
    if not state.initialized:
        return None
    dt_s = max(0.0, (now_ns - state.t_update_ns) * 1e-9)
    q_p = cfg.tracker_drift_m_per_sqrt_s**2
    sig_p = tuple(math.sqrt(v + q_p * dt_s) for v in state.var_p_m2)
    sig_yaw = 0.5 * math.sqrt(state.var_yaw2_rad2 + _Q_YAW2_RAD2_PER_S * dt_s)
    confident = (state.n_accepted >= cfg.tracker_min_observations
                 and max(sig_p) <= cfg.tracker_confident_sigma_m
                 and sig_yaw <= math.radians(cfg.tracker_confident_sigma_yaw_deg))
    return SleeveEstimate(
        t_ns=now_ns, p_ned_m=state.p_ned_m, yaw_rad=wrap_half_pi(0.5 * state.yaw2_rad),
        sigma_p_m=(sig_p[0], sig_p[1], sig_p[2]), sigma_yaw_rad=sig_yaw, n_observations=state.n_accepted,
        t_last_observation_ns=state.t_last_observation_ns, confident=confident,
        length_m=state.length_m, diameter_m=state.diameter_m,
    )


class SleeveTracker:
    """Holds a ``TrackerState``; ``update`` feeds one observation, ``estimate`` reads the belief."""

    def __init__(self, cfg: LocalizationConfig) -> None:
        self.cfg = cfg
        self._state = TrackerState()

    @property
    def state(self) -> TrackerState:
        return self._state

    def reset(self) -> None:
        self._state = TrackerState()

    def gates(self, obs: SleeveObservation) -> bool:
        """Would ``update(obs)`` accept it as the tracked sleeve? (False before initialisation.)"""
        return tracker_gates(self._state, obs, self.cfg)

    def update(self, obs: SleeveObservation) -> bool:
        """Feed one observation; True when it was accepted."""
        self._state, accepted = tracker_step(self._state, obs, self.cfg)
        return accepted

    def estimate(self, now_ns: int) -> SleeveEstimate | None:
        return estimate_of(self._state, now_ns, self.cfg)
