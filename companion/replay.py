"""Replay: the shipped perception, tracking and guidance code re-run over a recording, as fast as it goes.

``replay(path, cfg, detector, side=...)`` reads every frame of an MCAP (``McapSource``, no pacing) or a
RealSense ``.bag``/``.db3`` (``open_recording``) and runs ``Perception.process`` on it: the detector (any
``BoxDetector``: the ONNX ``Detector``, or ``RecordedBoxes``, the detections stored in our own recording),
local-clustering refinement, the pixel -> NED transform and the tracker.

Vehicle states for each frame, in this order of preference:
- our own recordings: the ``vehicle`` that ``/companion/perception`` stored for that frame (matched by frame
  time, ``t_ns`` == the image header stamp), i.e. exactly the state the daemon used;
- a ROS 2 + PX4 bag: ``/fmu/out/vehicle_odometry`` (``px4_msgs/msg/VehicleOdometry``, decoded from the schema
  stored in the file), its PX4 boot-time stamps mapped onto the image stamps by the offset between the first
  odometry and the first image log times, interpolated to each frame (``interpolate_vehicle_state``);
- none: detections only, no NED observation (the summary says so).

Where the recording holds guidance ticks (``/companion/tick``), guidance is re-run tick by tick through a
fresh ``Guidance`` with the replayed estimates and compared with ``/companion/setpoint``; the replayed
estimates are compared with the recorded ones. The comparison is on the JSON forms (what the recorder
wrote): numbers by absolute difference, everything else (states, flags, times, None vs a value) must be
equal or counts as a mismatch. A recording of ours replayed with ``RecordedBoxes`` and the recording's
configuration reproduces exactly: ``max_abs_diff == 0`` and no mismatches.

Parsing and comparison are pure functions; ``replay`` is the loop (file reading, optional annotated MCAP).
"""

from __future__ import annotations

import asyncio
import bisect
import dataclasses
import functools
import itertools
import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from companion.annotate import AnnotatedWriter
from companion.camera.base import BaseSource, open_recording
from companion.camera.mcap_source import McapSource, RecordingTruncatedError, _iter_messages
from companion.camera.mcap_writer import compressed_topic, to_jsonable
from companion.config import Config, GuidanceConfig, config_to_dict, parse_config
from companion.domain import AutopilotStatus, OrientedBox, RGBDFrame, Setpoint, VehicleState
from companion.errors import CompanionError, RecordingError
from companion.geometry import quat_normalize, quat_to_matrix
from companion.guidance import Guidance, OperatorCommand, TickInputs
from companion.localize.transforms import interpolate_vehicle_state
from companion.outputs import replace_atomic, write_text_atomic
from companion.pipeline import MAX_POSE_AGE_S, BoxDetector, Perception, PerceptionResult
from companion.recorder import TOPIC_PERCEPTION, TOPIC_SETPOINT, TOPIC_TICK

__all__ = [
    "ODOMETRY_TOPIC",
    "ODOMETRY_TYPE",
    "Agreement",
    "FrameStats",
    "Gap",
    "Odometry",
    "RecordedBoxes",
    "RecordedFrame",
    "RecordedSetpoint",
    "RecordedTick",
    "ReplayResult",
    "ReplayedTick",
    "SideChannels",
    "compare_json",
    "frame_stats",
    "odometry_state",
    "parse_perception",
    "parse_setpoint",
    "parse_tick",
    "read_side_channels",
    "recorded_config",
    "replay",
    "replay_guidance",
    "summary",
    "vehicle_from_dict",
    "write_report",
]

ODOMETRY_TOPIC = "/fmu/out/vehicle_odometry"
ODOMETRY_TYPE = "px4_msgs/msg/VehicleOdometry"
POSE_FRAME_NED, POSE_FRAME_FRD = 1, 2
VELOCITY_FRAME_NED, VELOCITY_FRAME_FRD, VELOCITY_FRAME_BODY_FRD = 1, 2, 3
GAP_FACTOR = 1.5
MAX_GAPS_LISTED = 20
DETECTION_RATE_WINDOW_S = 1.0
T = TypeVar("T")

# ------------------------------------------------------------------------------------ frame timing


@dataclass(frozen=True)
class Gap:
    at_s: float  # time of the frame before the gap, from the first frame
    gap_s: float


@dataclass(frozen=True)
class FrameStats:
    frames: int
    duration_s: float
    rate_hz: float
    median_period_s: float
    max_period_s: float
    n_gaps: int
    gaps: tuple[Gap, ...] = field(default=())  # the first MAX_GAPS_LISTED
    longest_gap: Gap | None = None  # of all of them, listed or not


def frame_stats(t_ns: Sequence[int]) -> FrameStats:
    """Timing statistics of frame stamps (in recording order): gaps are intervals over 1.5 median periods."""
    n = len(t_ns)
    if n < 2:
        return FrameStats(n, 0.0, 0.0, 0.0, 0.0, 0)
    dts = [(b - a) * 1e-9 for a, b in itertools.pairwise(t_ns)]
    duration = (t_ns[-1] - t_ns[0]) * 1e-9
    med = float(np.median(dts))
    limit = GAP_FACTOR * med
    gaps = [Gap((t_ns[i] - t_ns[0]) * 1e-9, dt) for i, dt in enumerate(dts) if med > 0 and dt > limit]
    rate = (n - 1) / duration if duration > 0 else 0.0
    longest = max(gaps, key=lambda g: g.gap_s) if gaps else None
    return FrameStats(n, duration, rate, med, max(dts), len(gaps), tuple(gaps[:MAX_GAPS_LISTED]), longest)


# ------------------------------------------------------------------------------ recorded messages


QUAT_NORM_TOLERANCE = 1e-3  # the daemon records normalised quaternions; a zero or scaled one is not an attitude
_BAD_VALUE = (KeyError, TypeError, ValueError, OverflowError)  # what a JSON value of the wrong shape raises


