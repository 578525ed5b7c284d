"""Local-clustering refinement on synthetic depth images built here (sleeve, conductor, ground, holes)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import LocalizationConfig
from companion.domain import OrientedBox
from companion.localize.kmeans import kmeans_1d, kmeans_1d_lloyd
from companion.localize.refine import refine_box, roi_bounds

CFG = LocalizationConfig()
W, H = 320, 240


def scene(cx: float = 160.3, cy: float = 120.6, angle: float = 0.3, length: float = 100.0,
          width: float = 10.0, cond_width: float = 4.0, z_sleeve: float = 3.0, z_ground: float = 8.0,
          noise_m: float = 0.0, holes: float = 0.0, seed: int = 0) -> tuple[np.ndarray, OrientedBox]:
    """Depth image of a sleeve (a band of ``width`` px, ``length`` px long) on a conductor (``cond_width`` px,
    across the whole image) above sloping ground; the true box by the renderer's convention."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    c, s = math.cos(angle), math.sin(angle)
    along = (xx - cx) * c + (yy - cy) * s
    across = (yy - cy) * c - (xx - cx) * s
    depth = z_ground + 0.003 * (xx - W / 2)
    sleeve = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    depth[np.abs(across) <= cond_width / 2] = z_sleeve
    depth[sleeve] = z_sleeve
    if noise_m:
        depth = depth + rng.normal(0.0, noise_m, depth.shape)
    if holes:
        depth[rng.random(depth.shape) < holes] = 0.0
    ys, xs = np.nonzero(sleeve)
    (rcx, rcy), (rw, rh), ang = cv2.minAreaRect(np.stack([xs, ys], 1).astype(np.float32))
    truth = OrientedBox.from_min_area_rect(((rcx, rcy), (rw + 1.0, rh + 1.0), ang))
    return depth.astype(np.float32), truth


def perturbed(b: OrientedBox, dx: float = 4.0, dy: float = -3.0, fl: float = 0.9, fw: float = 1.3,
              da_deg: float = 6.0) -> OrientedBox:
    return OrientedBox.from_sides(b.cx_px + dx, b.cy_px + dy, b.length_px * fl, b.width_px * fw,
                                  b.angle_rad + math.radians(da_deg), 0.8)


def angle_err_deg(a: float, b: float) -> float:
    return abs(math.degrees((a - b + math.pi / 2) % math.pi - math.pi / 2))


@pytest.mark.parametrize("angle", [0.0, 0.3, -0.8, 1.2, math.pi / 2 - 0.01, -math.pi / 2])
def test_refinement_recovers_the_sleeve_box_and_trims_the_conductor(angle: float) -> None:
    depth, truth = scene(angle=angle)
    res = refine_box(depth, perturbed(truth), CFG)
    assert res.refined, res.reason
    assert res.trimmed
    b = res.box
    assert abs(b.cx_px - truth.cx_px) < 1.0 and abs(b.cy_px - truth.cy_px) < 1.0
    assert abs(b.length_px - truth.length_px) < 2.0
    assert abs(b.width_px - truth.width_px) < 0.6
    assert angle_err_deg(b.angle_rad, truth.angle_rad) < 0.7
    assert res.sleeve_depth_m == pytest.approx(3.0, abs=0.01)


@pytest.mark.parametrize("quantised", [False, True], ids=["smooth", "mm"])
@pytest.mark.parametrize("angle", [0.0, 0.3, math.pi / 2])
def test_a_curved_sleeve_with_nothing_else_in_range_is_one_surface(angle: float, quantised: bool) -> None:
    """Only the sleeve's round face (3 cm deep) and the conductor's have depth (the ground beyond range) and
    there is no noise: k-means (k = 3) splits the sleeve's face into clusters of almost no spread, which must
    merge back into the whole sleeve (they did not: 6 px of the 10 at angle 0)."""
    _, truth = scene(angle=angle)  # the true box; the depth image is built below
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    across = (yy - 120.6) * math.cos(angle) - (xx - 160.3) * math.sin(angle)
    along = (xx - 160.3) * math.cos(angle) + (yy - 120.6) * math.sin(angle)
    d = np.zeros((H, W))
    for half_px, depth_m, where in ((2.0, 0.012, np.abs(across) <= 2.0),
                                    (5.0, 0.03, (np.abs(across) <= 5.0) & (np.abs(along) <= 50.0))):
        d[where] = 3.0 - depth_m * np.sqrt(np.clip(1.0 - (across[where] / half_px) ** 2, 0.0, 1.0))
    if quantised:
        d = np.round(d * 1000.0) / 1000.0
    res = refine_box(d.astype(np.float32), perturbed(truth), CFG)
    assert res.refined, res.reason
    assert abs(res.box.width_px - truth.width_px) < 0.6, (res.box.width_px, truth.width_px)
    assert abs(res.box.length_px - truth.length_px) < 2.0


