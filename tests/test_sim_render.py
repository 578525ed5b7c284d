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


@pytest.mark.parametrize("psf_sigma_px", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 89.0, 135.0])
@pytest.mark.parametrize("tilt_rad", [0.0, 0.4, -0.4])
def test_tiled_conductor_casting_equals_casting_every_pixel(yaw_deg, tilt_rad, psf_sigma_px):
    scene = _scene(math.radians(yaw_deg))
    r = Renderer(scene, seed=0)
    cyl = next(c for c in r._cyls if not c.is_sleeve)
    R, pc = camera_pose_ned((SLEEVE_P[0] + 0.5, SLEEVE_P[1] - 0.7, SLEEVE_P[2] - 2.5),
                            quat_from_euler(0.1, tilt_rad, 0.3), R_BODY_CAM_DOWN, (0, 0, 0))
    W, H = r.K.width_px, r.K.height_px
    full_hits = r._cylinder_hits(cyl, R, pc, 0, 0, W, H, psf_sigma_px)
    tiled_hits = r._long_cylinder_hits(cyl, R, pc, 0, 0, W, H, psf_sigma_px)
    full, tiled = full_hits.depth, tiled_hits.depth
    assert np.isfinite(full).sum() > 0
    assert np.array_equal(np.isfinite(full), np.isfinite(tiled))
    assert np.allclose(full[np.isfinite(full)], tiled[np.isfinite(tiled)])
    # the tiles cover every pixel the anti-aliased edge reaches, too
    assert np.array_equal(full_hits.coverage > 0, tiled_hits.coverage > 0)
    assert np.allclose(full_hits.coverage, tiled_hits.coverage)


# ------------------------------------------------------------------------------------------ anti-aliasing

def _thin_conductor_view(psf_sigma_px: float, height_m: float = 20.0, diameter_m: float = 0.02):
    """A lone conductor far below a camera looking straight down, slightly oblique to the pixel rows (the
    case a pixel-centre cast breaks into dashes)."""
    yaw = math.radians(3.0)
    scene = SceneSpec((), (ConductorGeom(SLEEVE_P, yaw, diameter_m),))
    r = Renderer(scene, seed=2, effects=ImageEffects(color_noise_sigma=0.0, psf_sigma_px=psf_sigma_px))
    p_veh = (SLEEVE_P[0], SLEEVE_P[1], SLEEVE_P[2] - height_m)
    R, pc = camera_pose_ned(p_veh, quat_from_euler(0.0, 0.0, math.pi / 2), R_BODY_CAM_DOWN, (0, 0, 0))
    return r, R, pc


def test_the_coverage_of_a_sub_pixel_conductor_integrates_to_its_projected_width():
    """Across the line, the coverage of each column sums to the projected diameter (the PSF keeps the
    'ink'), and it does so in every column: the line is continuous."""
    r, R, pc = _thin_conductor_view(0.5)
    W, H = r.K.width_px, r.K.height_px
    cyl = r._cyls[0]
    hits = r._long_cylinder_hits(cyl, R, pc, 0, 0, W, H, 0.5)
    z = float(R.T @ (cyl.c - pc) @ np.array([0.0, 0.0, 1.0]))
    width_px = 2 * cyl.r * r.K.fx_px / z
    assert 0.2 < width_px < 0.6  # thinner than a pixel
    cols = hits.coverage[:, 100:W - 100].sum(axis=0)
    # the line crosses the rows at 3 deg: a column's profile is 1/cos(3 deg) longer than the normal one; a
    # Gaussian of sigma 0.5 px sampled at pixel centres sums to 1 within a few percent, wherever it is centred
    assert np.allclose(cols, width_px / math.cos(math.radians(3.0)), rtol=0.02)


def test_a_sub_pixel_conductor_renders_continuous_with_the_psf_and_broken_without_it():
    def ink_per_column(psf: float) -> np.ndarray:
        r, R, pc = _thin_conductor_view(psf)
        img = r.render(R, pc).frame.color_bgr.astype(np.float32)
        bare = Renderer(SceneSpec((), (), seed=r.scene.seed), seed=2,
                        effects=ImageEffects(color_noise_sigma=0.0)).render(R, pc).frame.color_bgr
        return np.abs(img - bare.astype(np.float32)).sum(axis=(0, 2))[100:-100]

    smooth = ink_per_column(0.5)
    hard = ink_per_column(0.0)
    assert smooth.min() >= 3  # continuous: the line darkens every column (the ground behind it varies)
    assert (hard == 0).mean() > 0.2  # the pixel-centre cast misses the line in many columns


