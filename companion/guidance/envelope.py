"""The safety envelope applied to every setpoint before it is streamed: a pure function.

The envelope, for an approach armed at ``arm_p_ned_m`` with the sleeve believed at ``sleeve_p_ned_m``:
- horizontally within ``max_radius_m`` of the arming position;
- vertically ``z_min <= z <= z_max`` (NED, z down), where
  ``z_min = arm_z - max_radius_m`` (never more than the radius above the arming position) and
  ``z_max = min(arm_z + max_radius_m, z_sleeve - min_clearance_m - max(0, dock_point_body_z))``
  (never closer than ``min_clearance_m`` above the sleeve *estimate*, for the body origin and the docking
  point alike; the clearance applies everywhere, not only near the sleeve. Above the real sleeve it is less
  by the estimate's error, which guidance bounds by ``max_target_jump_m`` and ``max_target_drift_v_m``).
  If the two bounds cross (a sleeve estimate more than the radius above the arming position), the
  clearance wins: ``z_min = z_max``;
- every number finite; the yaw wrapped onto [-pi, pi);
- at most ``step_limit_m`` (3-D) from the last emitted setpoint: ``max_step_m``, and never more than twice
  the largest move the speed limits allow in the longest tick the controller plans (2 / ``rate_hz``): 0.09 m
  at 50 Hz by default, 4.5 m/s, where ``max_step_m`` alone (0.25 m) allowed 12.5 m/s. The step bound yields
  only where the envelope itself moved this tick (a new sleeve estimate raising ``z_max``): staying inside
  comes first;
- a heading at most ``yaw_step_limit_rad`` (``max_yaw_rate_dps`` over 2 / ``rate_hz``) from the last
  emitted setpoint's: no yaw jump, whatever the planner proposes;
- a velocity feed-forward within ``max_speed_h_mps`` horizontally and ``max_speed_v_mps`` vertically, else
  dropped (the position alone is a valid setpoint).

The planner keeps inside all of these by itself: the envelope is the last gate, not the limiter.

A candidate that cannot be made safe (None, a non-finite position) becomes a hold of the last emitted
setpoint, else of the current vehicle position clamped into the envelope, else of the arming pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.config import GuidanceConfig
from companion.domain import Setpoint, Vec3, VehicleState
from companion.guidance.planner import wrap_yaw

__all__ = ["EnvelopeContext", "EnvelopeResult", "apply_envelope", "envelope_bounds", "inside_envelope",
           "step_limit_m", "yaw_step_limit_rad"]


def step_limit_m(cfg: GuidanceConfig) -> float:
    """The largest 3-D setpoint move per tick the envelope lets through."""
    longest_tick_s = 2.0 / cfg.rate_hz  # the controller's dt cap
    return min(cfg.max_step_m, 2.0 * math.hypot(cfg.max_speed_h_mps, cfg.max_speed_v_mps) * longest_tick_s)


def yaw_step_limit_rad(cfg: GuidanceConfig) -> float:
    """The largest heading change per tick the envelope lets through (the yaw-rate limit over the longest
    tick the controller plans)."""
    return math.radians(cfg.max_yaw_rate_dps) * 2.0 / cfg.rate_hz


@dataclass(frozen=True)
class EnvelopeContext:
    """The references the envelope is built from. ``last`` must itself have been emitted by the envelope."""

    cfg: GuidanceConfig
    arm_p_ned_m: Vec3
    arm_yaw_rad: float
    sleeve_p_ned_m: Vec3 | None = None
    last: Setpoint | None = None
    vehicle: VehicleState | None = None

    def __post_init__(self) -> None:
        if not all(math.isfinite(c) for c in (*self.arm_p_ned_m, self.arm_yaw_rad)):
            raise ValueError(f"envelope: arming pose must be finite, got {self.arm_p_ned_m} "
                             f"yaw {self.arm_yaw_rad}")
        if self.sleeve_p_ned_m is not None and not all(math.isfinite(c) for c in self.sleeve_p_ned_m):
            raise ValueError(f"envelope: sleeve position must be finite or None, got {self.sleeve_p_ned_m}")


@dataclass(frozen=True)
class EnvelopeResult:
    setpoint: Setpoint
    modified: bool
    reason: str  # what the envelope changed ("" when nothing)


def envelope_bounds(ctx: EnvelopeContext) -> tuple[float, float]:
    """(z_min, z_max) in NED: the allowed altitude band."""
    g = ctx.cfg
    az = ctx.arm_p_ned_m[2]
    z_min, z_max = az - g.max_radius_m, az + g.max_radius_m
    if ctx.sleeve_p_ned_m is not None:
        z_max = min(z_max, ctx.sleeve_p_ned_m[2] - g.min_clearance_m - max(0.0, g.dock_point_body_m[2]))
    return min(z_min, z_max), z_max


def inside_envelope(sp: Setpoint, ctx: EnvelopeContext, tol_m: float = 1e-9) -> bool:
    """Whether ``sp`` satisfies every bound of the envelope (the step bound excluded)."""
    vals = (*sp.p_ned_m, sp.yaw_rad, *(sp.v_ned_mps or ()))
    if not all(math.isfinite(v) for v in vals):
        return False
    z_min, z_max = envelope_bounds(ctx)
    dh = math.hypot(sp.p_ned_m[0] - ctx.arm_p_ned_m[0], sp.p_ned_m[1] - ctx.arm_p_ned_m[1])
    return dh <= ctx.cfg.max_radius_m + tol_m and z_min - tol_m <= sp.p_ned_m[2] <= z_max + tol_m


def _clamp(p: Vec3, ctx: EnvelopeContext) -> Vec3:
    ax, ay, _ = ctx.arm_p_ned_m
    dx, dy = p[0] - ax, p[1] - ay
    dh = math.hypot(dx, dy)
    r = ctx.cfg.max_radius_m
    z_min, z_max = envelope_bounds(ctx)
    z = min(max(p[2], z_min), z_max)
    if dh <= r:  # inside: p itself (ax + (p - ax) can differ from p in the last bit)
        return (p[0], p[1], z)
    # a hair inside, so that rounding never leaves the clamped point outside
    k = r / dh * (1.0 - 1e-12)
    return (ax + dx * k, ay + dy * k, z)


def _finite(xs: tuple[float, ...]) -> bool:
    return all(math.isfinite(x) for x in xs)


def _fallback(ctx: EnvelopeContext) -> tuple[Vec3, float, str]:
    if ctx.last is not None:
        return ctx.last.p_ned_m, ctx.last.yaw_rad, "holding the last setpoint"
    v = ctx.vehicle
    if v is not None and _finite(v.p_ned_m):
        yaw = v.yaw_rad if _finite(v.q_ned_frd) and math.isfinite(v.yaw_rad) else ctx.arm_yaw_rad
        return v.p_ned_m, yaw, "holding the vehicle position"
    return ctx.arm_p_ned_m, ctx.arm_yaw_rad, "holding the arming pose"


def apply_envelope(candidate: Setpoint | None, ctx: EnvelopeContext) -> EnvelopeResult:
    """Make ``candidate`` safe (see the module docstring); always returns a setpoint inside the envelope."""
    reasons: list[str] = []
    t_ns = candidate.t_ns if candidate is not None else (ctx.last.t_ns if ctx.last is not None else 0)
    label = candidate.reason if candidate is not None else ""
    v: Vec3 | None = None
    if candidate is None or not _finite(candidate.p_ned_m):
        p, yaw, why = _fallback(ctx)
        reasons.append(("no setpoint" if candidate is None else "non-finite position") + f": {why}")
        if candidate is not None and math.isfinite(candidate.yaw_rad) and ctx.last is None:
            yaw = candidate.yaw_rad
    else:
        p, yaw = candidate.p_ned_m, candidate.yaw_rad
        v = candidate.v_ned_mps
        if not math.isfinite(yaw):
            _, yaw, _ = _fallback(ctx)
            reasons.append("non-finite yaw: keeping the previous heading")
        if v is not None and not _finite(v):
            v = None
            reasons.append("non-finite velocity feed-forward dropped")
    if not math.isfinite(yaw):
        yaw = ctx.arm_yaw_rad
    g = ctx.cfg
    if v is not None and (math.hypot(v[0], v[1]) > g.max_speed_h_mps * (1.0 + 1e-9)
                          or abs(v[2]) > g.max_speed_v_mps * (1.0 + 1e-9)):
        reasons.append(f"velocity feed-forward ({math.hypot(v[0], v[1]):.2f} m/s horizontal, {v[2]:+.2f} m/s "
                       "vertical) over the speed limits dropped")
        v = None
    if ctx.last is not None:
        dyaw = wrap_yaw(yaw - ctx.last.yaw_rad)
        lim = yaw_step_limit_rad(g)
        if abs(dyaw) > lim * (1.0 + 1e-9):  # (a rounding margin, as for the speeds above)
            yaw = ctx.last.yaw_rad + math.copysign(lim, dyaw)
            reasons.append(f"yaw step {math.degrees(abs(dyaw)):.1f} deg limited to {math.degrees(lim):.2f} deg")
    clamped = _clamp(p, ctx)
    if clamped != tuple(p):
        reasons.append(_clamp_reason(p, clamped, ctx))
    p = clamped
    last = ctx.last
    step_m = step_limit_m(g)
    if last is not None:
        d = math.dist(p, last.p_ned_m)
        if d > step_m:
            k = step_m / d * (1.0 - 1e-12)
            stepped: Vec3 = (last.p_ned_m[0] + (p[0] - last.p_ned_m[0]) * k,
                             last.p_ned_m[1] + (p[1] - last.p_ned_m[1]) * k,
                             last.p_ned_m[2] + (p[2] - last.p_ned_m[2]) * k)
            p = _clamp(stepped, ctx)  # only moves it when the envelope itself moved this tick
            moved = math.dist(p, last.p_ned_m)
            if moved > step_m + 1e-9:
                reasons.append(f"the envelope moved: a step of {moved:.2f} m to stay inside")
            else:
                reasons.append(f"step {d:.2f} m limited to {step_m:.3g} m")
    if reasons and v is not None:
        v = None  # the feed-forward no longer matches the position
    out = Setpoint(t_ns, (float(p[0]), float(p[1]), float(p[2])), wrap_yaw(float(yaw)), v,
                   label + (" [envelope: " + "; ".join(reasons) + "]" if reasons else ""))
    return EnvelopeResult(out, bool(reasons), "; ".join(reasons))


def _clamp_reason(p: Vec3, c: Vec3, ctx: EnvelopeContext) -> str:
    parts = []
    if (p[0], p[1]) != (c[0], c[1]):
        parts.append(f"held within {ctx.cfg.max_radius_m:g} m of the arming position")
    if p[2] != c[2]:
        _, z_max = envelope_bounds(ctx)
        if c[2] == z_max and p[2] > z_max:
            by_sleeve = ctx.sleeve_p_ned_m is not None and z_max < ctx.arm_p_ned_m[2] + ctx.cfg.max_radius_m
            parts.append(f"held {ctx.cfg.min_clearance_m:g} m above the sleeve" if by_sleeve
                         else "held above the floor")
        else:
            parts.append("held below the ceiling")
    return ", ".join(parts)