def test_refinement_handles_depth_noise_and_holes() -> None:
    depth, truth = scene(noise_m=0.03, holes=0.1, seed=3)
    res = refine_box(depth, perturbed(truth), CFG)
    assert res.refined, res.reason
    assert abs(res.box.length_px - truth.length_px) < 4.0
    assert abs(res.box.width_px - truth.width_px) < 1.5
    assert angle_err_deg(res.box.angle_rad, truth.angle_rad) < 1.5


def test_refinement_without_a_conductor_keeps_the_whole_sleeve() -> None:
    depth, truth = scene(cond_width=0.0)
    res = refine_box(depth, perturbed(truth, fl=1.1), CFG)
    assert res.refined and not res.trimmed
    assert abs(res.box.length_px - truth.length_px) < 1.0


def test_refinement_chooses_the_cluster_under_the_box_not_a_nearer_object_beside_it() -> None:
    depth, truth = scene()
    # a nearer object (a branch at 1.5 m) inside the region of interest, off the sleeve
    x0, y0, _, _ = roi_bounds(truth, W, H, CFG)
    depth[y0:y0 + 12, x0:x0 + 40] = 1.5
    res = refine_box(depth, perturbed(truth), CFG)
    assert res.refined, res.reason
    assert res.sleeve_depth_m == pytest.approx(3.0, abs=0.01)
    assert abs(res.box.cx_px - truth.cx_px) < 1.0


def test_refinement_ignores_a_parallel_conductor_at_the_same_depth() -> None:
    depth, truth = scene(angle=0.0)
    depth[int(truth.cy_px) + 14:int(truth.cy_px) + 17, :] = 3.0  # another conductor 15 px below
    res = refine_box(depth, perturbed(truth, fw=1.0), CFG)
    assert res.refined, res.reason
    assert abs(res.box.width_px - truth.width_px) < 0.6


def test_refinement_keeps_an_obliquely_seen_sleeve_whose_depth_changes_along_it() -> None:
    depth, truth = scene(angle=0.5, noise_m=0.01, seed=4)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    along = (xx - truth.cx_px) * math.cos(0.5) + (yy - truth.cy_px) * math.sin(0.5)
    near = depth < 5.0
    depth[near] += (0.004 * along[near]).astype(np.float32)  # 40 cm deeper from one end to the other
    res = refine_box(depth, perturbed(truth), CFG)
    assert res.refined, res.reason
    assert abs(res.box.length_px - truth.length_px) < 2.5


def test_a_thick_conductor_leaving_the_region_obliquely_is_still_trimmed() -> None:
    # conductor 0.75 of the sleeve's width; where it crosses the region's corners its slices look thinner
    depth, truth = scene(angle=0.52, length=120.0, width=16.0, cond_width=12.0)
    res = refine_box(depth, perturbed(truth, fl=1.05, fw=1.0, da_deg=2.0), CFG)
    assert res.refined and res.trimmed, res.reason
    assert abs(res.box.length_px - truth.length_px) < 2.5


def test_refinement_grows_the_region_when_the_coarse_box_is_far_too_short() -> None:
    depth, truth = scene(angle=0.0, length=160.0)
    res = refine_box(depth, perturbed(truth, dx=0, dy=0, fl=0.65, da_deg=0), CFG)
    assert res.refined, res.reason
    assert abs(res.box.length_px - truth.length_px) < 2.0


def test_refinement_falls_back_to_the_coarse_box_without_depth() -> None:
    depth, truth = scene()
    coarse = perturbed(truth)
    res = refine_box(np.zeros_like(depth), coarse, CFG)
    assert not res.refined
    assert "depth" in res.reason
    assert res.box == coarse


