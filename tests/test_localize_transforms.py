"""Pixel -> camera -> body -> NED against hand-computed cases, state interpolation, eq. 11, observe()."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import Config, LocalizationConfig
from companion.domain import CameraIntrinsics, OrientedBox, VehicleState
from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.localize.distance import sleeve_distance
from companion.localize.transforms import (
    axis_yaw_ned,
    camera_to_ned,
    interpolate_vehicle_state,
    observe,
    pixel_to_camera,
)

K = CameraIntrinsics(640, 480, 400.0, 400.0, 320.0, 240.0)


def to_ned(p_cam: list[float], state: VehicleState) -> np.ndarray:
    return camera_to_ned(p_cam, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0), state)
LOC = LocalizationConfig()


def test_pixel_to_camera_scales_the_normalised_ray_by_the_depth() -> None:
    p = pixel_to_camera(K, 420.0, 140.0, 2.0)  # 100 px right, 100 px up
    assert p == pytest.approx([0.5, -0.5, 2.0])
    assert pixel_to_camera(K, 320.0, 240.0, 3.0) == pytest.approx([0.0, 0.0, 3.0])


def test_camera_looking_down_from_a_level_vehicle_facing_north() -> None:
    state = VehicleState(0, (10.0, 20.0, -5.0))
    # 2 m below the camera at the image centre: straight down
    assert to_ned([0.0, 0.0, 2.0], state) == pytest.approx([10.0, 20.0, -3.0])
    # image right (camera +x) is the right wing (east when facing north); image up (camera -y) is the nose
    assert to_ned([1.0, 0.0, 2.0], state) == pytest.approx([10.0, 21.0, -3.0])
    assert to_ned([0.0, -1.0, 2.0], state) == pytest.approx([11.0, 20.0, -3.0])


def test_yawed_vehicle_rotates_the_offsets_about_down() -> None:
    state = VehicleState(0, (0.0, 0.0, -5.0), q_ned_frd=quat_from_euler(0.0, 0.0, math.pi / 2))  # facing east
    # the nose (image up) now points east, the right wing south
    assert to_ned([0.0, -1.0, 2.0], state) == pytest.approx([0.0, 1.0, -3.0])
    assert to_ned([1.0, 0.0, 2.0], state) == pytest.approx([-1.0, 0.0, -3.0])


def test_pitched_vehicle_tilts_the_camera_and_the_mount_offset_rotates_with_it() -> None:
    # pitch up 30 deg (nose up): the belly, and a camera looking "down" in the body, turn forward
    th = math.radians(30.0)
    state = VehicleState(0, (0.0, 0.0, -10.0), q_ned_frd=quat_from_euler(0.0, th, 0.0))
    p = camera_to_ned([0.0, 0.0, 2.0], R_BODY_CAM_DOWN, (0, 0, 0), state)
    assert p == pytest.approx([2.0 * math.sin(th), 0.0, -10.0 + 2.0 * math.cos(th)])
    # a camera 0.1 m ahead of the body origin (body +x): the mount offset pitches up too
    p2 = camera_to_ned([0.0, 0.0, 0.0], R_BODY_CAM_DOWN, (0.1, 0.0, 0.0), state)
    assert p2 == pytest.approx([0.1 * math.cos(th), 0.0, -10.0 - 0.1 * math.sin(th)])


def test_axis_yaw_of_a_horizontal_sleeve_seen_by_a_tilted_camera() -> None:
    # sleeve 3 m below, yaw 30 deg, vehicle rolled 10 deg, yawed 70 deg: project its ends, recover the yaw
    q = quat_from_euler(math.radians(10), math.radians(-5), math.radians(70))
    R_ned_cam, o = camera_pose_ned((0.0, 0.0, -3.0), q, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
    yaw = math.radians(30.0)
    c = np.array([0.2, -0.1, 0.0])
    a = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    uv = []
    for p in (c - 0.3 * a, c + 0.3 * a, c):
        pc = R_ned_cam.T @ (p - o)
        uv.append((K.fx_px * pc[0] / pc[2] + K.cx_px, K.fy_px * pc[1] / pc[2] + K.cy_px, pc[2]))
    (u1, v1, _), (u2, v2, _), (uc, vc, zc) = uv
    box = OrientedBox.from_sides(uc, vc, math.hypot(u2 - u1, v2 - v1), 5.0, math.atan2(v2 - v1, u2 - u1))
    got, length = axis_yaw_ned(K, box, pixel_to_camera(K, uc, vc, zc), R_ned_cam, o)
    assert math.degrees(got) == pytest.approx(30.0, abs=0.3)
    assert length == pytest.approx(0.6, abs=0.01)


def test_yaw_is_reported_modulo_pi_in_the_half_open_range() -> None:
    R_ned_cam, o = camera_pose_ned((0.0, 0.0, -3.0), (1.0, 0.0, 0.0, 0.0), R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
    # image x (camera +x) is east: an image-horizontal sleeve has yaw 90 deg == -90 deg
    box = OrientedBox(320.0, 240.0, 100.0, 6.0, 0.0)
    yaw, _ = axis_yaw_ned(K, box, np.array([0.0, 0.0, 3.0]), R_ned_cam, o)
    assert yaw == pytest.approx(-math.pi / 2)
    box2 = OrientedBox(320.0, 240.0, 100.0, 6.0, -math.pi / 2 + 0.01)  # image-vertical, slightly turned
    yaw2, _ = axis_yaw_ned(K, box2, np.array([0.0, 0.0, 3.0]), R_ned_cam, o)
    assert -math.pi / 2 <= yaw2 < math.pi / 2
    assert abs(yaw2) == pytest.approx(0.01, abs=1e-3)


def test_interpolate_vehicle_state_is_linear_in_position_and_slerps_attitude() -> None:
    a = VehicleState(1_000_000_000, (0.0, 0.0, -5.0), (1.0, 0.0, 0.0), quat_from_euler(0.0, 0.0, 0.0))
    q20 = quat_from_euler(0.0, 0.0, math.radians(20))
    b = VehicleState(1_100_000_000, (1.0, 2.0, -6.0), (3.0, 0.0, 0.0), q20)
    m = interpolate_vehicle_state([a, b], 1_025_000_000)
    assert m is not None
    assert m.p_ned_m == pytest.approx((0.25, 0.5, -5.25))
    assert m.v_ned_mps == pytest.approx((1.5, 0.0, 0.0))
    assert math.degrees(m.yaw_rad) == pytest.approx(5.0)
    assert interpolate_vehicle_state([a, b], 1_100_000_000) is b
    assert interpolate_vehicle_state([a, b], 1_120_000_000) is b  # within 50 ms: nearest end
    assert interpolate_vehicle_state([a, b], 1_200_000_000) is None
    assert interpolate_vehicle_state([], 0) is None


def test_distance_adds_the_radius_to_the_surface_depth() -> None:
    depth = np.zeros((480, 640), np.float32)
    box = OrientedBox(320.0, 240.0, 200.0, 16.0, 0.0)  # 16 px wide at 2 m with f=400: diameter 8 cm
    depth[232:249, 220:421] = 2.0
    d = sleeve_distance(depth, box, K, LOC)
    assert d is not None
    assert d.surface_depth_m == pytest.approx(2.0)
    assert d.radius_m == pytest.approx(0.04, abs=1e-3)
    # central samples see the top of the cylinder (+R), lateral ones less (sqrt(R^2 - u^2))
    assert 2.035 < d.distance_m <= 2.04 + 1e-6
    assert d.n_samples >= 5 * LOC.min_depth_samples // 5


def test_distance_drops_outliers_and_returns_none_without_enough_samples() -> None:
    rng = np.random.default_rng(0)
    depth = np.full((480, 640), 3.0, np.float32) + rng.normal(0, 0.003, (480, 640)).astype(np.float32)
    depth[240, 318:323] = 9.0  # a few wild pixels on the axis
    box = OrientedBox(320.0, 240.0, 120.0, 8.0, 0.3)
    d = sleeve_distance(depth, box, K, LOC, correct_radius=False)
    assert d is not None and d.distance_m == pytest.approx(3.0, abs=0.005)
    assert d.spread_m < 0.01
    holes = np.zeros_like(depth)
    holes[240, 320] = 3.0
    assert sleeve_distance(holes, box, K, LOC) is None


def test_observe_on_a_rendered_frame_recovers_the_sleeve_in_ned() -> None:
    from companion.sim.render import ConductorGeom, Renderer, SceneSpec, SleeveGeom, d455_intrinsics

    p_sleeve = (3.0, -2.0, -11.0)
    yaw = math.radians(40.0)
    scene = SceneSpec((SleeveGeom(p_sleeve, yaw, 0.6, 0.06),), (ConductorGeom(p_sleeve, yaw, 0.03),))
    r = Renderer(scene, d455_intrinsics(), seed=1)
    q = quat_from_euler(math.radians(4), math.radians(-6), math.radians(100))
    cfg = Config()
    R_body_cam = np.asarray(cfg.camera.R_body_cam)
    p_vehicle = (3.3, -2.2, -13.5)
    R_ned_cam, o = camera_pose_ned(p_vehicle, q, R_body_cam, cfg.camera.t_body_cam_m)
    res = r.render(R_ned_cam, o, t_ns=5, seq=0)
    truth = res.truth[0].box
    assert truth is not None
    coarse = OrientedBox.from_sides(truth.cx_px + 3, truth.cy_px - 2, truth.length_px * 0.9,
                                    truth.width_px * 1.2, truth.angle_rad + math.radians(5), 0.9)
    obs = observe(res.frame, coarse, VehicleState(5, p_vehicle, q_ned_frd=q), cfg)
    assert obs is not None and obs.refined
    assert obs.p_ned_m == pytest.approx(p_sleeve, abs=0.02)
    assert abs(math.degrees((obs.yaw_rad - yaw + math.pi / 2) % math.pi - math.pi / 2)) < 1.0
    assert obs.length_m == pytest.approx(0.6, abs=0.03)
    assert obs.diameter_m == pytest.approx(0.06, abs=0.01)
    z_true = float((R_ned_cam.T @ (np.asarray(p_sleeve) - o))[2])
    assert obs.distance_m == pytest.approx(z_true, abs=0.02)
    assert obs.t_ns == 5 and obs.box_coarse == coarse


def _depth_scene(cx: float, cy: float, length_px: float = 180.0, width_px: float = 18.0,
                 w: int = 848, h: int = 480, z_m: float = 2.0) -> np.ndarray:
    """Ground at 8 m, a vertical (image y) sleeve and its conductor at ``z_m``."""
    d = np.full((h, w), 8.0, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    d[(np.abs(yy - cy) <= length_px / 2) & (np.abs(xx - cx) <= width_px / 2)] = z_m
    d[np.abs(xx - cx) <= 3] = z_m  # the conductor along the sleeve axis
    return d


def test_a_sleeve_cut_by_the_image_edge_gives_no_observation() -> None:
    """Its centre and length would be those of the visible part (0.16-0.27 m off at 2 m before this check)."""
    from companion.domain import RGBDFrame

    intr = CameraIntrinsics.from_hfov(848, 480, 87.0)
    state = VehicleState(0, (0.0, 0.0, -10.0))
    cfg = Config()

    def obs(depth: np.ndarray, box: OrientedBox):  # type: ignore[no-untyped-def]
        return observe(RGBDFrame(np.zeros((480, 848, 3), np.uint8), depth, intr, 0, 0), box, state, cfg)

    inside = obs(_depth_scene(424, 300), OrientedBox(424, 300, 180, 18, math.pi / 2, 0.9))
    assert inside is not None and inside.refined
    cut = _depth_scene(424, 520)  # the sleeve's centre 40 px below the image
    assert obs(cut, OrientedBox(424, 520, 180, 18, math.pi / 2, 0.9)) is None  # the detector's centre outside
    assert obs(cut, OrientedBox(424, 455, 90, 18, math.pi / 2, 0.9)) is None  # a box of the visible part
    coarse = OrientedBox(424, 420, 80, 18, math.pi / 2, 0.9)  # inside the image, refined to the edge
    assert not coarse.touches_border(848, 480)
    assert obs(cut, coarse) is None


def test_a_long_sleeve_fully_in_view_is_observed_even_when_the_detector_box_overshoots_the_image() -> None:
    """A sleeve filling 438 of 480 px at docking (about 1 m long at 1 m): refinement, not the detector's box,
    decides whether it is cut."""
    from companion.domain import RGBDFrame

    intr = CameraIntrinsics.from_hfov(848, 480, 87.0)
    depth = _depth_scene(424, 240, length_px=438.0)
    frame = RGBDFrame(np.zeros((480, 848, 3), np.uint8), depth, intr, 0, 0)
    box = OrientedBox(424, 240, 438 * 1.15, 18, math.pi / 2, 0.9)
    assert box.touches_border(848, 480)
    o = observe(frame, box, VehicleState(0, (0.0, 0.0, -10.0)), Config())
    assert o is not None and not o.box_fine.touches_border(848, 480)


@pytest.mark.parametrize("pitch_rad", [0.05, 0.1, -0.1])
def test_the_sleeve_centre_is_the_midpoint_of_its_ends_not_the_ray_through_the_box_centre(pitch_rad: float) -> None:
    """Vehicle 1 m above a 0.6 m horizontal sleeve, pitched along it (as when docked in a steady wind): the
    middle of the sleeve's image is not the image of its middle; the ray through the box centre at the axis
    depth lands L^2 tan(tilt) / 4Z along the axis (4.5 mm at 3 deg), the midpoint of the ends on the sleeve."""
    from companion.localize.transforms import axis_ned, normalized_ray

    state = VehicleState(0, (0.0, 0.0, -1.0), q_ned_frd=quat_from_euler(0.0, pitch_rad, 0.0))
    R, o = camera_pose_ned(state.p_ned_m, state.q_ned_frd, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
    px = []
    for p in ((-0.3, 0.0, 0.0), (0.3, 0.0, 0.0)):  # the axis ends; the sleeve's centre is the NED origin
        c = R.T @ (np.asarray(p) - o)
        px.append((K.fx_px * c[0] / c[2] + K.cx_px, K.fy_px * c[1] / c[2] + K.cy_px))
    (u0, v0), (u1, v1) = px
    box = OrientedBox.from_sides((u0 + u1) / 2, (v0 + v1) / 2, math.hypot(u1 - u0, v1 - v0), 10.0,
                                 math.atan2(v1 - v0, u1 - u0))
    d = R @ normalized_ray(K, box.cx_px, box.cy_px)
    z_axis = float((R.T @ (-o[2] / d[2] * d))[2])  # the exact axis depth on the centre ray
    p_cam = pixel_to_camera(K, box.cx_px, box.cy_px, z_axis)
    centre_ray = R @ p_cam + o
    shift = 0.6**2 * math.tan(abs(pitch_rad)) / 4.0
    assert abs(centre_ray[0]) == pytest.approx(shift, rel=0.1)  # the old estimate: off along the axis
    axis = axis_ned(K, box, p_cam, R, o)
    assert axis.mid_ned_m is not None
    assert axis.mid_ned_m == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert axis.length_m == pytest.approx(0.6, abs=1e-6)


def test_observe_on_a_pitched_vehicle_at_docking_height_has_no_bias_along_the_axis() -> None:
    from companion.sim.render import ConductorGeom, DepthModel, Renderer, SceneSpec, SleeveGeom

    clean = DepthModel(noise_k_per_m=0.0, thin_dropout=0, specular_dropout=0, edge_dropout=0, speckle_dropout=0)
    p_sleeve, syaw = (0.0, 0.0, -10.0), 1.2
    r = Renderer(SceneSpec((SleeveGeom(p_sleeve, syaw),), (ConductorGeom(p_sleeve, syaw),)), depth_model=clean)
    cfg = Config()
    q = quat_from_euler(0.0, 0.1, syaw)  # docked: body x along the sleeve, pitched 5.7 deg
    p_vehicle = (0.0, 0.0, -11.0)
    R, o = camera_pose_ned(p_vehicle, q, np.asarray(cfg.camera.R_body_cam), tuple(cfg.camera.t_body_cam_m))
    res = r.render(R, o)
    truth = res.truth[0].box
    assert truth is not None
    obs = observe(res.frame, truth, VehicleState(0, p_vehicle, q_ned_frd=q), cfg)
    assert obs is not None
    err = np.asarray(obs.p_ned_m[:2]) - np.asarray(p_sleeve[:2])
    along = float(err @ np.array([math.cos(syaw), math.sin(syaw)]))
    assert abs(along) < 0.002, err  # 9 mm with the centre ray


def test_a_sleeve_cut_by_the_edge_inside_the_no_depth_band_gives_no_observation() -> None:
    """Aligned depth has no data along the colour image's edges: a sleeve running off the image ended in
    the depth short of the edge, and its visible part was observed as a whole sleeve (2.6-5.4 cm off)."""
    from companion.domain import RGBDFrame

    intr = CameraIntrinsics.from_hfov(848, 480, 87.0)
    state = VehicleState(0, (0.0, 0.0, -10.0))
    # a vertical sleeve whose lower part runs off the image (centre 40 px below it)
    for band in (0, 8, 30):
        d = _depth_scene(424, 520)
        if band:
            d[480 - band:, :] = 0.0  # no depth in the last rows
        box = OrientedBox(424, 455, 90, 18, math.pi / 2, 0.9)  # the detector's box of the visible part
        assert box.touches_border(848, 480)
        assert observe(RGBDFrame(np.zeros((480, 848, 3), np.uint8), d, intr, 0, 0), box, state, Config()) is None
    # the same band under a sleeve that ends well inside the image: observed (the conductor's depth beyond it)
    d = _depth_scene(424, 240, length_px=438.0)
    d[480 - 8:, :] = 0.0
    d[:8, :] = 0.0
    box = OrientedBox(424, 240, 438 * 1.15, 18, math.pi / 2, 0.9)
    o = observe(RGBDFrame(np.zeros((480, 848, 3), np.uint8), d, intr, 0, 0), box, state, Config())
    assert o is not None and o.refined


def _render_sleeve(e_m: float, yaw_rad: float, height_m: float, ground_z_ned_m: float, band: bool = True,
                   depth_model: object = None) -> tuple[object, OrientedBox, VehicleState]:
    """A sleeve ``e_m`` east of a camera ``height_m`` above it, looking down (the synthetic D455: its image
    u runs east, v south); ``band`` False renders depth everywhere."""
    from dataclasses import replace

    from companion.sim.render import ConductorGeom, DepthModel, Renderer, SceneSpec, SleeveGeom

    dm = depth_model if isinstance(depth_model, DepthModel) else DepthModel()
    if not band:
        dm = replace(dm, depth_hfov_deg=None, depth_vfov_deg=None)
    p_sleeve = (0.0, e_m, -10.0)
    r = Renderer(SceneSpec((SleeveGeom(p_sleeve, yaw_rad),), (ConductorGeom(p_sleeve, yaw_rad),),
                           ground_z_ned_m=ground_z_ned_m), depth_model=dm, seed=3)
    cfg = Config()
    q = quat_from_euler(0.0, 0.0, 0.0)
    p_vehicle = (0.0, 0.0, -10.0 - height_m)
    R, o = camera_pose_ned(p_vehicle, q, np.asarray(cfg.camera.R_body_cam), tuple(cfg.camera.t_body_cam_m))
    res = r.render(R, o)
    box = res.truth[0].box
    assert box is not None
    return res.frame, box, VehicleState(0, p_vehicle, q_ned_frd=q)


EAST, FAR, NEAR = math.pi / 2, 5.0, -8.0  # a sleeve along east; ground beyond the depth range / 2 m below


@pytest.mark.parametrize(("e_m", "yaw_rad", "height_m", "ground_z_ned_m"), [
    (-1.6, EAST, 2.0, FAR),  # its left end in the left band; only the conductor has depth
    (-3.6, EAST, 4.0, FAR),
    (1.05, EAST, 1.5, NEAR),  # its right end in the right band, which is 9 px wider at the sleeve than at the ground
    (-1.15, EAST + math.pi / 4, 1.5, NEAR),  # oblique: a corner, not the axis end, in the left band
    (-1.4, 0.0, 1.5, NEAR),  # along the left band and overlapping it (pushed sideways, not shortened)
])
def test_a_whole_sleeve_reaching_into_a_no_depth_band_gives_no_observation(
        e_m: float, yaw_rad: float, height_m: float, ground_z_ned_m: float) -> None:
    """The sleeve is whole in the colour image (its box clear of the edge), but part of it lies where the
    depth camera sees nothing: its depth fit ended at the band and was observed as the sleeve (0.39-0.57 m
    of 0.6, up to 6 cm off when only boxes at the image edge were checked; oblique and side-on ones, and the
    right band, were still missed by a check of the axis ends on the left band alone)."""
    frame, box, state = _render_sleeve(e_m, yaw_rad, height_m, ground_z_ned_m)
    assert not box.touches_border(848, 480)
    assert observe(frame, box, state, Config()) is None
    # the same frame with depth everywhere is observed whole
    frame, box, state = _render_sleeve(e_m, yaw_rad, height_m, ground_z_ned_m, band=False)
    o = observe(frame, box, state, Config())
    assert o is not None and o.length_m == pytest.approx(0.6, abs=0.035)


@pytest.mark.parametrize(("e_m", "yaw_rad"), [(-1.5, EAST), (1.0, EAST), (-1.0, EAST + math.pi / 4), (-1.2, 0.0)])
def test_a_sleeve_clear_of_the_no_depth_bands_is_observed_whole(e_m: float, yaw_rad: float) -> None:
    frame, box, state = _render_sleeve(e_m, yaw_rad, 2.0 if e_m == -1.5 else 1.5, FAR if e_m == -1.5 else NEAR)
    o = observe(frame, box, state, Config())
    assert o is not None and o.length_m == pytest.approx(0.6, abs=0.035)
    assert abs(o.p_ned_m[1] - e_m) < 0.03


@pytest.mark.parametrize("yaw_rad", [0.0, 0.7, EAST])
def test_a_sleeve_that_is_the_only_depth_in_the_frame_is_observed(yaw_rad: float) -> None:
    """Ground beyond the depth range and a conductor too thin for depth: the rows and columns without depth are
    the sleeve's outline, not the camera's bands (every such sleeve was refused before the field-of-view cap)."""
    from dataclasses import replace

    from companion.sim.render import DepthModel

    only_sleeve = replace(DepthModel(), thin_dropout=1.0, thin_px=4.0)
    frame, box, state = _render_sleeve(0.0, yaw_rad, 5.0, FAR, depth_model=only_sleeve)
    o = observe(frame, box, state, Config())
    assert o is not None and o.length_m == pytest.approx(0.6, abs=0.035)


def test_depth_edges_are_moved_to_the_sleeve_depth_and_capped_by_the_field_of_view() -> None:
    from dataclasses import replace

    from companion.localize.transforms import depth_edges_px

    loc = LocalizationConfig()
    K = CameraIntrinsics.from_hfov(848, 480, 90.0)
    fx, B, t = K.fx_px, loc.stereo_baseline_m, loc.depth_to_color_x_m
    d = np.full((480, 848), 4.0, np.float32)  # ground 4 m away
    d[:, :30] = 0.0
    d[:, 848 - 25:] = 0.0
    d[:5, :] = 0.0
    d[480 - 5:, :] = 0.0
    u_l, v_t, u_r, v_b = depth_edges_px(d, K, loc, 4.0) or (0, 0, 0, 0)
    assert (u_l, v_t, u_r, v_b) == pytest.approx((29.5, 4.5, 822.5, 474.5))  # at the ground: as measured
    u_l, v_t, u_r, v_b = depth_edges_px(d, K, loc, 1.5) or (0, 0, 0, 0)
    assert u_l == pytest.approx(29.5 + fx * (B - t) * (1 / 1.5 - 1 / 4.0))  # nearer: the stereo band is wider
    assert u_r == pytest.approx(822.5 - fx * t * (1 / 1.5 - 1 / 4.0))
    assert (v_t, v_b) == pytest.approx((4.5, 474.5))
    # without a baseline or colour offset the bands are as measured at any depth
    flat = replace(loc, stereo_baseline_m=0.0, depth_to_color_x_m=0.0)
    assert depth_edges_px(d, K, flat, 1.5) == pytest.approx((29.5, 4.5, 822.5, 474.5))
    # a "band" of 400 columns is no camera's: capped where the narrowest depth field of view puts it
    d[:, :400] = 0.0
    u_l = (depth_edges_px(d, K, loc, 4.0) or (0, 0, 0, 0))[0]
    assert u_l == pytest.approx(K.cx_px - fx * math.tan(math.radians(loc.depth_min_fov_deg[0] / 2))
                                + fx * (B - t) / 4.0)
    assert depth_edges_px(np.zeros((480, 848), np.float32), K, loc, 2.0) is None


def test_in_no_depth_band_counts_every_corner_of_the_box() -> None:
    from companion.localize.transforms import in_no_depth_band

    loc = LocalizationConfig()
    K = CameraIntrinsics.from_hfov(848, 480, 90.0)
    d = np.full((480, 848), 4.0, np.float32)
    d[:, :30] = 0.0  # the left band: its edge at u = 29.5
    assert not in_no_depth_band(d, OrientedBox(200, 240, 100, 10, 0.0), K, loc, 4.0)
    assert in_no_depth_band(d, OrientedBox(80, 240, 100, 10, 0.0), K, loc, 4.0)  # an end at u 30
    assert in_no_depth_band(d, OrientedBox(36, 240, 100, 16, math.pi / 2), K, loc, 4.0)  # along it, 1.5 px off
    assert not in_no_depth_band(d, OrientedBox(45, 240, 100, 16, math.pi / 2), K, loc, 4.0)
    assert in_no_depth_band(d, OrientedBox(62, 240, 100, 16, math.radians(60)), K, loc, 4.0)  # a corner, not the end
    assert in_no_depth_band(np.zeros((480, 848), np.float32), OrientedBox(424, 240, 100, 10, 0.0), K, loc, 4.0)


def test_a_whole_sleeve_over_ground_without_depth_is_still_observed() -> None:
    """Ground beyond max_depth_m (high lines) or without a return: an earlier form of the band check took it
    for missing depth and rejected every sleeve whose detector box reached the edge."""
    from companion.domain import RGBDFrame

    intr = CameraIntrinsics.from_hfov(848, 480, 87.0)
    for ground in (12.0, 0.0):
        d = _depth_scene(424, 240, length_px=438.0)
        d[d == 8.0] = ground
        box = OrientedBox(424, 240, 438 * 1.15, 18, math.pi / 2, 0.9)
        o = observe(RGBDFrame(np.zeros((480, 848, 3), np.uint8), d, intr, 0, 0), box,
                    VehicleState(0, (0.0, 0.0, -10.0)), Config())
        assert o is not None and o.refined, ground


def test_a_box_the_depth_does_not_refine_gives_no_observation() -> None:
    """A false positive on a flat surface: refinement rejects it (no sleeve in the depth), and the detector's
    box alone used to be observed (3x sigma), so 8 of them made the tracker confident of a sleeve that is
    not there."""
    from companion.domain import RGBDFrame

    K = CameraIntrinsics(640, 480, 400.0, 400.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    depth = (1.5 + rng.normal(0, 0.002, (480, 640))).astype(np.float32)
    box = OrientedBox(320, 240, 200, 24, 0.3, 0.6)
    from companion.localize.refine import refine_box

    assert not refine_box(depth, box, Config().localization).refined
    frame = RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, K, 0, 0)
    assert observe(frame, box, VehicleState(0, (0.0, 0.0, -10.0)), Config()) is None
