"""Configuration: one YAML file loaded into frozen, typed dataclasses.

Defaults ship inside the package (``companion/data/default_config.yaml`` mirrors the dataclass defaults and
is checked against them by a test). Unknown keys, wrong types and out-of-range values raise ``ConfigError``
with one line naming the file, the key path and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from companion.errors import ConfigError

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "CameraConfig",
    "Config",
    "DetectorConfig",
    "GuidanceConfig",
    "LocalizationConfig",
    "MavlinkConfig",
    "RecordConfig",
    "config_to_dict",
    "load_config",
    "parse_config",
]

DEFAULT_CONFIG_PATH = Path("/etc/companion/config.yaml")
T = TypeVar("T")


def _f(default: Any, lo: float | None = None, hi: float | None = None, choices: tuple[str, ...] | None = None,
       length: int | None = None, doc: str = "") -> Any:
    meta = {"min": lo, "max": hi, "choices": choices, "length": length, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class CameraConfig:
    source: str = _f("realsense", choices=("realsense", "bag", "mcap", "synthetic"),
                     doc="frame source: live D455, RealSense recording, MCAP recording or the synthetic D455 "
                     "(a bench only: it renders a sleeve; name it explicitly)")
    path: str | None = _f(None, doc="recording path for source bag / mcap")
    serial: str | None = _f(None, doc="RealSense serial number (None: first device)")
    scenario: str = _f("paper-table5", doc="scenario name or file for the synthetic camera")
    width_px: int = _f(848, 16, 4096)
    height_px: int = _f(480, 16, 4096)
    fps: int = _f(30, 1, 120)
    intrinsics: tuple[float, ...] | None = _f(None, length=4, doc="override [fx, fy, cx, cy] in pixels")
    R_body_cam: tuple[tuple[float, ...], ...] = _f(
        ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), length=3,
        doc="rotation camera (optical) -> body (FRD); default looks down, image top toward the nose")
    t_body_cam_m: tuple[float, ...] = _f((0.0, 0.0, 0.0), length=3, doc="camera origin in the body frame, m")
    frame_timeout_s: float = _f(1.0, 0.05, 30.0)
    color_topic: str = _f("/camera/camera/color/image_raw")
    depth_topic: str = _f("/camera/camera/aligned_depth_to_color/image_raw")
    info_topic: str = _f("/camera/camera/color/camera_info")
    max_depth_m: float = _f(10.0, 0.5, 100.0)


@dataclass(frozen=True)
class DetectorConfig:
    model: str | None = _f(None, doc="ONNX model path (None: the model shipped in the package)")
    score_threshold: float = _f(0.35, 0.0, 1.0)
    nms_iou: float = _f(0.5, 0.0, 1.0)
    num_classes: int = _f(1, 1, 1000)
    class_id: int = _f(0, 0, 999, doc="the class that is the splicing sleeve")
    threads: int = _f(1, 1, 64, doc="onnxruntime intra-op threads (1 leaves a core to the camera and the loop)")
    spin_wait: bool = _f(False, doc="let onnxruntime's pool threads spin between operators (threads > 1 only): "
                         "the network runs ~20 % faster, but spinning threads hold cores the camera and the loop need")
    max_detections: int = _f(20, 1, 1000)


@dataclass(frozen=True)
class LocalizationConfig:
    roi_margin_px: float = _f(6.0, 0.0, 200.0, doc="delta of paper eq. 8, pixels")
    roi_margin_frac: float = _f(0.15, 0.0, 2.0, doc="extra margin as a fraction of the box length (long side)")
    kmeans_k: int = _f(3, 1, 8)
    kmeans_iters: int = _f(12, 1, 100, doc="iterations of the Lloyd variant (the default 1-D k-means is exact)")
    min_cluster_px: int = _f(20, 1, 100000)
    min_depth_samples: int = _f(5, 1, 10000)
    max_depth_m: float = _f(10.0, 0.5, 100.0)
    min_depth_m: float = _f(0.3, 0.0, 10.0)
    tracker_gate_sigma: float = _f(4.0, 1.0, 50.0)
    tracker_min_observations: int = _f(8, 1, 1000)
    tracker_confident_sigma_m: float = _f(0.05, 0.001, 10.0)
    tracker_confident_sigma_yaw_deg: float = _f(3.0, 0.01, 90.0)
    tracker_meas_sigma_m: float = _f(0.03, 0.0001, 10.0, doc="base per-observation position noise")
    tracker_meas_sigma_yaw_deg: float = _f(2.0, 0.01, 90.0)
    tracker_reset_after_rejects: int = _f(15, 1, 1000, doc="consecutive rejected observations before re-init")
    tracker_drift_m_per_sqrt_s: float = _f(0.01, 0.0, 1.0, doc="process noise of the sleeve's position in the "
                                           "local frame, which moves as PX4's position estimate drifts (a "
                                           "random walk, m per sqrt(s)); more follows a rougher estimate, but "
                                           "the sleeve far away is confident later and less long unseen")
    expected_length_m: tuple[float, ...] = _f((0.2, 2.0), length=2, doc="plausible sleeve length range, m")
    expected_diameter_m: tuple[float, ...] = _f((0.01, 0.2), length=2, doc="plausible sleeve diameter range, m")
    stereo_baseline_m: float = _f(0.095, 0.0, 1.0, doc="the depth camera's stereo baseline, from the left "
                                  "(reference) imager to the right one (D455: 95 mm): aligned depth's left band "
                                  "is fx * (baseline - depth_to_color_x_m) / Z wider for a surface Z away; 0 for "
                                  "a depth camera without such a band")
    depth_to_color_x_m: float = _f(0.059, -1.0, 1.0, doc="the colour camera's offset right of the depth "
                                   "camera's reference imager (D455: 59 mm): aligned depth's right band is "
                                   "fx * it / Z wider for a surface Z away")
    depth_min_fov_deg: tuple[float, ...] = _f(
        (84.0, 57.0), 1.0, 179.0, length=2, doc="the narrowest field of view (across, down) the depth camera may "
        "have (D455: 87 +- 3 x 58 +- 1 deg): a band without depth wider than it allows is not the camera's")


@dataclass(frozen=True)
class GuidanceConfig:
    rate_hz: float = _f(50.0, 2.5, 100.0, doc="guidance tick and setpoint stream rate (PX4 needs > 2 Hz)")
    dock_height_m: float = _f(1.0, 0.3, 10.0)
    delta_m: float = _f(0.5, 0.0, 10.0, doc="the mid waypoint is dock_height_m + delta_m above the sleeve")
    dock_point_body_m: tuple[float, ...] = _f((0.0, 0.0, 0.0), length=3,
                                              doc="the docking point in the body frame, m")
    max_speed_h_mps: float = _f(1.0, 0.05, 10.0)
    max_speed_v_mps: float = _f(0.5, 0.05, 5.0)
    max_yaw_rate_dps: float = _f(30.0, 1.0, 360.0)
    final_descent_speed_mps: float = _f(0.2, 0.02, 5.0,
                                        doc="vertical speed limit of the altitude adjustment and the hold")
    offboard_warmup_s: float = _f(1.0, 0.1, 10.0, doc="stream this long before requesting OFFBOARD")
    arm_max_speed_mps: float = _f(0.5, 0.05, 5.0, doc="arm and request OFFBOARD only in a steady hover: "
                                  "the vehicle slower than this")
    arm_max_drift_m: float = _f(1.0, 0.05, 10.0, doc="before OFFBOARD is requested, the vehicle moving this far "
                                "from the arming position (pilot input) ends the approach")
    offboard_accept_timeout_s: float = _f(3.0, 0.5, 30.0, doc="give up if OFFBOARD is not entered this soon")
    brake_mps2: float = _f(0.5, 0.05, 10.0, doc="planner deceleration near a waypoint")
    brake_yaw_dps2: float = _f(90.0, 1.0, 1000.0, doc="planner yaw deceleration near a waypoint")
    identify_timeout_s: float = _f(20.0, 1.0, 600.0)
    adjust_timeout_s: float = _f(120.0, 5.0, 3600.0, doc="abort when the mid waypoint or the docking height is "
                                 "not reached this long after the state began")
    max_target_jump_m: float = _f(0.3, 0.01, 10.0, doc="once flying to the sleeve, an estimate this far from it "
                                  "is another target: hold, never follow")
    max_target_jump_deg: float = _f(10.0, 0.1, 90.0, doc="the same for the sleeve's yaw")
    max_target_drift_mps: float = _f(0.05, 0.0, 1.0, doc="the sleeve the jump is measured from follows a usable "
                                     "estimate at most this fast (the drift of PX4's position estimate moves the "
                                     "sleeve in the local frame); 0: it never moves")
    max_target_drift_dps: float = _f(0.5, 0.0, 10.0, doc="the same for the sleeve's yaw (heading drift)")
    max_target_drift_h_m: float = _f(0.5, 0.0, 5.0, doc="in all, that sleeve follows the estimate at most this far "
                                     "horizontally from where it was identified")
    max_target_drift_v_m: float = _f(0.1, 0.0, 1.0, doc="and at most this far up or down (the clearance above "
                                     "the real sleeve: dock_height_m less this less max_target_jump_m)")
    max_target_drift_yaw_deg: float = _f(5.0, 0.0, 45.0, doc="and its yaw at most this far")
    position_tolerance_m: float = _f(0.05, 0.005, 2.0)
    yaw_tolerance_deg: float = _f(2.0, 0.1, 45.0)
    hold_time_s: float = _f(2.0, 0.0, 60.0)
    target_lost_hold_s: float = _f(1.0, 0.0, 60.0, doc="hold this long after the target is lost")
    target_lost_abort_s: float = _f(5.0, 0.1, 600.0, doc="abort after the target is lost this long")
    frame_stale_s: float = _f(0.5, 0.05, 60.0)
    link_timeout_s: float = _f(1.5, 0.1, 60.0, doc="the autopilot link is lost after this long without a vehicle "
                               "position")
    heartbeat_timeout_s: float = _f(2.5, 0.2, 60.0, doc="... or without a HEARTBEAT (PX4 sends 1 Hz: more than 2 "
                                    "periods, so one lost heartbeat does not abort an approach)")
    min_clearance_m: float = _f(0.9, 0.1, 10.0, doc="envelope: never below this height above the sleeve")
    max_radius_m: float = _f(10.0, 0.5, 200.0, doc="envelope: never beyond this from the arming pose")
    max_step_m: float = _f(0.25, 0.01, 5.0, doc="envelope: largest setpoint move per tick (the envelope also caps it "
                             "at twice the speed limits over 2 / rate_hz)")
    abort_climb_m: float = _f(3.0, 0.0, 50.0, doc="abort climbs to this height above the last estimate")
    abort_hold_s: float = _f(3.0, 0.0, 600.0, doc="ABORT holds its top this long, then asks PX4 to hold "
                             "(AUTO_LOITER) while still streaming")
    hand_back_timeout_s: float = _f(3.0, 1.5, 30.0, doc="ABORT stops streaming once a heartbeat shows PX4 in "
                                    "AUTO_LOITER, or this long after asking it to hold (then PX4's offboard-loss "
                                    "failsafe takes over)")


@dataclass(frozen=True)
class MavlinkConfig:
    url: str = _f("udpin:127.0.0.1:14540", doc="autopilot link (also carries the GCS through mavlink-router)")
    gcs_url: str | None = _f(None, doc="optional direct ground-station link, e.g. udpin:0.0.0.0:14560")
    system_id: int = _f(1, 1, 255, doc="our system id (the vehicle's)")
    component_id: int = _f(191, 1, 255)
    autopilot_system_id: int = _f(1, 1, 255)
    autopilot_component_id: int = _f(1, 0, 255)
    gcs_system_ids: tuple[int, ...] = _f((255,), doc="ground stations allowed to arm and abort the approach")
    signing_key_file: str | None = _f(None, doc="32-byte MAVLink 2 signing key (file mode 0600)")
    heartbeat_timeout_s: float = _f(2.5, 0.2, 60.0, doc="the link counts as disconnected after this long "
                                    "without a HEARTBEAT from the autopilot (more than 2 of PX4's periods)")
    baud: int = _f(921600, 1200, 12000000)


@dataclass(frozen=True)
class RecordConfig:
    frame_decimation: int = _f(1, 1, 1000, doc="record every n-th camera frame")
    compress_color: bool = _f(False, doc="store colour as PNG CompressedImage instead of raw rgb8")


@dataclass(frozen=True)
class Config:
    camera: CameraConfig = field(default_factory=CameraConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    log_level: str = _f("info", choices=("debug", "info", "warning", "error"))


# ----------------------------------------------------------------------------------------------- parsing

def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "null"
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        inner = _type_name(args[0]) if args else "any"
        return f"a list of {inner}"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, path: str, where: str, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, path, where, meta)
            except ConfigError:
                if len([x for x in args if x is not type(None)]) == 1:
                    raise
        raise ConfigError(f"{where}: {path}: expected {_type_name(tp)}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {path}: expected a mapping, got {type(value).__name__}")
        return _build(tp, value, path, where)  # type: ignore[arg-type]
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {path}: expected {_type_name(tp)}, got {value!r}")
        n = meta.get("length")
        if n is not None and len(value) != n:
            raise ConfigError(f"{where}: {path}: expected {n} items, got {len(value)}")
        (inner,) = typing.get_args(tp)[:1]
        sub = {k: v for k, v in meta.items() if k in ("min", "max")}
        out = tuple(_convert(v, inner, f"{path}[{i}]", where, sub) for i, v in enumerate(value))
        if typing.get_origin(inner) is tuple:
            for i, row in enumerate(out):
                if n is not None and len(row) != n:
                    raise ConfigError(f"{where}: {path}[{i}]: expected {n} items, got {len(row)}")
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {path}: expected an integer, got {value!r}")
        _check_range(_to_float(value, path, where), path, where, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {path}: expected a number, got {value!r}")
        v = _to_float(value, path, where)
        if not math.isfinite(v):
            raise ConfigError(f"{where}: {path}: expected a finite number, got {value!r}")
        _check_range(v, path, where, meta)
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {path}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where}: {path}: expected one of {', '.join(choices)}, got {value!r}")
        return value
    raise ConfigError(f"{where}: {path}: unsupported type {tp!r}")  # pragma: no cover - schema bug


def _to_float(value: int | float, path: str, where: str) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer with hundreds of digits
        raise ConfigError(f"{where}: {path}: number out of range ({len(str(abs(value)))} digits)") from None


def _check_range(v: float, path: str, where: str, meta: dict[str, Any]) -> None:
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(f"{where}: {path}: expected a value in [{lo}, {hi}], got {v:g}")


def _shown(key: Any) -> str:
    """A key as written, quoted when it holds anything unprintable (a newline would split the error line)."""
    k = str(key)
    return k if k.isprintable() else repr(k)


def _build(cls: type[T], data: dict[str, Any], prefix: str, where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{where}: {prefix}{_shown(key)}: unknown key (expected one of: {known})")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(value, hints[name], f"{prefix}{name}", where, dict(fields[name].metadata))
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'config'}: {err}") from err


def parse_config(data: Any, where: str = "<config>", recorded: bool = False) -> Config:
    """Validate a decoded YAML document into ``Config``. ``recorded``: a configuration a recording stored
    (the flight happened with it): the rules that guard a deployment against a timeout tighter than PX4's
    heartbeat allows are not applied, so that older recordings replay with what they flew with."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level, got {type(data).__name__}")
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(Config)
    for key, value in data.items():
        if not isinstance(key, str):
            raise ConfigError(f"{where}: {key!r}: keys must be strings")
        if key not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(Config))
            raise ConfigError(f"{where}: {_shown(key)}: unknown key (expected one of: {known})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if value is None:
                value = {}
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {key}: expected a mapping, got {type(value).__name__}")
            out[key] = _build(tp, value, f"{key}.", where)  # type: ignore[arg-type]
        else:
            meta = dict(next(f for f in dataclasses.fields(Config) if f.name == key).metadata)
            out[key] = _convert(value, tp, key, where, meta)
    cfg = Config(**out)
    _cross_check(cfg, where, recorded)
    return cfg


def _cross_check(cfg: Config, where: str, recorded: bool = False) -> None:
    import numpy as np

    R = np.asarray(cfg.camera.R_body_cam, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0.99:
        raise ConfigError(f"{where}: camera.R_body_cam: expected a 3x3 rotation matrix (orthonormal, det +1)")
    if cfg.camera.intrinsics is not None:
        fx, fy, cx, cy = cfg.camera.intrinsics
        if not (all(math.isfinite(v) for v in (fx, fy, cx, cy)) and fx > 0 and fy > 0
                and 0 <= cx <= cfg.camera.width_px and 0 <= cy <= cfg.camera.height_px):
            raise ConfigError(f"{where}: camera.intrinsics: expected [fx, fy, cx, cy] with positive focal lengths "
                              f"and the principal point inside the {cfg.camera.width_px}x{cfg.camera.height_px} "
                              f"image, got {list(cfg.camera.intrinsics)}")
    if cfg.detector.class_id >= cfg.detector.num_classes:
        raise ConfigError(f"{where}: detector.class_id: expected below num_classes ({cfg.detector.num_classes}), "
                          f"got {cfg.detector.class_id}")
    if cfg.camera.source in ("bag", "mcap") and not cfg.camera.path:
        raise ConfigError(f"{where}: camera.path: required when camera.source is {cfg.camera.source}")
    g = cfg.guidance
    if g.min_clearance_m > g.dock_height_m:
        raise ConfigError(f"{where}: guidance.min_clearance_m: expected at most dock_height_m "
                          f"({g.dock_height_m:g}), got {g.min_clearance_m:g}")
    if g.dock_height_m + min(0.0, g.dock_point_body_m[2]) < g.min_clearance_m:
        # a docking point above the body origin puts the body closer to the sleeve than the dock height; the
        # envelope keeps the body min_clearance_m above it, so such a dock could never be reached
        raise ConfigError(f"{where}: guidance.dock_point_body_m: a docking point {-g.dock_point_body_m[2]:g} m "
                          f"above the body origin puts the body {g.dock_height_m + g.dock_point_body_m[2]:g} m "
                          f"above the sleeve when docked, below min_clearance_m ({g.min_clearance_m:g})")
    if g.target_lost_abort_s < g.target_lost_hold_s:
        raise ConfigError(f"{where}: guidance.target_lost_abort_s: expected at least target_lost_hold_s")
    if g.offboard_accept_timeout_s <= cfg.mavlink.heartbeat_timeout_s:
        # PX4's heartbeat (1 Hz) must have had the time to show OFFBOARD before we conclude it never came
        raise ConfigError(f"{where}: guidance.offboard_accept_timeout_s: expected more than "
                          f"mavlink.heartbeat_timeout_s ({cfg.mavlink.heartbeat_timeout_s:g}), "
                          f"got {g.offboard_accept_timeout_s:g}")
    if g.hand_back_timeout_s <= cfg.mavlink.heartbeat_timeout_s:
        # the same for the hand-back: a heartbeat (1 Hz from PX4) must have had the time to show PX4's hold
        raise ConfigError(f"{where}: guidance.hand_back_timeout_s: expected more than "
                          f"mavlink.heartbeat_timeout_s ({cfg.mavlink.heartbeat_timeout_s:g}), "
                          f"got {g.hand_back_timeout_s:g}")
    m = cfg.mavlink
    for name, value in (("mavlink.heartbeat_timeout_s", m.heartbeat_timeout_s),
                        ("guidance.heartbeat_timeout_s", g.heartbeat_timeout_s)):
        if not recorded and value <= 2 * PX4_HEARTBEAT_PERIOD_S:  # one lost heartbeat would end an approach
            raise ConfigError(f"{where}: {name}: expected more than twice PX4's heartbeat period "
                              f"({PX4_HEARTBEAT_PERIOD_S:g} s), so that one lost heartbeat is ridden out, "
                              f"got {value:g}")
    period_s = 1.0 / cfg.camera.fps
    for name, value in (("camera.frame_timeout_s", cfg.camera.frame_timeout_s),
                        ("guidance.frame_stale_s", g.frame_stale_s)):
        if value <= period_s:  # shorter than one frame period: every frame would be late
            raise ConfigError(f"{where}: {name}: expected more than one frame period at camera.fps "
                              f"{cfg.camera.fps} ({period_s:.3g} s), got {value:g}")
    if (m.system_id, m.component_id) == (m.autopilot_system_id, m.autopilot_component_id):
        raise ConfigError(f"{where}: mavlink.component_id: {m.system_id}/{m.component_id} is the autopilot's "
                          "own address (autopilot_system_id / autopilot_component_id); the companion needs its own")
    from companion.errors import LinkError
    from companion.mavlink.urls import check_baud, parse_url

    for name, url in (("mavlink.url", m.url), ("mavlink.gcs_url", m.gcs_url)):
        if url is None:
            continue
        try:
            link_url = parse_url(url)
        except LinkError as err:
            raise ConfigError(f"{where}: {name}: {err}") from err
        if link_url.kind == "serial" and link_url.baud is None:  # (a baud in the URL was checked with it)
            try:
                check_baud(m.baud, f"mavlink.baud for {url}")
            except LinkError as err:
                raise ConfigError(f"{where}: mavlink.baud: {err}") from err
    if m.gcs_url is not None:
        main_u, gcs_u = parse_url(m.url), parse_url(m.gcs_url)
        listens = main_u.kind in ("udpin", "tcpin") and main_u.kind == gcs_u.kind and main_u.port == gcs_u.port
        if main_u == gcs_u or (main_u.kind == "serial" == gcs_u.kind and main_u.host == gcs_u.host) or listens:
            raise ConfigError(f"{where}: mavlink.gcs_url: {m.gcs_url} is the same endpoint as mavlink.url "
                              f"{m.url}; the direct ground-station link needs its own")
    for key in ("expected_length_m", "expected_diameter_m"):
        lo, hi = getattr(cfg.localization, key)
        if not 0 < lo < hi:
            raise ConfigError(f"{where}: localization.{key}: expected 0 < min < max, got {lo}, {hi}")
    loc = cfg.localization
    if not loc.min_depth_m < loc.max_depth_m:
        raise ConfigError(f"{where}: localization.min_depth_m: expected less than max_depth_m "
                          f"({loc.max_depth_m:g}), got {loc.min_depth_m:g}")
    ids = cfg.mavlink.gcs_system_ids
    if not ids or not all(1 <= i <= 255 for i in ids):
        raise ConfigError(f"{where}: mavlink.gcs_system_ids: expected one or more system ids in 1..255, "
                          f"got {list(ids)}")


PX4_HEARTBEAT_PERIOD_S = 1.0  # PX4 sends HEARTBEAT at 1 Hz on every MAVLink instance

_PLAIN_INT = re.compile(r"[-+]?(?:0|[1-9][0-9]*)\Z")
_MAX_INT_DIGITS = 1000  # far beyond any value here; Python refuses to parse more than 4300
_PLAIN_BOOL = re.compile(r"(?:true|false|True|False|TRUE|FALSE)\Z")
YAML_MAX_DEPTH = 20  # nesting of mappings and lists (ours need 4; 3000 `[` overflowed Python's stack)
YAML_MAX_BYTES = 1 << 20  # a configuration or scenario file larger than this is refused unread


class UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses what it would otherwise take silently: a key given twice in one mapping
    (PyYAML keeps the last), YAML 1.1's other spellings of numbers and booleans (``010`` is 8, ``0x10``, ``4_80``,
    ``1:00`` is 60, ``on``/``yes`` are true: write plain decimal and true/false, or quote a string), anchors
    and aliases, and nesting deeper than ``YAML_MAX_DEPTH`` (each a ``yaml.YAMLError`` with its line)."""

    _depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, "anchors and aliases (&name, *name) are not allowed",
                                              event.start_mark)
        self._depth += 1
        try:
            if self._depth > YAML_MAX_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {YAML_MAX_DEPTH} levels",
                                                  event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_strict_int(self, node: yaml.ScalarNode) -> int:
        value = str(self.construct_scalar(node))
        if not _PLAIN_INT.match(value):
            raise yaml.constructor.ConstructorError(None, None, f"{value!r}: write an integer in plain decimal, "
                                                    "or quote a string", node.start_mark)
        if len(value.lstrip("+-")) > _MAX_INT_DIGITS:
            raise yaml.constructor.ConstructorError(None, None, f"number out of range ({len(value.lstrip('+-'))} "
                                                    "digits)", node.start_mark)
        return int(value)

    def construct_strict_bool(self, node: yaml.ScalarNode) -> bool:
        value = str(self.construct_scalar(node))
        if not _PLAIN_BOOL.match(value):
            raise yaml.constructor.ConstructorError(None, None, f"{value!r}: write true or false, or quote a "
                                                    "string", node.start_mark)
        return value.lower() == "true"

    def construct_strict_float(self, node: yaml.ScalarNode) -> float:
        value = str(self.construct_scalar(node))
        if ":" in value or "_" in value:
            raise yaml.constructor.ConstructorError(None, None, f"{value!r}: write a number in plain decimal, "
                                                    "or quote a string", node.start_mark)
        return float(super().construct_yaml_float(node))

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`: merged by PyYAML, not a key
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                dup = key in seen
                seen.add(key)
            except TypeError:  # an unhashable key (a list or mapping): PyYAML's own error, as one line
                raise yaml.constructor.ConstructorError(None, None, "a key must be a plain value",
                                                        key_node.start_mark) from None
            if dup:
                raise yaml.constructor.ConstructorError(None, None, f"key {str(key)!r} given twice",
                                                        key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


UniqueKeyLoader.add_constructor("tag:yaml.org,2002:int", UniqueKeyLoader.construct_strict_int)
UniqueKeyLoader.add_constructor("tag:yaml.org,2002:bool", UniqueKeyLoader.construct_strict_bool)
UniqueKeyLoader.add_constructor("tag:yaml.org,2002:float", UniqueKeyLoader.construct_strict_float)
# YAML 1.2 (and every reader's) 1e3; YAML 1.1 wants a dot in the mantissa and would leave it a string
UniqueKeyLoader.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9]+[eE][-+]?[0-9]+$"),
                                      list("-+0123456789"))


def load_yaml(text: str) -> Any:
    """``yaml.safe_load`` with ``UniqueKeyLoader``'s refusals (``yaml.YAMLError``)."""
    return yaml.load(text, Loader=UniqueKeyLoader)  # a SafeLoader subclass: no arbitrary objects


def read_yaml_text(p: Path, error: type[Exception]) -> str:
    """A configuration-sized text file: at most ``YAML_MAX_BYTES`` (``/dev/zero`` would fill memory), UTF-8;
    otherwise one ``error`` naming the file."""
    try:
        with open(p, "rb") as f:
            raw = f.read(YAML_MAX_BYTES + 1)
    except FileNotFoundError as err:
        raise error(f"{p}: no such file") from err
    except OSError as err:
        raise error(f"{p}: cannot read: {err.strerror or err}") from err
    if len(raw) > YAML_MAX_BYTES:
        raise error(f"{p}: larger than {YAML_MAX_BYTES // (1 << 20)} MiB: not a configuration file")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{p}: cannot read: not UTF-8 text ({err.reason} at byte {err.start})") from err


def load_config(path: str | Path | None) -> Config:
    """Load a YAML file (None: the built-in defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    text = read_yaml_text(p, ConfigError)
    try:
        data = load_yaml(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or "invalid YAML"
        raise ConfigError(f"{p}: not valid YAML{at}: {problem}") from err
    return parse_config(data, str(p))


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A plain dict (lists, not tuples) that ``parse_config`` reads back to an equal Config."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if dataclasses.is_dataclass(v) else _plain(v)
    return out
