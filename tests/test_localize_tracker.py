"""The sleeve tracker: convergence, outlier rejection, yaw modulo pi, re-initialisation, confidence, age."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.config import LocalizationConfig
from companion.domain import OrientedBox, SleeveObservation
from companion.localize.tracker import SleeveTracker, TrackerState, estimate_of, tracker_step

CFG = LocalizationConfig()
BOX = OrientedBox(424.0, 240.0, 120.0, 12.0, 0.0)


def obs(t_s: float, p: tuple[float, float, float], yaw_rad: float, distance_m: float = 2.0,
        refined: bool = True) -> SleeveObservation:
    return SleeveObservation(
        t_ns=int(t_s * 1e9), p_ned_m=p, yaw_rad=(yaw_rad + math.pi / 2) % math.pi - math.pi / 2, length_m=0.6,
        diameter_m=0.06, distance_m=distance_m, box_coarse=BOX, box_fine=BOX, refined=refined,
        n_depth_samples=30, depth_spread_m=0.01, score=0.9)


def noisy_stream(rng: np.random.Generator, n: int, p0: tuple[float, float, float], yaw0: float,
                 sigma_m: float = 0.02, sigma_yaw_deg: float = 1.5, t0: float = 0.0):
    for i in range(n):
        p = tuple(float(v) for v in np.asarray(p0) + rng.normal(0.0, sigma_m, 3))
        yield obs(t0 + 0.05 * i, p, yaw0 + math.radians(rng.normal(0.0, sigma_yaw_deg)))


@pytest.mark.parametrize("drift", [CFG.tracker_drift_m_per_sqrt_s, 0.03])
def test_tracker_converges_on_a_static_sleeve_and_becomes_confident(drift: float) -> None:
    rng = np.random.default_rng(0)
    cfg = replace(CFG, tracker_drift_m_per_sqrt_s=drift)
    tr = SleeveTracker(cfg)
    assert tr.estimate(0) is None
    p0 = (5.0, -3.0, -11.1)
    for o in noisy_stream(rng, 60, p0, math.radians(30)):
        tr.update(o)
    est = tr.estimate(int(3.0 * 1e9))
    assert est is not None
    # within three of its own sigmas; 1.5 cm with an RTK-grade drift (1 cm per sqrt(s))
    assert est.p_ned_m == pytest.approx(p0, abs=min(0.015 if drift <= 0.01 else 1.0, 3 * max(est.sigma_p_m)))
    assert math.degrees(est.yaw_rad) == pytest.approx(30.0, abs=1.0)
    assert est.confident
    assert est.n_observations >= 55
    assert max(est.sigma_p_m) < 0.02
    assert est.length_m == pytest.approx(0.6) and est.diameter_m == pytest.approx(0.06)


def test_tracker_is_not_confident_before_enough_observations() -> None:
    rng = np.random.default_rng(1)
    tr = SleeveTracker(CFG)
    for o in noisy_stream(rng, CFG.tracker_min_observations - 1, (0.0, 0.0, -10.0), 0.0):
        tr.update(o)
    est = tr.estimate(0)
    assert est is not None and not est.confident


def test_tracker_rejects_outliers_without_moving() -> None:
    rng = np.random.default_rng(2)
    tr = SleeveTracker(CFG)
    p0 = (1.0, 2.0, -10.0)
    for o in noisy_stream(rng, 30, p0, 0.5):
        tr.update(o)
    before = tr.estimate(int(1.5e9))
    assert before is not None
    assert not tr.update(obs(1.6, (1.6, 2.0, -10.0), 0.5))  # 60 cm off
    assert not tr.update(obs(1.65, p0, 0.5 + math.radians(40)))  # yaw 40 deg off
    after = tr.estimate(int(1.7e9))
    assert after is not None
    assert after.p_ned_m == pytest.approx(before.p_ned_m, abs=1e-9)
    assert after.t_last_observation_ns == before.t_last_observation_ns
    assert tr.update(obs(1.7, p0, 0.5))


def test_an_early_outlier_does_not_seed_the_filter() -> None:
    rng = np.random.default_rng(3)
    tr = SleeveTracker(CFG)
    assert not tr.update(obs(0.0, (9.0, 9.0, -3.0), 1.0))  # a false detection first
    for o in noisy_stream(rng, 20, (0.0, 0.0, -10.0), 0.0, t0=0.05):
        tr.update(o)
    est = tr.estimate(int(1.1e9))
    assert est is not None and est.p_ned_m == pytest.approx((0.0, 0.0, -10.0), abs=0.02)


def test_yaw_near_the_wrap_around_averages_across_plus_minus_ninety_degrees() -> None:
    tr = SleeveTracker(CFG)
    for i in range(20):
        yaw = math.radians(89.0 if i % 2 else -89.0)  # the same line, either side of the wrap
        assert tr.update(obs(0.05 * i, (0.0, 0.0, -10.0), yaw)) or i < 2
    est = tr.estimate(int(1e9))
    assert est is not None
    err = (est.yaw_rad - math.pi / 2 + math.pi / 2) % math.pi - math.pi / 2
    assert abs(math.degrees(err)) < 1.5  # 90 deg, not 0
    assert -math.pi / 2 <= est.yaw_rad < math.pi / 2


def test_tracker_reinitialises_after_many_consistent_rejections() -> None:
    rng = np.random.default_rng(4)
    tr = SleeveTracker(CFG)
    for o in noisy_stream(rng, 20, (0.0, 0.0, -10.0), 0.0):
        tr.update(o)
    # the position estimate jumps by 1 m (e.g. a local-position reset); the tracker follows after the limit
    jumped = noisy_stream(rng, CFG.tracker_reset_after_rejects + 5, (1.0, 0.0, -10.0), 0.0, t0=2.0)
    for i, o in enumerate(jumped):
        tr.update(o)
        if i < CFG.tracker_reset_after_rejects - 2:
            est = tr.estimate(o.t_ns)
            assert est is not None and est.p_ned_m[0] < 0.1
    est = tr.estimate(int(4e9))
    assert est is not None and est.p_ned_m[0] == pytest.approx(1.0, abs=0.03)


def test_uncertainty_grows_and_age_counts_while_no_observation_arrives() -> None:
    rng = np.random.default_rng(5)
    state = TrackerState()
    for o in noisy_stream(rng, 40, (0.0, 0.0, -10.0), 0.0):
        state, _ = tracker_step(state, o, CFG)
    now = estimate_of(state, state.t_last_observation_ns, CFG)
    later = estimate_of(state, state.t_last_observation_ns + int(30e9), CFG)
    assert now is not None and later is not None
    assert later.sigma_p_m[0] > now.sigma_p_m[0] * 2
    assert later.age_s(later.t_ns) == pytest.approx(30.0)
    assert not later.confident


def test_far_and_unrefined_observations_weigh_less() -> None:
    from companion.localize.tracker import measurement_sigma

    near, _ = measurement_sigma(obs(0, (0, 0, 0), 0, distance_m=1.5), CFG)
    far, _ = measurement_sigma(obs(0, (0, 0, 0), 0, distance_m=5.0), CFG)
    coarse, _ = measurement_sigma(obs(0, (0, 0, 0), 0, distance_m=1.5, refined=False), CFG)
    assert far > 4 * near and coarse == pytest.approx(3 * near)


def test_a_reinitialised_filter_is_confident_only_after_fresh_gated_observations() -> None:
    """The rejected group that re-seeds the filter was never gated against a filter: it counts as the
    consensus minimum, not as up to 12 accepted observations."""
    rng = np.random.default_rng(7)
    tr = SleeveTracker(CFG)
    for o in noisy_stream(rng, 20, (0.0, 0.0, -10.0), 0.0):
        tr.update(o)
    other = list(noisy_stream(rng, CFG.tracker_reset_after_rejects + 10, (0.0, 0.45, -10.0), 0.0, t0=2.0))
    k = CFG.tracker_reset_after_rejects
    for o in other[:k]:
        tr.update(o)
    est = tr.estimate(other[k - 1].t_ns)
    assert est is not None and est.p_ned_m[1] == pytest.approx(0.45, abs=0.05)  # re-seeded on the new one
    need = min(3, CFG.tracker_min_observations)
    assert est.n_observations == need and not est.confident
    fresh = CFG.tracker_min_observations - need
    for o in other[k:k + fresh - 1]:
        assert tr.update(o)
    assert not tr.estimate(other[k + fresh - 2].t_ns).confident  # type: ignore[union-attr]
    assert tr.update(other[k + fresh - 1])
    assert tr.estimate(other[k + fresh - 1].t_ns).confident  # type: ignore[union-attr]


def test_gates_tells_the_tracked_sleeve_from_another_without_changing_the_state() -> None:
    rng = np.random.default_rng(8)
    tr = SleeveTracker(CFG)
    a = obs(0.0, (0.0, 0.0, -10.0), 0.0)
    assert not tr.gates(a)  # nothing tracked yet
    for o in noisy_stream(rng, 20, (0.0, 0.0, -10.0), 0.0):
        tr.update(o)
    before = tr.state
    assert tr.gates(obs(1.1, (0.005, 0.0, -10.0), 0.0))
    assert not tr.gates(obs(1.1, (0.0, 0.45, -10.0), 0.0))
    assert not tr.gates(obs(1.1, (0.0, 0.0, -10.0), math.radians(40)))
    assert tr.state == before


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracker_follows_the_drift_of_the_local_frame_without_rejecting_the_sleeve(seed: int) -> None:
    """The sleeve is fixed in the world; PX4's GNSS position estimate wanders (here a rough Gauss-Markov bias of
    0.3 m one-sigma, 60 s correlation time, without the EKF's smoothing: it moves ~5 cm in a second), so it
    moves in the local frame. At the default 1 cm per sqrt(s) of process noise the filter lags, gates the
    sleeve's observations out and re-seeds over and over; the key set to 3 cm follows it."""
    rng = np.random.default_rng(seed)
    tr = SleeveTracker(replace(CFG, tracker_drift_m_per_sqrt_s=0.03))
    p0 = np.array([5.0, -3.0, -11.1])
    bias = np.zeros(3)
    dt, sigma, tau = 0.05, np.array([0.3, 0.3, 0.1]), 60.0
    accepted = 0
    n = 600  # 30 s at 20 Hz
    for i in range(n):
        bias += -bias * dt / tau + sigma * math.sqrt(2 * dt / tau) * rng.standard_normal(3)
        p = tuple(float(v) for v in p0 + bias + rng.normal(0.0, 0.02, 3))
        accepted += tr.update(obs(0.05 * i, p, math.radians(30) + math.radians(rng.normal(0.0, 1.5))))
    est = tr.estimate(int(0.05 * (n - 1) * 1e9))
    assert est is not None and est.confident
    assert accepted >= 0.97 * n
    assert np.linalg.norm(np.asarray(est.p_ned_m) - (p0 + bias)) < 0.04


def test_a_sleeve_seen_from_the_hover_identify_range_becomes_confident() -> None:
    """Refined observations of a static sleeve 4-7 m away at 15 frames/s: the tracker must become confident
    with the default process noise (at 3 cm per sqrt(s) one 7 m away never did)."""
    for distance_m in (4.0, 7.0):
        rng = np.random.default_rng(3)
        tr = SleeveTracker(CFG)
        p0 = (5.0, -3.0, -11.1)
        for i in range(60):
            p = tuple(float(v) for v in np.asarray(p0) + rng.normal(0.0, 0.02 * (distance_m / 2) ** 2, 3))
            tr.update(obs(i / 15.0, p, 0.3, distance_m=distance_m))
        est = tr.estimate(int(59 / 15.0 * 1e9))
        assert est is not None and est.confident, (distance_m, est)