def _reason(err: Exception) -> str:
    """A conversion error in words: a missing key by its name (not ``KeyError("['x']")``)."""
    if isinstance(err, KeyError):
        return f"missing key {err.args[0]!r}" if err.args else "missing key"
    return str(err)


def _shown(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _object(d: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(d, Mapping):
        raise RecordingError(f"{where}: expected a JSON object, got {type(d).__name__} {_shown(d)}")
    return d


def _finite(v: Any, where: str) -> float:
    """A JSON number that is finite (the recorder never writes NaN or infinity for a box, state or setpoint)."""
    x = float(v)
    if not math.isfinite(x):
        raise RecordingError(f"{where}: expected a finite number, got {_shown(v)}")
    return x


def _vec3(v: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise RecordingError(f"{where}: expected 3 numbers, got {_shown(v)}")
    x, y, z = (_finite(c, where) for c in v)
    return (x, y, z)


def _quat(v: Any, where: str) -> tuple[float, float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 4:
        raise RecordingError(f"{where}: expected a quaternion (w, x, y, z), got {_shown(v)}")
    w, x, y, z = (_finite(c, where) for c in v)
    if abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) > QUAT_NORM_TOLERANCE:
        raise RecordingError(f"{where}: expected a unit quaternion (w, x, y, z), got {_shown(v)}")
    return (w, x, y, z)


def vehicle_from_dict(d: Mapping[str, Any] | None, where: str = "vehicle") -> VehicleState | None:
    """A ``VehicleState`` from its JSON form (lists -> tuples); None stays None."""
    if d is None:
        return None
    d = _object(d, where)
    try:
        return VehicleState(int(d["t_ns"]), _vec3(d["p_ned_m"], where + ".p_ned_m"),
                            _vec3(d["v_ned_mps"], where + ".v_ned_mps"),
                            _quat(d["q_ned_frd"], where + ".q_ned_frd"))
    except _BAD_VALUE as err:
        raise RecordingError(f"{where}: not a vehicle state: {_reason(err)}") from err


def autopilot_from_dict(d: Mapping[str, Any] | None, where: str = "autopilot") -> AutopilotStatus | None:
    if d is None:
        return None
    d = _object(d, where)
    try:
        return AutopilotStatus(int(d["t_ns"]), bool(d["armed"]), int(d["main_mode"]), int(d["sub_mode"]),
                               str(d["mode_name"]), int(d.get("landed_state", 0)),
                               bool(d.get("connected", True)))
    except _BAD_VALUE as err:
        raise RecordingError(f"{where}: not an autopilot status: {_reason(err)}") from err


def box_from_dict(d: Mapping[str, Any], where: str = "box") -> OrientedBox:
    d = _object(d, where)
    try:
        cx, cy, length, width, angle = (_finite(d[k], f"{where}.{k}")
                                        for k in ("cx_px", "cy_px", "length_px", "width_px", "angle_rad"))
        return OrientedBox(cx, cy, length, width, angle, _finite(d.get("score", 1.0), f"{where}.score"))
    except _BAD_VALUE as err:
        raise RecordingError(f"{where}: not a box: {_reason(err)}") from err


def setpoint_from_dict(d: Mapping[str, Any] | None, where: str = "setpoint") -> Setpoint | None:
    if d is None:
        return None
    d = _object(d, where)
    try:
        v = d.get("v_ned_mps")
        return Setpoint(int(d["t_ns"]), _vec3(d["p_ned_m"], where + ".p_ned_m"), float(d["yaw_rad"]),
                        None if v is None else _vec3(v, where + ".v_ned_mps"), str(d.get("reason", "")))
    except _BAD_VALUE as err:
        raise RecordingError(f"{where}: not a setpoint: {_reason(err)}") from err


@dataclass(frozen=True)
class RecordedFrame:
    """One ``/companion/perception`` message: what the daemon saw and used for the frame at ``t_ns``."""

    t_ns: int
    boxes: tuple[OrientedBox, ...]
    vehicle: VehicleState | None
    observation_json: Any  # as recorded (JSON form), for comparison
    estimate_json: Any


@dataclass(frozen=True)
class RecordedTick:
    """One ``/companion/tick`` message: the tick's inputs minus the estimate (referenced by frame time)."""

    now_ns: int
    inputs: TickInputs  # estimate=None; filled in from the replayed perception
    estimate_frame_t_ns: int | None


@dataclass(frozen=True)
class RecordedSetpoint:
    now_ns: int
    state: str
    setpoint: Setpoint | None
    json: Any  # as recorded


def parse_perception(d: Mapping[str, Any]) -> RecordedFrame:
    d = _object(d, f"{TOPIC_PERCEPTION}: not a perception record")
    try:
        t = int(d["t_ns"])
        raw_boxes = d.get("boxes") or []
        if not isinstance(raw_boxes, list):
            raise TypeError(f"boxes: expected a list, got {type(raw_boxes).__name__}")
    except _BAD_VALUE as err:
        raise RecordingError(f"{TOPIC_PERCEPTION}: not a perception record: {_reason(err)}") from err
    where = f"{TOPIC_PERCEPTION} at {t} ns"
    boxes = tuple(box_from_dict(b, f"{where}: boxes[{i}]") for i, b in enumerate(raw_boxes))
    vehicle = vehicle_from_dict(d.get("vehicle"), f"{where}: vehicle")
    return RecordedFrame(t, boxes, vehicle, d.get("observation"), d.get("estimate"))


def parse_tick(d: Mapping[str, Any]) -> RecordedTick:
    d = _object(d, f"{TOPIC_TICK}: not a tick record")
    try:
        now = int(d["now_ns"])
        name = d.get("command", "NONE")
        if not isinstance(name, str) or name not in OperatorCommand.__members__:
            raise ValueError(f"command {_shown(name)} is not one of {', '.join(OperatorCommand.__members__)}")
        cmd = OperatorCommand[name]
        ref = d.get("estimate_frame_t_ns")
        tlf = d.get("t_last_frame_ns")
        inputs = TickInputs(command=cmd,
                            autopilot=autopilot_from_dict(d.get("autopilot"), f"{TOPIC_TICK}.autopilot"),
                            vehicle=vehicle_from_dict(d.get("vehicle"), f"{TOPIC_TICK}.vehicle"),
                            estimate=None,
                            t_last_frame_ns=None if tlf is None else int(tlf),
                            offboard_denied=bool(d.get("offboard_denied", False)))
        ref_ns = None if ref is None else int(ref)
    except _BAD_VALUE as err:
        raise RecordingError(f"{TOPIC_TICK}: not a tick record: {_reason(err)}") from err
    return RecordedTick(now, inputs, ref_ns)


def parse_setpoint(d: Mapping[str, Any], now_ns: int) -> RecordedSetpoint:
    d = _object(d, f"{TOPIC_SETPOINT}: not a setpoint record")
    try:
        state = str(d["state"])
    except _BAD_VALUE as err:
        raise RecordingError(f"{TOPIC_SETPOINT}: not a setpoint record: {_reason(err)}") from err
    return RecordedSetpoint(now_ns, state, setpoint_from_dict(d.get("setpoint"), f"{TOPIC_SETPOINT}: setpoint"),
                            d)


# ------------------------------------------------------------------------------------ PX4 odometry


@dataclass(frozen=True)
class Odometry:
    topic: str
    states: tuple[VehicleState, ...]  # on the image time base, sorted
    offset_ns: int  # added to PX4 timestamps (us * 1000)
    warnings: tuple[str, ...]
    image_clock_offset_ns: int = 0  # image header stamps minus log times, when they are on different clocks


def odometry_state(msg: Any, offset_ns: int) -> tuple[VehicleState | None, str | None]:
    """A ``VehicleState`` from a decoded ``px4_msgs/msg/VehicleOdometry`` (None when position or attitude is
    invalid), and a warning about its frames when there is one."""
    warn = None
    pose_frame = int(getattr(msg, "pose_frame", POSE_FRAME_NED))
    if pose_frame == POSE_FRAME_FRD:
        warn = "pose_frame is FRD (arbitrary heading): treated as NED"
    elif pose_frame != POSE_FRAME_NED:
        warn = f"pose_frame {pose_frame} (unknown): treated as NED"
    p = [float(x) for x in msg.position]
    q = [float(x) for x in msg.q]
    if len(p) != 3 or len(q) != 4 or not all(math.isfinite(x) for x in p + q):
        return None, warn
    qn = quat_normalize(q)
    v = np.array([float(x) for x in msg.velocity], dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        v = np.zeros(3)
    vf = int(getattr(msg, "velocity_frame", VELOCITY_FRAME_NED))
    if vf == VELOCITY_FRAME_BODY_FRD:
        v = quat_to_matrix(qn) @ v
    elif vf == VELOCITY_FRAME_FRD:
        warn = (warn + "; " if warn else "") + "velocity_frame is FRD: treated as NED"
    t_ns = int(msg.timestamp) * 1000 + offset_ns
    return VehicleState(t_ns, (p[0], p[1], p[2]), (float(v[0]), float(v[1]), float(v[2])), qn), warn


# ------------------------------------------------------------------------------------ side channels


@dataclass(frozen=True)
class SideChannels:
    """Everything in a recording besides the frames that replay uses."""

    topics: dict[str, str] = field(default_factory=dict)
    perception: dict[int, RecordedFrame] = field(default_factory=dict)  # by frame t_ns
    ticks: tuple[RecordedTick, ...] = ()
    setpoints: dict[int, RecordedSetpoint] = field(default_factory=dict)  # by tick now_ns
    odometry: Odometry | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: RecordingTruncatedError | None = None
    path: Path | None = None  # the recording (named in errors)

    @property
    def own_recording(self) -> bool:
        return bool(self.perception)


def _is_odometry(topic: str, schema_name: str) -> bool:
    """PX4's odometry: /fmu/out/vehicle_odometry, or a namespaced one (/px4_1/fmu/out/vehicle_odometry)."""
    return schema_name == ODOMETRY_TYPE and topic.endswith("/fmu/out/vehicle_odometry")


def read_side_channels(path: str | os.PathLike[str], cfg: Config) -> SideChannels:
    """One pass over an MCAP file: our JSON topics, PX4 odometry, metadata. A truncated file gives what was
    read before the damage (``truncated`` set)."""
    from mcap.records import Metadata
    from mcap_ros2.decoder import DecoderFactory

    p = Path(path)
    topics: dict[str, str] = {}
    perception: dict[int, RecordedFrame] = {}
    ticks: list[RecordedTick] = []
    setpoints: dict[int, RecordedSetpoint] = {}
    odo_raw: dict[str, list[tuple[int, Any]]] = {}  # topic -> (log time, decoded message)
    color_topics = {cfg.camera.color_topic, compressed_topic(cfg.camera.color_topic)}
    first_color: tuple[int, Any] | None = None  # (log time, message record + schema)
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    truncated: RecordingTruncatedError | None = None

    def decoder(m: Any) -> Any:
        dec = decoders.get(m.channel.id)
        if dec is None:
            dec = factory.decoder_for(m.channel.message_encoding, m.schema)
            if dec is None:
                raise RecordingError(f"{p}: topic {m.channel.topic}: cannot decode (schema encoding "
                                     f"{m.schema.encoding if m.schema else 'none'!r})")
            decoders[m.channel.id] = dec
        return dec

    odo_channels: set[int] = set()

    def on_channel(ch: Any, schema: Any) -> None:
        name = schema.name if schema is not None else ""
        topics[ch.topic] = name
        if _is_odometry(ch.topic, name):
            odo_channels.add(ch.id)

    def side(m: Any, parse: Callable[[Any], T]) -> T:
        """One of our JSON messages, parsed; anything wrong with it is one error naming the file, the topic
        and the message (as the rest of replay treats a bad side message: the recording is refused)."""
        where = f"{p}: topic {m.channel.topic}: message at log time {m.message.log_time} ns"
        try:
            d = json.loads(m.message.data)
        except RecursionError as err:
            raise RecordingError(f"{where}: JSON nested too deeply to read") from err
        except ValueError as err:  # UnicodeDecodeError included
            raise RecordingError(f"{where} is not JSON: {err}") from err
        try:
            return parse(d)
        except RecordingError as err:
            raise RecordingError(f"{p}: {err} (message at log time {m.message.log_time} ns)") from err

    try:
        for m in _iter_messages(p, on_channel):
            topic = m.channel.topic
            if topic == TOPIC_PERCEPTION:
                pr = side(m, parse_perception)
                perception[pr.t_ns] = pr
            elif topic == TOPIC_TICK:
                ticks.append(side(m, parse_tick))
            elif topic == TOPIC_SETPOINT:
                now = m.message.log_time
                setpoints[now] = side(m, functools.partial(parse_setpoint, now_ns=now))
            elif topic in color_topics:
                if first_color is None:
                    first_color = (m.message.log_time, m)
            elif m.channel.id in odo_channels:
                try:
                    odo_raw.setdefault(topic, []).append((m.message.log_time, decoder(m)(m.message.data)))
                except RecordingError:
                    raise
                except Exception as err:
                    raise RecordingError(f"{p}: topic {topic}: message at log time {m.message.log_time} "
                                         f"ns cannot be decoded: {err}") from err
    except RecordingTruncatedError as err:
        truncated = err

    metadata: dict[str, dict[str, str]] = {}
    try:
        from mcap.reader import make_reader

        with open(p, "rb") as f:
            for md in make_reader(f).iter_metadata():
                metadata[md.name] = dict(md.metadata)
    except Exception:  # no summary / truncated: read the metadata records in the data section instead
        try:
            from mcap.stream_reader import StreamReader

            with open(p, "rb") as f:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Metadata):
                        metadata[rec.name] = dict(rec.metadata)
        except Exception:
            pass

    odometry = None
    if odo_raw:
        topic = ODOMETRY_TOPIC if ODOMETRY_TOPIC in odo_raw else sorted(odo_raw)[0]
        odometry = _odometry(topic, odo_raw[topic], first_color, factory, p)
    return SideChannels(topics, perception, tuple(ticks), setpoints, odometry, metadata, truncated, p)


SAME_CLOCK_NS = 1_000_000_000  # image stamps within this of their log times are taken as on the log clock


def _odometry(topic: str, raw: list[tuple[int, Any]], first_color: tuple[int, Any] | None, factory: Any,
              p: Path) -> Odometry:
    from companion.camera import ros_msgs

    log0, msg0 = raw[0]
    try:
        offset = log0 - int(msg0.timestamp) * 1000  # PX4 boot time -> log time
    except (AttributeError, *_BAD_VALUE) as err:
        raise RecordingError(f"{p}: topic {topic}: message at log time {log0} ns has no usable timestamp: "
                             f"{err}") from err
    image_clock_ns = 0
    if first_color is not None:  # log time -> the image header stamps (the frames' t_ns)
        log_img, m = first_color
        try:
            img = factory.decoder_for(m.channel.message_encoding, m.schema)(m.message.data)
            gap_ns = ros_msgs.stamp_ns(img) - log_img
        except Exception as err:
            raise RecordingError(f"{p}: topic {m.channel.topic}: first image cannot be decoded: "
                                 f"{err}") from err
        # Within a second, the stamps are on the log clock (ROS time, as rosbag2 records realsense-ros) and the
        # gap is the image's transport delay, not a clock offset: adding it would shift every pose by it
        # (a frame processed with the pose from 30-100 ms later). Beyond, the stamps run on another clock
        # (a camera's own), mapped by the first image (exact up to that image's delay).
        if abs(gap_ns) > SAME_CLOCK_NS:
            image_clock_ns = gap_ns
            offset += gap_ns
    states: list[VehicleState] = []
    warns: list[str] = []
    for log_t, msg in raw:
        try:
            st, w = odometry_state(msg, offset)
        except (AttributeError, *_BAD_VALUE) as err:  # a VehicleOdometry schema without the fields we read
            raise RecordingError(f"{p}: topic {topic}: message at log time {log_t} ns is not a usable "
                                 f"{ODOMETRY_TYPE}: {err}") from err
        if w and w not in warns:
            warns.append(w)
        if st is not None:
            states.append(st)
    states.sort(key=lambda s: s.t_ns)
    return Odometry(topic, tuple(states), offset, tuple(warns), image_clock_ns)


def recorded_config(side: SideChannels) -> Config | None:
    """The configuration stored in the recording's ``companion`` metadata (key ``config``, JSON), if any."""
    text = side.metadata.get("companion", {}).get("config")
    if not text:
        return None
    where = ("recording metadata companion.config" if side.path is None
             else f"{side.path}: metadata companion.config")
    try:
        data = json.loads(text)
    except RecursionError as err:
        raise RecordingError(f"{where}: JSON nested too deeply to read") from err
    except ValueError as err:
        raise RecordingError(f"{where} is not JSON: {err}") from err
    g = data.get("guidance") if isinstance(data, dict) else None
    if isinstance(g, dict) and "heartbeat_timeout_s" not in g:
        # recorded before guidance had its own heartbeat timeout: its guidance used link_timeout_s for both
        data = {**data, "guidance": {**g, "heartbeat_timeout_s": g.get("link_timeout_s", 1.5)}}
    try:
        return parse_config(data, where, recorded=True)
    except RecursionError as err:
        raise RecordingError(f"{where}: nested too deeply to be a configuration") from err


# ------------------------------------------------------------------------------------ detectors


class RecordedBoxes:
    """A ``BoxDetector`` that returns the boxes our recording stored for the frame (by frame time).

    Replaying with it re-runs localization (refinement, pixel -> NED), tracking and guidance on the recorded
    detections: what a recording made with any detector (the ONNX model, the sim's oracle) needs to reproduce.
    A frame without a record gets no boxes.
    """

    def __init__(self, perception: Mapping[int, RecordedFrame]) -> None:
        self._perception = perception
        self.missing = 0

    def detect(self, frame: RGBDFrame) -> list[OrientedBox]:
        rec = self._perception.get(frame.t_ns)
        if rec is None:
            self.missing += 1
            return []
        return list(rec.boxes)


# ------------------------------------------------------------------------------------ comparison


@dataclass(frozen=True)
class Agreement:
    """Replayed vs recorded: ``n`` items compared, the largest absolute difference of any number in them,
    and how many items differ otherwise (a state, a flag, a time, None vs a value); ``first`` says where."""

    n: int = 0
    max_abs_diff: float = 0.0
    mismatches: int = 0
    first: str | None = None

    @property
    def exact(self) -> bool:
        return self.mismatches == 0 and self.max_abs_diff == 0.0

    def add(self, diff: float, where: str | None) -> Agreement:
        mism = where is not None
        return Agreement(self.n + 1, max(self.max_abs_diff, diff), self.mismatches + mism,
                         self.first if self.first is not None or not mism else where)

    def to_json(self) -> dict[str, Any]:
        return {"n": self.n, "max_abs_diff": self.max_abs_diff, "mismatches": self.mismatches,
                "first_mismatch": self.first}


def compare_json(a: Any, b: Any, where: str = "") -> tuple[float, str | None]:
    """(largest |a - b| over float leaves, first path where the structure or a non-float leaf differs)."""
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None or isinstance(a, str) \
            or isinstance(b, str):
        return 0.0, (None if a == b and type(a) is type(b) else where or "/")
    if isinstance(a, int) and isinstance(b, int):
        return 0.0, (None if a == b else where or "/")
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(float(a) - float(b)), None
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return 0.0, f"{where}/{{{','.join(sorted(set(a) ^ set(b)))}}}"
        worst, first = 0.0, None
        for k in a:
            d, w = compare_json(a[k], b[k], f"{where}/{k}")
            worst = max(worst, d)
            first = first or w
        return worst, first
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return 0.0, f"{where}[len {len(a)} != {len(b)}]"
        worst, first = 0.0, None
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d, w = compare_json(x, y, f"{where}[{i}]")
            worst = max(worst, d)
            first = first or w
        return worst, first
    return 0.0, where or "/"


def _jsonable(x: Any) -> Any:
    """What the recorder's JSON round trip makes of a value."""
    return json.loads(json.dumps(to_jsonable(x), allow_nan=False))


# ------------------------------------------------------------------------------------ guidance


@dataclass(frozen=True)
class ReplayedTick:
    now_ns: int
    state: str
    setpoint: Setpoint | None
    recorded: RecordedSetpoint | None
    max_abs_diff: float | None  # None when there is no recorded setpoint to compare with
    mismatch: str | None


def replay_guidance(ticks: Sequence[RecordedTick], estimates: Mapping[int, Any],
                    recorded: Mapping[int, RecordedSetpoint], cfg: GuidanceConfig
                    ) -> tuple[list[ReplayedTick], Agreement, str | None]:
    """Re-run guidance over the recorded ticks with the replayed estimates (``estimates``: frame t_ns ->
    ``SleeveEstimate | None``). Stops at the first tick whose estimate frame was not replayed (a truncated
    recording), saying so in the third value."""
    g = Guidance(cfg)
    out: list[ReplayedTick] = []
    agree = Agreement()
    stopped = None
    for tick in ticks:
        ref = tick.estimate_frame_t_ns
        if ref is not None and ref not in estimates:
            stopped = (f"guidance replay stopped at tick {tick.now_ns} ns: its estimate comes from frame "
                       f"{ref} ns, which was not replayed")
            break
        inputs = dataclasses.replace(tick.inputs, estimate=None if ref is None else estimates[ref])
        res = g.tick(inputs, tick.now_ns)
        rec = recorded.get(tick.now_ns)
        diff: float | None = None
        where: str | None = None
        if rec is not None:
            mine = _jsonable({"state": res.state.name, "setpoint": res.setpoint})
            diff, where = compare_json(rec.json, mine)
            agree = agree.add(diff, None if where is None else f"tick {tick.now_ns} ns{where}")
        out.append(ReplayedTick(tick.now_ns, res.state.name, res.setpoint, rec, diff, where))
    return out, agree, stopped


# ------------------------------------------------------------------------------------ the replay


@dataclass(frozen=True)
class ReplayResult:
    path: Path
    kind: str  # "mcap" | "realsense"
    resolution: str
    intrinsics: dict[str, Any]
    topics: dict[str, str] | None  # resolved frame topics (MCAP)
    unpaired: tuple[int, int] | None  # colour, depth images without a partner (MCAP)
    stamps: tuple[int, ...]
    results: tuple[PerceptionResult, ...]  # one per frame when a detector ran, else empty
    detections: str  # what produced the boxes: "model <file>", "recorded", "none"
    vehicle_source: dict[str, Any]
    ticks: tuple[ReplayedTick, ...]
    reproduced: dict[str, Agreement | None]
    truncated: RecordingTruncatedError | None
    wall_s: float  # the frame loop: reading, perception, writing the annotated file
    notes: tuple[str, ...]
    annotated: Path | None

    @property
    def stats(self) -> FrameStats:
        return frame_stats(self.stamps)

    @property
    def replay_fps(self) -> float:
        return len(self.stamps) / self.wall_s if self.wall_s > 0 else 0.0


def _frames(src: BaseSource, runner: asyncio.Runner) -> Iterator[RGBDFrame]:
    if isinstance(src, McapSource):
        yield from src.frames_sync()
        return
    it = src.__aiter__()

    async def next_frame() -> RGBDFrame:
        return await it.__anext__()

    try:
        while True:
            try:
                frame = runner.run(next_frame())
            except StopAsyncIteration:
                return
            yield frame
    finally:
        aclose = getattr(it, "aclose", None)
        if aclose is not None:
            runner.run(aclose())


def frame_count_hint(path: str | os.PathLike[str], cfg: Config) -> int | None:
    """Colour messages in the MCAP summary (for a progress bar), or None."""
    try:
        from mcap.reader import SeekingReader

        with open(path, "rb") as f:
            s = SeekingReader(f).get_summary()
        if s is None or s.statistics is None:
            return None
        counts = s.statistics.channel_message_counts
        # raw and compressed colour are one stream twice (image_transport) and one of them is replayed
        per_topic = [sum(counts.get(c.id, 0) for c in s.channels.values() if c.topic == t)
                     for t in (cfg.camera.color_topic, compressed_topic(cfg.camera.color_topic))]
        return max(per_topic) or None
    except Exception:
        return None


def replay(path: str | os.PathLike[str], cfg: Config, detector: BoxDetector | None, *,
           side: SideChannels | None = None, detections: str = "model",
           out: str | os.PathLike[str] | None = None, progress: Callable[[int], None] | None = None,
           max_frames: int | None = None) -> ReplayResult:
    """Replay ``path``. ``detector`` None: frames only (no perception). ``side``: from ``read_side_channels``
    (read here when None and the file is an MCAP). ``out``: write the annotated MCAP there.

    Raises ``RecordingError`` for a file that cannot be replayed at all (not a recording, no camera topics,
    damaged before the first frame); a recording damaged later is replayed up to the damage and the result's
    ``truncated`` says where it stopped.
    """
    p = Path(path)
    src = open_recording(p, cfg.camera)
    notes: list[str] = []
    with asyncio.Runner() as runner:
        try:
            runner.run(src.open())
        except RecordingTruncatedError as err:  # damaged before the first frame: nothing to replay
            raise RecordingError(str(err)) from err
        try:
            if side is None:
                side = read_side_channels(p, cfg) if isinstance(src, McapSource) else SideChannels()
            return _replay_open(p, src, runner, cfg, detector, side, detections, out, progress, max_frames,
                                notes)
        finally:
            runner.run(src.close())


def _vehicle_lookup(side: SideChannels, notes: list[str]
                    ) -> tuple[Callable[[int], VehicleState | None], dict[str, Any]]:
    if side.own_recording:
        rec = side.perception

        def own(t_ns: int) -> VehicleState | None:
            r = rec.get(t_ns)
            return None if r is None else r.vehicle

        n = sum(r.vehicle is not None for r in rec.values())
        return own, {"kind": "recorded", "topic": TOPIC_PERCEPTION, "n": n,
                     "note": "the vehicle state each frame was processed with, as recorded"}
    odo = side.odometry
    if odo is not None and odo.states:
        states = list(odo.states)
        times = [s.t_ns for s in states]

        max_age_ns = round(MAX_POSE_AGE_S * 1e9)

        def px4(t_ns: int) -> VehicleState | None:
            i = bisect.bisect_left(times, t_ns)
            # as the daemon: no pose for a frame more than MAX_POSE_AGE_S after the last odometry before it
            # (live, the stream had stalled; replay must not interpolate across the dropout it cannot see)
            if i < len(times) and times[i] == t_ns:
                return states[i]
            if i == 0:
                return None  # before the first odometry: the daemon has no pose yet
            if t_ns - times[i - 1] > max_age_ns:
                return None
            if 0 < i < len(times) and times[i] - times[i - 1] > max_age_ns:
                return states[i - 1]  # in a dropout the daemon has only the state before it, unchanged
            return interpolate_vehicle_state(states[max(0, i - 1): i + 1], t_ns, max_extrapolate_ns=max_age_ns)

        if odo.image_clock_offset_ns:
            note = ("PX4 timestamps (boot time, us) mapped onto log time by the first odometry message, then onto "
                    "the image stamps (another clock) by the offset between the first image's stamp and log time "
                    f"({odo.image_clock_offset_ns / 1e9:+.6f} s); in all {odo.offset_ns / 1e9:+.6f} s")
        else:
            note = ("PX4 timestamps (boot time, us) mapped onto log time, the clock of the image stamps, by the "
                    f"first odometry message's log time ({odo.offset_ns / 1e9:+.6f} s)")
        notes.append(f"vehicle states: {len(states)} from {odo.topic}; {note}")
        for w in odo.warnings:
            notes.append(f"warning: {odo.topic}: {w}")
        return px4, {"kind": "px4_odometry", "topic": odo.topic, "n": len(states),
                     "time_offset_ns": odo.offset_ns, "note": note, "warnings": list(odo.warnings)}
    notes.append("no vehicle states in the recording: detections only, no NED observation")
    return (lambda _t: None), {"kind": "none", "n": 0,
                               "note": "no vehicle states: detections only, no NED observation"}


def _replay_open(p: Path, src: BaseSource, runner: asyncio.Runner, cfg: Config, detector: BoxDetector | None,
                 side: SideChannels, detections: str, out: str | os.PathLike[str] | None,
                 progress: Callable[[int], None] | None, max_frames: int | None,
                 notes: list[str]) -> ReplayResult:
    vehicle_at, vsource = _vehicle_lookup(side, notes)
    perception = Perception(cfg, detector) if detector is not None else None
    k = src.intrinsics
    intr = {"width_px": k.width_px, "height_px": k.height_px, "fx_px": k.fx_px, "fy_px": k.fy_px,
            "cx_px": k.cx_px, "cy_px": k.cy_px, "distortion": list(k.distortion)}
    writer = AnnotatedWriter(out, cfg.camera.color_topic, cfg.camera.info_topic) if out is not None else None
    stamps: list[int] = []
    results: list[PerceptionResult] = []
    truncated = side.truncated if isinstance(src, McapSource) else None
    ok = False
    t0 = time.perf_counter()
    try:
        frames = _frames(src, runner)
        try:
            for frame in frames:
                if max_frames is not None and len(stamps) >= max_frames:
                    break
                stamps.append(frame.t_ns)
                if perception is not None:
                    res = perception.process(frame, vehicle_at(frame.t_ns))
                    results.append(res)
                    if writer is not None:
                        writer.frame(frame, res.boxes, res.observation, res.accepted, res.estimate,
                                     res.infer_ms, res.localize_ms)
                elif writer is not None:
                    writer.frame(frame, (), None, False, None, 0.0, 0.0)
                if progress is not None:
                    progress(len(stamps))
        except RecordingTruncatedError as err:
            truncated = err
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        wall = time.perf_counter() - t0

        # ---- comparison with what was recorded, guidance
        reproduced: dict[str, Agreement | None] = {"estimates": None, "observations": None, "setpoints": None}
        ticks: list[ReplayedTick] = []
        if side.own_recording and results:
            est, obs = Agreement(), Agreement()
            for r in results:
                rec = side.perception.get(r.t_ns)
                if rec is None:
                    continue
                d, w = compare_json(rec.estimate_json, _jsonable(r.estimate))
                est = est.add(d, None if w is None else f"frame {r.t_ns} ns: estimate{w}")
                d, w = compare_json(rec.observation_json, _jsonable(r.observation))
                obs = obs.add(d, None if w is None else f"frame {r.t_ns} ns: observation{w}")
            reproduced["estimates"], reproduced["observations"] = est, obs
        if side.ticks and results:
            estimates = {r.t_ns: r.estimate for r in results}
            ticks, agree, stopped = replay_guidance(side.ticks, estimates, side.setpoints, cfg.guidance)
            reproduced["setpoints"] = agree
            if stopped:
                notes.append(stopped)
            if writer is not None:
                for t in ticks:
                    writer.setpoint(t.now_ns, t.state, t.setpoint, t.recorded.state if t.recorded else None,
                                    t.recorded.setpoint if t.recorded else None, t.max_abs_diff)
        elif side.ticks:
            notes.append("guidance not replayed: no perception ran")
        if side.own_recording and truncated is None and max_frames is None:
            unseen = len(set(side.perception) - set(stamps))
            if unseen:
                notes.append(f"{unseen} processed frames are not in the recording (record.frame_decimation "
                             "> 1, or the recorder dropped them): estimates cannot be reproduced exactly")
        if isinstance(detector, RecordedBoxes) and detector.missing:
            notes.append(f"{detector.missing} frames had no recorded detections")
        annotated = writer.close() if writer is not None else None
        ok = True
    finally:
        if writer is not None and not ok:
            writer.abort()
    resolved = src.resolved if isinstance(src, McapSource) else None
    return ReplayResult(
        path=p, kind="mcap" if isinstance(src, McapSource) else "realsense",
        resolution=f"{k.width_px}x{k.height_px}", intrinsics=intr,
        topics=None if resolved is None else {"color": resolved.color, "depth": resolved.depth,
                                              "info": resolved.info},
        unpaired=(src.dropped_color, src.dropped_depth) if isinstance(src, McapSource) else None,
        stamps=tuple(stamps), results=tuple(results),
        detections=detections if detector is not None else "none",
        vehicle_source=vsource, ticks=tuple(ticks), reproduced=reproduced, truncated=truncated, wall_s=wall,
        notes=tuple(notes), annotated=annotated)


# ------------------------------------------------------------------------------------ summary, report


def _estimate_json(e: Any) -> dict[str, Any] | None:
    if e is None:
        return None
    d: dict[str, Any] = to_jsonable(e)
    d["yaw_deg"] = math.degrees(e.yaw_rad)
    return d


def summary(r: ReplayResult) -> dict[str, Any]:
    """The summary JSON: the recording's frame report, the perception figures, the reproduction figures."""
    st = r.stats
    res = r.results
    n = len(res)
    det = sum(bool(x.boxes) for x in res)
    obs = sum(x.observation is not None for x in res)
    final = next((x.estimate for x in reversed(res) if x.estimate is not None), None)
    out: dict[str, Any] = {
        "file": str(r.path), "kind": r.kind, "resolution": r.resolution, "intrinsics": r.intrinsics,
        **dataclasses.asdict(st)}
    if r.topics is not None:
        out["topics"] = r.topics
    if r.unpaired is not None:
        out["unpaired_color"], out["unpaired_depth"] = r.unpaired
    out["truncated"] = None if r.truncated is None else {
        "at_byte": r.truncated.valid_bytes, "size_bytes": r.truncated.size_bytes,
        "reason": r.truncated.reason}
    out.update({
        "detections": r.detections,
        "vehicle_source": r.vehicle_source,
        "frames_processed": n,
        "frames_with_detections": det,
        "detection_rate": det / n if n else None,
        "frames_with_observation": obs,
        "observation_rate": obs / n if n else None,
        "mean_infer_ms": float(np.mean([x.infer_ms for x in res])) if n else None,
        "mean_localize_ms": float(np.mean([x.localize_ms for x in res])) if n else None,
        "final_estimate": _estimate_json(final),
        "guidance": None if not r.ticks else {
            "ticks": len(r.ticks), "final_state": r.ticks[-1].state,
            "setpoints": sum(t.setpoint is not None for t in r.ticks)},
        "reproduced": {k: (None if v is None else v.to_json()) for k, v in r.reproduced.items()},
        "replay_fps": r.replay_fps,
        "replay_wall_s": r.wall_s,
        "annotated": None if r.annotated is None else str(r.annotated),
        "notes": list(r.notes),
    })
    plain: dict[str, Any] = to_jsonable(out)
    return plain


# the files ``write_report`` may write in its directory (the plots it has data for, then summary.json)
REPORT_FILES = ("detection_rate.png", "distance.png", "estimate.png", "setpoints.png", "summary.json")


def write_report(r: ReplayResult, out_dir: str | os.PathLike[str],
                 summary_json: dict[str, Any] | None = None) -> list[Path]:
    """PNG plots (detection rate, distance, estimate N/E/D/yaw over time; setpoints when guidance ran) and
    summary.json (``summary_json``, default ``summary(r)``) in ``out_dir``. Returns the files written.
    Raises ``CompanionError`` without matplotlib, or naming the file that cannot be written (disk full)."""
    d = Path(out_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RecordingError(f"{d}: cannot create the report folder: {err.strerror or err}") from err
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise CompanionError("--report needs matplotlib: pip install 'companion[plot]'") from err
    plots = _plots(r, d, plt) if r.stamps else []
    # last, so that a summary.json says the report is whole; atomic: a full disk is one error naming the file,
    # never an empty or half-written summary.json
    summ = write_text_atomic(d / "summary.json",
                             json.dumps(summary_json if summary_json is not None else summary(r), indent=2)
                             + "\n")
    return [summ, *plots]


def _plots(r: ReplayResult, d: Path, plt: Any) -> list[Path]:
    written: list[Path] = []
    t0 = r.stamps[0]
    res = r.results
    t = np.array([(x.t_ns - t0) * 1e-9 for x in res])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # detection rate in a sliding window
        fig, ax = plt.subplots(figsize=(9, 3.5))
        if len(res):
            hit = np.array([bool(x.boxes) for x in res], dtype=float)
            hit_obs = np.array([x.observation is not None for x in res], dtype=float)
            rate, rate_obs = [], []
            for ti in t:
                m = (t > ti - DETECTION_RATE_WINDOW_S) & (t <= ti)
                rate.append(hit[m].mean())
                rate_obs.append(hit_obs[m].mean())
            ax.plot(t, rate, label="frames with a detection")
            ax.plot(t, rate_obs, label="frames with an NED observation", ls="--")
            ax.legend(loc="lower right")
        ax.set(xlabel="time from first frame (s)", ylabel=f"rate ({DETECTION_RATE_WINDOW_S:g} s window)",
               ylim=(-0.05, 1.05), title=f"{r.path.name}: detection rate ({r.detections})")
        ax.grid(alpha=0.3)
        written.append(_save(fig, d / "detection_rate.png", plt))

        fig, ax = plt.subplots(figsize=(9, 3.5))
        td = [ti for ti, x in zip(t, res, strict=True) if x.observation is not None]
        dist = [x.observation.distance_m for x in res if x.observation is not None]
        ax.plot(td, dist, ".", ms=3)
        ax.set(xlabel="time from first frame (s)", ylabel="camera Z to sleeve (m)", title="distance")
        ax.grid(alpha=0.3)
        written.append(_save(fig, d / "distance.png", plt))

        fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
        te = [ti for ti, x in zip(t, res, strict=True) if x.estimate is not None]
        ests = [x.estimate for x in res if x.estimate is not None]
        names = ("N (m)", "E (m)", "D (m)", "yaw (deg, mod 180)")
        for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
            if i < 3:
                ax.plot(te, [e.p_ned_m[i] for e in ests])
                ax.fill_between(te, [e.p_ned_m[i] - e.sigma_p_m[i] for e in ests],
                                [e.p_ned_m[i] + e.sigma_p_m[i] for e in ests], alpha=0.25)
            else:
                ax.plot(te, [math.degrees(e.yaw_rad) for e in ests])
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].set_title("sleeve estimate (NED, one sigma band)")
        axes[-1].set_xlabel("time from first frame (s)")
        written.append(_save(fig, d / "estimate.png", plt))

        if r.ticks:
            fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
            tt = [(x.now_ns - t0) * 1e-9 for x in r.ticks if x.setpoint is not None]
            sps = [x.setpoint for x in r.ticks if x.setpoint is not None]
            tr = [(x.now_ns - t0) * 1e-9 for x in r.ticks if x.recorded and x.recorded.setpoint]
            rsp = [x.recorded.setpoint for x in r.ticks if x.recorded and x.recorded.setpoint]
            for i, (ax, name) in enumerate(zip(axes, ("N (m)", "E (m)", "D (m)", "yaw (deg)"), strict=True)):
                def val(s: Setpoint, i: int = i) -> float:
                    return s.p_ned_m[i] if i < 3 else math.degrees(s.yaw_rad)

                ax.plot(tr, [val(s) for s in rsp if s is not None], lw=3, alpha=0.4, label="recorded")
                ax.plot(tt, [val(s) for s in sps if s is not None], lw=1, label="replayed")
                ax.set_ylabel(name)
                ax.grid(alpha=0.3)
            axes[0].legend(loc="best")
            axes[0].set_title("setpoints")
            axes[-1].set_xlabel("time from first frame (s)")
            written.append(_save(fig, d / "setpoints.png", plt))
    return written


def _save(fig: Any, path: Path, plt: Any) -> Path:
    """Save a plot as ``path`` (PNG) the way ``write_text_atomic`` writes text: to ``path.partial``, renamed
    over ``path``; an OS error (disk full) is one ``CompanionError`` naming ``path``, no partial PNG left."""
    try:
        fig.tight_layout()
        return replace_atomic(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)


def config_json(cfg: Config) -> str:
    """The configuration as the JSON text ``recorded_config`` reads (for the recorder's metadata)."""
    return json.dumps(config_to_dict(cfg), sort_keys=True)