def test_refinement_falls_back_when_nothing_stands_out_under_the_box() -> None:
    flat = np.full((H, W), 6.0, np.float32)
    coarse = OrientedBox(160.0, 120.0, 80.0, 8.0, 0.2)
    res = refine_box(flat, coarse, CFG)
    # a flat ground is one cluster: a "sleeve" covering the whole region is implausible
    assert not res.refined
    assert res.box == coarse


def test_refinement_falls_back_for_a_box_centred_outside_the_image() -> None:
    depth, _ = scene()
    res = refine_box(depth, OrientedBox(-40.0, 500.0, 50.0, 6.0, 0.0), CFG)
    assert not res.refined
    assert 0 <= res.box.cx_px <= W - 1 and 0 <= res.box.cy_px <= H - 1


def test_min_area_rect_normalisation_agrees_for_both_opencv_conventions() -> None:
    # the same 60 x 10 box whose long side points at 20 deg, as OpenCV >= 4.5 ((0, 90]) and as
    # OpenCV 5 / < 4.5 ([-90, 0)) report it
    new = ((100.0, 50.0), (60.0, 10.0), 20.0)
    old = ((100.0, 50.0), (10.0, 60.0), -70.0)
    a = OrientedBox.from_min_area_rect(new)
    b = OrientedBox.from_min_area_rect(old)
    for box in (a, b):
        assert box.length_px == pytest.approx(60.0) and box.width_px == pytest.approx(10.0)
        assert math.degrees(box.angle_rad) == pytest.approx(20.0)
    # vertical: 90 in one convention, -90 in the other, both normalised to -90
    v1 = OrientedBox.from_min_area_rect(((0.0, 0.0), (60.0, 10.0), 90.0))
    v2 = OrientedBox.from_min_area_rect(((0.0, 0.0), (10.0, 60.0), 0.0))
    assert v1.angle_rad == pytest.approx(-math.pi / 2) and v2.angle_rad == pytest.approx(-math.pi / 2)
    # and what this OpenCV returns for a rasterised 20-degree bar gives the same box
    pts = np.array([[100 + t * math.cos(math.radians(20)) - u * math.sin(math.radians(20)),
                     50 + t * math.sin(math.radians(20)) + u * math.cos(math.radians(20))]
                    for t in np.linspace(-30, 30, 61) for u in np.linspace(-5, 5, 11)], np.float32)
    c = OrientedBox.from_min_area_rect(cv2.minAreaRect(pts))
    assert math.degrees(c.angle_rad) == pytest.approx(20.0, abs=0.01)
    assert c.length_px == pytest.approx(60.0, abs=0.01)


def test_kmeans_1d_matches_scikit_learn_on_a_depth_mixture() -> None:
    from sklearn.cluster import KMeans

    rng = np.random.default_rng(1)
    v = np.concatenate([rng.normal(3.0, 0.02, 500), rng.normal(7.5, 0.2, 3000), rng.normal(9.0, 0.1, 1500)])
    ref = np.sort(KMeans(n_clusters=3, n_init=10, random_state=0).fit(v[:, None]).cluster_centers_.ravel())
    for res in (kmeans_1d(v, 3), kmeans_1d_lloyd(v, 3)):
        assert res.k == 3
        assert np.allclose(res.centres, ref, atol=0.03)
        assert res.counts.sum() == v.size
        lab = res.labels(v)
        assert np.array_equal(np.bincount(lab, minlength=3), res.counts)


def test_kmeans_1d_is_deterministic_and_handles_degenerate_input() -> None:
    v = np.random.default_rng(2).normal(5.0, 1.0, 1000)
    a, b = kmeans_1d(v, 3), kmeans_1d(v.copy(), 3)
    assert np.array_equal(a.centres, b.centres)
    const = kmeans_1d(np.full(50, 4.0), 3)
    assert const.k == 1 and const.centres[0] == pytest.approx(4.0)
    two = kmeans_1d(np.array([1.0, 1.0, 9.0]), 3)
    assert two.k == 2
    with pytest.raises(ValueError):
        kmeans_1d(np.array([]), 3)