def test_the_psf_changes_colour_only_at_edges_and_never_depth_or_truth():
    scene = SceneSpec((SleeveGeom(SLEEVE_P, 0.5, 0.6, 0.06),), (ConductorGeom(SLEEVE_P, 0.5, 0.03),),
                      fog_visibility_m=30.0)
    p_veh = (SLEEVE_P[0] + 0.2, SLEEVE_P[1], SLEEVE_P[2] - 1.5)
    R, pc = camera_pose_ned(p_veh, quat_from_euler(0.05, 0.1, 0.3), R_BODY_CAM_DOWN, (0, 0, 0))
    out = {psf: Renderer(scene, seed=4, effects=ImageEffects(color_noise_sigma=0.0, psf_sigma_px=psf)).render(R, pc)
           for psf in (0.0, 0.5)}
    a, b = out[0.0], out[0.5]
    assert a.truth == b.truth
    assert np.array_equal(a.true_depth_m, b.true_depth_m)
    assert np.array_equal(a.frame.depth_m, b.frame.depth_m)
    ca = a.frame.color_bgr.astype(int)
    cb = b.frame.color_bgr.astype(int)
    diff = np.abs(ca - cb).max(axis=2)
    assert diff.max() > 20  # the edges do change
    # away from every depth edge (silhouettes, and the sleeve's ends on its conductor) the colour is the same
    z = a.true_depth_m
    step = np.zeros(z.shape, bool)
    step[:, 1:] |= np.abs(np.diff(z, axis=1)) > 0.004
    step[1:, :] |= np.abs(np.diff(z, axis=0)) > 0.004
    far = ~cv2.dilate(step.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    on_cylinders = far & (z < 5.0)  # the sleeve and conductor (the ground is 11 m away)
    assert on_cylinders.sum() > 500 and (far & (z > 5.0)).sum() > 100_000
    # (within rounding; a highlight's shininess of 60 turns a float32 rounding of the normal into a few levels)
    assert diff[far].max() <= 5 and (diff[far] > 1).mean() < 1e-4


@pytest.mark.parametrize("pose", [
    ((0.9, 0.6, 6.0), (0.0, 0.0, 0.3)),  # far, off-centre
    ((0.5, -0.4, 1.5), (0.15, 0.35, 0.8)),  # near and oblique: the ray meets the axis at a slant
])
def test_as_the_psf_shrinks_the_half_covered_pixels_are_the_pixel_centre_hits(pose):
    """The blurred silhouette is centred on the hard one, ends included (an end tested at the axis' closest
    approach instead of the front surface would sit a few pixels off on oblique rays)."""
    (dx, dy, up), (roll, pitch, yaw) = pose
    r = Renderer(_scene(0.4), seed=1)
    cyl = next(c for c in r._cyls if c.is_sleeve)
    R, pc = camera_pose_ned((SLEEVE_P[0] + dx, SLEEVE_P[1] + dy, SLEEVE_P[2] - up),
                            quat_from_euler(roll, pitch, yaw), R_BODY_CAM_DOWN, (0, 0, 0))
    hits = r._cylinder_hits(cyl, R, pc, 0, 0, r.K.width_px, r.K.height_px, 0.02)
    hit = np.isfinite(hits.depth)
    assert hit.sum() > 150
    assert ((hits.coverage > 0.5) != hit).sum() <= 0.02 * hit.sum()


@pytest.mark.parametrize("u_px", [424.0, 40.0])
def test_the_psf_has_its_width_in_pixels_across_the_image(u_px):
    """The profile across a sub-pixel conductor is the PSF (variance sigma^2 + width^2 / 12), at the centre
    and near the left edge where a metre spans fewer pixels."""
    K = d455_intrinsics()
    height = 20.0
    # a north-south conductor, nose north (image right = east): a vertical line at column u_px
    x_off = (u_px - K.cx_px) / K.fx_px * height
    scene = SceneSpec((), (ConductorGeom((0.0, 0.0, 0.0), 0.0, 0.02),))
    r = Renderer(scene, seed=1)
    R, pc = camera_pose_ned((0.0, -x_off, -height), quat_from_euler(0, 0, 0), R_BODY_CAM_DOWN, (0, 0, 0))
    hits = r._long_cylinder_hits(r._cyls[0], R, pc, 0, 0, K.width_px, K.height_px, 0.5)
    rows = hits.coverage[200:280]
    u = np.arange(K.width_px, dtype=np.float64)
    mass = rows.sum(axis=1)
    mean = (rows * u).sum(axis=1) / mass
    var = (rows * (u[None, :] - mean[:, None]) ** 2).sum(axis=1) / mass
    z = height  # depth of the conductor along the optical axis
    width_px = 0.02 * K.fx_px / z
    assert np.allclose(mean, u_px, atol=1.0)
    assert np.allclose(np.sqrt(var), math.sqrt(0.25 + width_px**2 / 12), rtol=0.08)
