"""The synthetic D455: ground truth against an independent pinhole projection, depth noise, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from companion.domain import OrientedBox, normalize_angle_half_pi
from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.sim.render import (
    ConductorGeom,
    DepthModel,
    ImageEffects,
    Renderer,
    SceneSpec,
    SleeveGeom,
    d455_intrinsics,
    random_scene,
)

SLEEVE_P = (2.0, -1.0, -10.0)


def _scene(yaw_rad: float, conductor: bool = True) -> SceneSpec:
    cond = (ConductorGeom(SLEEVE_P, yaw_rad, 0.03),) if conductor else ()
    return SceneSpec((SleeveGeom(SLEEVE_P, yaw_rad, 0.6, 0.06),), cond)


def _project(K, R_ned_cam, p_cam, p_ned):
    pc = R_ned_cam.T @ (np.asarray(p_ned) - p_cam)
    return np.array([K.fx_px * pc[0] / pc[2] + K.cx_px, K.fy_px * pc[1] / pc[2] + K.cy_px]), pc[2]


@pytest.mark.parametrize("height_m", [1.0, 2.0, 4.0])
@pytest.mark.parametrize("sleeve_yaw_deg", [0.0, 37.0, 90.0, -120.0])
@pytest.mark.parametrize("offset_m", [(0.0, 0.0), (0.3, -0.2)])
def test_ground_truth_box_matches_pinhole_projection_of_sleeve_end_points(height_m, sleeve_yaw_deg, offset_m):
    yaw = math.radians(sleeve_yaw_deg)
    r = Renderer(_scene(yaw), seed=3, effects=ImageEffects(color_noise_sigma=0.0))
    p_veh = (SLEEVE_P[0] + offset_m[0], SLEEVE_P[1] + offset_m[1], SLEEVE_P[2] - height_m)
    R, pc = camera_pose_ned(p_veh, quat_from_euler(0.0, 0.0, 0.4), R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
    truth = r.render(R, pc).truth[0]
    assert truth.box is not None
    assert truth.visible_fraction == pytest.approx(1.0, abs=0.05)
    # Independent projection: a cylinder is convex, so its silhouette is the convex hull of the pinhole
    # projections of its surface points (rims of the two end caps suffice).
    K = r.K
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    n1 = np.array([-axis[1], axis[0], 0.0])
    n2 = np.array([0.0, 0.0, 1.0])
    phi = np.linspace(0, 2 * math.pi, 720, endpoint=False)
    rims = [np.asarray(SLEEVE_P) + s * 0.3 * axis + 0.03 * (np.cos(p) * n1 + np.sin(p) * n2)
            for s in (-1, 1) for p in phi]
    uv = np.array([_project(K, R, pc, q)[0] for q in rims], dtype=np.float32)
    expected = OrientedBox.from_min_area_rect(cv2.minAreaRect(uv))
    b = truth.box
    assert abs(b.cx_px - expected.cx_px) < 1.0 and abs(b.cy_px - expected.cy_px) < 1.0
    assert abs(b.length_px - expected.length_px) < 1.0
    assert abs(b.width_px - expected.width_px) < 1.0
    # the long side follows the projected axis (end points of the axis through the centre)
    e1, _ = _project(K, R, pc, np.asarray(SLEEVE_P) - 0.3 * axis)
    e2, _ = _project(K, R, pc, np.asarray(SLEEVE_P) + 0.3 * axis)
    ang = normalize_angle_half_pi(math.atan2(e2[1] - e1[1], e2[0] - e1[0]))
    assert abs(normalize_angle_half_pi(b.angle_rad - ang)) < math.radians(1.0)


def test_sleeve_partly_outside_the_image_reports_visible_fraction():
    r = Renderer(_scene(0.0, conductor=False), seed=1)
    # put the sleeve centre at the image's left edge: about half of it is visible
    K = r.K
    height = 2.0
    half_width_m = (K.cx_px + 0.5) / K.fx_px * height
    # nose east: image right = body y = south, so the image left edge lies north of the camera
    p_veh = (SLEEVE_P[0] - half_width_m, SLEEVE_P[1], SLEEVE_P[2] - height)
    R, pc = camera_pose_ned(p_veh, quat_from_euler(0, 0, math.pi / 2), R_BODY_CAM_DOWN, (0, 0, 0))
    truth = r.render(R, pc).truth[0]
    assert 0.3 < truth.visible_fraction < 0.7


def test_sleeve_behind_the_camera_is_not_visible():
    r = Renderer(_scene(0.0), seed=1)
    p_veh = (SLEEVE_P[0], SLEEVE_P[1], SLEEVE_P[2] + 2.0)  # below the sleeve, looking down
    R, pc = camera_pose_ned(p_veh, quat_from_euler(0, 0, 0), R_BODY_CAM_DOWN, (0, 0, 0))
    truth = r.render(R, pc).truth[0]
    assert truth.box is None and truth.visible_fraction == 0.0


def _flat_ground_depth(height_m: float, model: DepthModel, seq: int = 0) -> tuple[np.ndarray, np.ndarray]:
    r = Renderer(SceneSpec((), ()), seed=5, depth_model=model)
    R, pc = camera_pose_ned((0.0, 0.0, -height_m), quat_from_euler(0, 0, 0), R_BODY_CAM_DOWN, (0, 0, 0))
    res = r.render(R, pc, seq=seq)
    return res.frame.depth_m, res.true_depth_m


def test_depth_noise_is_about_two_percent_rms_at_four_metres():
    model = DepthModel(speckle_dropout=0.0, edge_dropout=0.0)
    errs = []
    for seq in range(4):
        d, z = _flat_ground_depth(4.0, model, seq)
        valid = d > 0
        errs.append((d - z)[valid])
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms / 4.0 == pytest.approx(0.02, rel=0.15)


def test_depth_noise_grows_with_the_square_of_distance():
    model = DepthModel(speckle_dropout=0.0, edge_dropout=0.0)
    d1, z1 = _flat_ground_depth(1.5, model)
    d3, z3 = _flat_ground_depth(3.0, model)
    s1 = float(np.std((d1 - z1)[d1 > 0]))
    s3 = float(np.std((d3 - z3)[d3 > 0]))
    assert s3 / s1 == pytest.approx(4.0, rel=0.2)


def test_depth_has_no_data_below_min_and_beyond_max_range():
    model = DepthModel(depth_hfov_deg=None, depth_vfov_deg=None)  # the edge bands: the test below
    d_near, _ = _flat_ground_depth(0.4, model)
    assert not (d_near > 0).any()
    d_far, _ = _flat_ground_depth(model.max_depth_m + 2.0, model)
    assert not (d_far > 0).any()
    d_ok, _ = _flat_ground_depth(2.0, model)
    assert (d_ok > 0).mean() > 0.9


def test_depth_has_the_d455_no_data_bands_and_the_colour_is_the_same_without_them():
    """The D455's depth sees 87 x 58 deg against the colour stream's 90 deg across, and its left imager is the
    stereo reference, 59 mm left of the colour camera: aligned depth has no data in bands along the edges, the
    left one fx * (B - t) / Z wider, the right one fx * t / Z."""
    clean = DepthModel(noise_k_per_m=0.0, thin_dropout=0, specular_dropout=0, edge_dropout=0, speckle_dropout=0)
    r_band = Renderer(SceneSpec((), ()), seed=5, depth_model=clean)
    r_none = Renderer(SceneSpec((), ()), seed=5, depth_model=replace(clean, depth_hfov_deg=None,
                                                                      depth_vfov_deg=None))
    K = r_band.K
    for height_m in (1.5, 4.0):
        R, pc = camera_pose_ned((0.0, 0.0, -height_m), quat_from_euler(0, 0, 0), R_BODY_CAM_DOWN, (0, 0, 0))
        a, b = r_band.render(R, pc, seq=3), r_none.render(R, pc, seq=3)
        assert np.array_equal(a.frame.color_bgr, b.frame.color_bgr)  # no random draw moved
        assert (b.frame.depth_m > 0).all()
        valid = a.frame.depth_m > 0
        cols = np.flatnonzero(valid.any(axis=0))
        rows = np.flatnonzero(valid.any(axis=1))
        th, tv = math.tan(math.radians(87.0 / 2)), math.tan(math.radians(58.0 / 2))
        B, t = clean.stereo_baseline_m, clean.color_offset_m
        left = K.cx_px - K.fx_px * th + K.fx_px * (B - t) / height_m
        right = K.cx_px + K.fx_px * th - K.fx_px * t / height_m
        assert cols[0] == pytest.approx(left, abs=1.0)
        assert cols[-1] == pytest.approx(right, abs=1.0)
        assert rows[0] == pytest.approx(K.cy_px - K.fy_px * tv, abs=1.0)
        assert rows[-1] == pytest.approx(K.cy_px + K.fy_px * tv, abs=1.0)
        assert valid[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].all()


def test_thin_conductor_far_away_drops_out_more_than_the_sleeve():
    r = Renderer(_scene(0.0), seed=2)
    R, pc = camera_pose_ned((SLEEVE_P[0], SLEEVE_P[1], SLEEVE_P[2] - 6.0), quat_from_euler(0, 0, 0),
                            R_BODY_CAM_DOWN, (0, 0, 0))
    res = r.render(R, pc)
    z = res.true_depth_m
    d = res.frame.depth_m
    near = (z > 0) & (z < 8.0)
    valid_frac = (d[near] > 0).mean()
    assert valid_frac < 0.8  # conductor (~2 px) loses much of its depth


def test_rendering_is_deterministic_for_a_seed_and_differs_between_frames():
    scene = random_scene(np.random.default_rng(7))
    R, pc = camera_pose_ned((scene.sleeves[0].p_ned_m[0], scene.sleeves[0].p_ned_m[1],
                             scene.sleeves[0].p_ned_m[2] - 3.0), quat_from_euler(0.1, -0.05, 1.0),
                            R_BODY_CAM_DOWN, (0, 0, 0))
    a = Renderer(scene, seed=11).render(R, pc, seq=4)
    b = Renderer(scene, seed=11).render(R, pc, seq=4)
    c = Renderer(scene, seed=11).render(R, pc, seq=5)
    assert np.array_equal(a.frame.color_bgr, b.frame.color_bgr)
    assert np.array_equal(a.frame.depth_m, b.frame.depth_m)
    assert not np.array_equal(a.frame.depth_m, c.frame.depth_m)
    assert a.truth == b.truth


def test_frame_has_d455_like_geometry():
    K = d455_intrinsics()
    assert (K.width_px, K.height_px) == (848, 480)
    assert math.degrees(K.hfov_rad) == pytest.approx(90.0, abs=0.5)
    r = Renderer(_scene(0.0), seed=0)
    R, pc = camera_pose_ned((0, 0, -12.0), quat_from_euler(0, 0, 0), R_BODY_CAM_DOWN, (0, 0, 0))
    f = r.render(R, pc, t_ns=123, seq=9).frame
    assert f.color_bgr.shape == (480, 848, 3) and f.depth_m.dtype == np.float32
    assert (f.t_ns, f.seq) == (123, 9)
    assert not f.depth_m.flags.writeable


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 89.0, 135.0])
@pytest.mark.parametrize("tilt_rad", [0.0, 0.4, -0.4])
def test_tiled_conductor_casting_equals_casting_every_pixel(yaw_deg, tilt_rad):
    scene = _scene(math.radians(yaw_deg))
    r = Renderer(scene, seed=0)
    cyl = next(c for c in r._cyls if not c.is_sleeve)
    R, pc = camera_pose_ned((SLEEVE_P[0] + 0.5, SLEEVE_P[1] - 0.7, SLEEVE_P[2] - 2.5),
                            quat_from_euler(0.1, tilt_rad, 0.3), R_BODY_CAM_DOWN, (0, 0, 0))
    W, H = r.K.width_px, r.K.height_px
    full, _ = r._cylinder_hits(cyl, R, pc, 0, 0, W, H)
    tiled, _ = r._long_cylinder_hits(cyl, R, pc, 0, 0, W, H)
    assert np.isfinite(full).sum() > 0
    assert np.array_equal(np.isfinite(full), np.isfinite(tiled))
    assert np.allclose(full[np.isfinite(full)], tiled[np.isfinite(tiled)])