@st.composite
def random_case(draw: st.DrawFn) -> tuple[np.ndarray, OrientedBox]:
    h = draw(st.integers(8, 60))
    w = draw(st.integers(8, 80))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["noise", "blobs", "zeros", "scene"]))
    if kind == "noise":
        depth = rng.uniform(0.0, 12.0, (h, w))
    elif kind == "zeros":
        depth = np.zeros((h, w))
    elif kind == "blobs":
        depth = np.full((h, w), rng.uniform(1, 9))
        for _ in range(int(rng.integers(1, 6))):
            y, x = rng.integers(0, h), rng.integers(0, w)
            depth[max(0, y - 3):y + 4, max(0, x - 10):x + 10] = rng.uniform(0.5, 9)
        depth[rng.random((h, w)) < rng.uniform(0, 0.5)] = 0.0
    else:
        depth = np.full((h, w), 8.0)
        c, s = math.cos(rng.uniform(-3, 3)), math.sin(rng.uniform(-3, 3))
        yy, xx = np.mgrid[0:h, 0:w]
        band = np.abs((yy - h / 2) * c - (xx - w / 2) * s) < rng.uniform(0.5, 4)
        depth[band] = rng.uniform(1, 5)
    box = OrientedBox.from_sides(draw(st.floats(-20, w + 20)), draw(st.floats(-20, h + 20)),
                                 draw(st.floats(0.0, 150.0)), draw(st.floats(0.0, 40.0)),
                                 draw(st.floats(-4.0, 4.0)))
    return depth.astype(np.float32), box


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_case())
def test_refinement_never_returns_a_box_outside_the_image_or_of_negative_size(case: tuple) -> None:
    depth, box = case
    h, w = depth.shape
    res = refine_box(depth, box, CFG)
    b = res.box
    vals = (b.cx_px, b.cy_px, b.length_px, b.width_px, b.angle_rad)
    assert all(math.isfinite(v) for v in vals)
    assert b.length_px >= b.width_px >= 0.0
    assert -math.pi / 2 <= b.angle_rad < math.pi / 2
    assert 0.0 <= b.cx_px <= w - 1 and 0.0 <= b.cy_px <= h - 1
    if res.refined:
        c = b.corners_px()
        assert c[:, 0].min() >= -1.0 and c[:, 0].max() <= w and c[:, 1].min() >= -1.0 and c[:, 1].max() <= h
        assert res.n_pixels >= 5


def _conductor_sleeve_scene(length_px: float = 200.0) -> np.ndarray:
    """640x480: ground at 9 m, a horizontal conductor (8 px) at 1 m, a sleeve (24 px) on it, centre x 320.5."""
    d = np.full((480, 640), 9.0, np.float32)
    d[237:245, :] = 1.0
    if length_px:
        x0 = round(320.5 - length_px / 2)
        d[229:253, x0 : x0 + int(length_px)] = 1.0
    return d


def test_a_fit_still_cut_by_its_grown_region_is_not_refined() -> None:
    """A coarse box too short and shifted: the first fit ran into its region of interest, the retry with a
    grown region failed, and the first (cut) fit was returned as refined: centre 8.7 cm off at 1 m."""
    depth = _conductor_sleeve_scene()
    res = refine_box(depth, OrientedBox(360.5, 240.6, 100.0, 28.0, 0.0, 0.8), LocalizationConfig())
    assert not res.refined and "region of interest" in res.reason
    # the same sleeve, a coarse box of about its size: refined, centred
    ok = refine_box(depth, OrientedBox(322.0, 240.6, 190.0, 28.0, 0.0, 0.8), LocalizationConfig())
    assert ok.refined and abs(ok.box.cx_px - 320.0) < 2.0, (ok.reason, ok.box)


def test_a_bare_conductor_is_not_refined_into_a_sleeve() -> None:
    """A detector false positive on a conductor with no sleeve: the conductor runs past any region."""
    depth = _conductor_sleeve_scene(length_px=0.0)
    for length in (200.0, 120.0):
        res = refine_box(depth, OrientedBox(320.0, 240.0, length, 24.0, 0.0, 0.6), LocalizationConfig())
        assert not res.refined, res.reason


def test_a_retry_fit_that_still_runs_into_its_grown_region_is_not_refined() -> None:
    d = np.full((480, 640), 9.0, np.float32)  # ground at 9 m, a tilted 110x12 px sleeve at 1 m, centre x 247.6
    cv2.fillPoly(d, [cv2.boxPoints(((247.6, 316.5), (110.6, 11.9), -16.75)).astype(np.int32)], 1.0)
    res = refine_box(d, OrientedBox(280.9, 315.1, 50.3, 10.0, -0.452, 0.8), LocalizationConfig())
    assert not res.refined and "region of interest" in res.reason, (res.reason, res.box)  # retry fit: x 258.5
