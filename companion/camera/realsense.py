"""``RealSenseSource``: the live D455 and RealSense recordings (.bag, .db3), one pyrealsense2 code path.

``rs.pipeline`` with an ``rs.config`` that either enables the device (optionally by serial) with colour
bgr8 and depth z16 at the configured size and rate, or plays a file (``enable_device_from_file``, no
repeat, not real time, so no frame is skipped however slow the consumer). Depth is aligned to colour with
``rs.align`` and scaled to metres with the depth scale; intrinsics come from the colour stream profile.

Timestamps: a recording keeps its own frame timestamps (``get_timestamp`` ms -> ns); live frames are stamped
on ``time.monotonic_ns()``, the clock the rest of companion uses, back-dated to the colour frame's own
timestamp when librealsense gives it in the global (host-synchronised) time domain, so that the vehicle pose
an observation is placed with is the pose at capture, not after alignment (``live_capture_ns``).

pyrealsense2 is imported only here, when a source opens.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from companion.camera.base import BaseSource
from companion.config import CameraConfig
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.errors import CameraError, FrameTimeoutError, RecordingError, first_line

__all__ = ["RECORDING_SUFFIXES", "RealSenseSource", "import_pyrealsense2", "live_capture_ns"]

CLOSE_TIMEOUT_S = 2.0  # longest wait for pipeline.stop() when closing
MAX_BACKDATE_S = 0.5  # a live frame older than this by its global timestamp is dropped


def live_capture_ns(mono_now_ns: int, wall_now_ns: int, frame_ts_ms: float, global_domain: bool) -> int | None:
    """A live frame's capture time on the monotonic clock, or None for a frame too old to use.

    ``frame_ts_ms`` in librealsense's global time domain is on the host's wall clock: the frame was taken
    ``wall_now - frame_ts`` ago. Other domains (hardware clock, no metadata) and a negative age (a frame
    from the future: a wall-clock step) give the arrival time ``mono_now_ns``. A frame older than
    ``MAX_BACKDATE_S`` (a backlog, a stalled driver; or a wall-clock step forward, until librealsense's
    clock mapping follows it) is None: stamped "now" it would be placed with a vehicle pose that is not
    the one it was taken from; dropped, frames go stale and guidance holds.
    """
    if not global_domain:
        return mono_now_ns
    age_ns = wall_now_ns - round(frame_ts_ms * 1e6)
    if age_ns < 0:
        return mono_now_ns
    if age_ns <= MAX_BACKDATE_S * 1e9:
        return mono_now_ns - age_ns
    return None

log = logging.getLogger(__name__)
RECORDING_SUFFIXES = (".bag", ".db3")


def import_pyrealsense2() -> Any:
    """The pyrealsense2 module, or CameraError saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        if "libusb" in str(err):
            raise CameraError(f"pyrealsense2 cannot load libusb ({err}): "
                              "apt-get install libusb-1.0-0") from err
        raise CameraError("pyrealsense2 is not installed: pip install 'companion[realsense]'") from err
    return rs


class RealSenseSource(BaseSource):
    """Live D455 (``path`` None) or playback of ``path``. ``frame_timeout_s``: longest wait for a frameset."""

    def __init__(self, *, path: str | Path | None = None, serial: str | None = None, width_px: int = 848,
                 height_px: int = 480, fps: int = 30, frame_timeout_s: float = 1.0) -> None:
        super().__init__()
        self.path = Path(path) if path is not None else None
        self.serial = serial
        self.width_px, self.height_px, self.fps = int(width_px), int(height_px), int(fps)
        self.frame_timeout_s = float(frame_timeout_s)
        self.depth_scale_m: float | None = None
        self._rs: Any = None
        self._pipeline: Any = None
        self._playback: Any = None
        self._align: Any = None
        self._emitted_key: tuple[int, float] | None = None
        self._pending: tuple[Any, tuple[int, float], float] | None = None  # (frameset, key, |dt| ms)
        self._match_ms = 0.25 * 1000.0 / max(1, self.fps)
        self.stale_dropped = 0  # live frames dropped as too old (``live_capture_ns``)

    @staticmethod
    def from_config(cfg: CameraConfig, path: str | Path | None = None) -> RealSenseSource:
        return RealSenseSource(path=path, serial=cfg.serial, width_px=cfg.width_px, height_px=cfg.height_px,
                               fps=cfg.fps, frame_timeout_s=cfg.frame_timeout_s)

    @property
    def description(self) -> str:
        if self.path is not None:
            return str(self.path)
        return f"RealSense {self.serial}" if self.serial else "RealSense (first device)"

    # ------------------------------------------------------------------------------------------ open

    async def _open(self) -> CameraIntrinsics:
        return await asyncio.to_thread(self._open_sync)

    def _open_sync(self) -> CameraIntrinsics:
        if self.path is not None:
            if not self.path.exists():
                raise RecordingError(f"{self.path}: no such file")
            if not self.path.is_file():
                raise RecordingError(f"{self.path}: not a file")
        rs = self._rs = import_pyrealsense2()
        if self.path is None:
            self._check_device_present(rs)
        pipeline = rs.pipeline()
        config = rs.config()
        try:
            if self.path is not None:
                config.enable_device_from_file(str(self.path), repeat_playback=False)
                config.enable_stream(rs.stream.depth)  # whatever size and format were recorded
                config.enable_stream(rs.stream.color)
            else:
                if self.serial:
                    config.enable_device(self.serial)
                config.enable_stream(rs.stream.depth, self.width_px, self.height_px, rs.format.z16, self.fps)
                config.enable_stream(rs.stream.color, self.width_px, self.height_px, rs.format.bgr8, self.fps)
            if self.path is not None:
                # Real time off *before* start: otherwise the first frames play in real time and are lost.
                resolved = config.resolve(rs.pipeline_wrapper(pipeline))
                resolved.get_device().as_playback().set_real_time(False)
            profile = pipeline.start(config)
        except RuntimeError as err:
            raise self._start_error(err) from err
        try:
            device = profile.get_device()
            if self.path is not None:
                self._playback = device.as_playback()
                self._playback.set_real_time(False)
            self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
            vp = profile.get_stream(rs.stream.color).as_video_stream_profile()
            ri = vp.get_intrinsics()
            coeffs = tuple(float(c) for c in ri.coeffs)
            K = CameraIntrinsics(int(ri.width), int(ri.height), float(ri.fx), float(ri.fy), float(ri.ppx),
                                 float(ri.ppy), coeffs if any(c != 0.0 for c in coeffs) else ())
        except (RuntimeError, ValueError) as err:
            pipeline.stop()
            raise CameraError(f"{self.description}: unusable streams: {err}") from err
        self._pipeline = pipeline
        self._align = rs.align(rs.stream.color)
        log.info("%s: colour %dx%d %s, depth scale %.6g m, intrinsics model %s", self.description,
                 K.width_px, K.height_px, vp.format(), self.depth_scale_m, ri.model)
        return K

    def _check_device_present(self, rs: Any) -> None:
        """Fail at once when no (matching) device is plugged in; pipeline.start would wait 15 s first."""
        try:
            serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        except RuntimeError as err:
            raise CameraError(f"cannot list RealSense devices: {err}") from err
        if not serials:
            raise CameraError("no RealSense device connected (check the USB 3 cable and the udev rule)")
        if self.serial and self.serial not in serials:
            raise CameraError(f"no RealSense device with serial {self.serial} connected "
                              f"(connected: {', '.join(serials)})")

    def _start_error(self, err: RuntimeError) -> CameraError:
        msg = first_line(err)
        if self.path is not None:
            return RecordingError(f"{self.path}: not a playable RealSense recording with colour and depth "
                                  f"({msg})")
        if "no device" in msg.lower():
            which = f" with serial {self.serial}" if self.serial else ""
            return CameraError(f"no RealSense device{which} connected ({msg})")
        return CameraError(f"{self.description}: cannot start colour+depth {self.width_px}x{self.height_px} "
                           f"@ {self.fps} fps ({msg})")

    async def _close(self) -> None:
        if self._pipeline is not None:
            pipeline, self._pipeline = self._pipeline, None
            try:  # a wedged driver (after a USB fault) must not hold up the daemon's shutdown
                await asyncio.wait_for(asyncio.to_thread(_stop_quietly, pipeline), CLOSE_TIMEOUT_S)
            except TimeoutError:
                log.warning("%s: the pipeline did not stop within %g s; left to its thread", self.description,
                            CLOSE_TIMEOUT_S)

    # ---------------------------------------------------------------------------------------- frames

    def _ended(self) -> bool:
        pb = self._playback
        return pb is not None and pb.current_status() == self._rs.playback_status.stopped

    def next_frame_sync(self, seq: int) -> RGBDFrame | None:
        """The next aligned frame; None at the end of a recording; FrameTimeoutError if none comes in time.

        The pipeline's syncer may hand out a colour image twice (with the previous and then the matching
        depth): each colour image is emitted once, live at once, in playback with the depth nearest to it.
        """
        if self._pipeline is None:
            raise CameraError(f"{self.description}: not open")
        deadline = time.monotonic() + self.frame_timeout_s
        while True:
            slice_ms = 100 if self._playback is not None else max(1, int(self.frame_timeout_s * 1000))
            try:
                ok, frames = self._pipeline.try_wait_for_frames(slice_ms)
            except RuntimeError as err:
                raise CameraError(f"{self.description}: frame wait failed: {err}") from err
            if ok:
                chosen = self._choose(frames)
                t_ns = None if chosen is None else self._capture_ns(chosen)
                if chosen is not None and t_ns is not None:
                    return self._aligned_frame(chosen, seq, t_ns)
            elif self._ended():
                if self._pending is not None:
                    chosen, self._pending = self._pending[0], None
                    return self._aligned_frame(chosen, seq, self._recorded_ns(chosen))
                return None
            if time.monotonic() >= deadline:
                if self._ended():
                    continue  # hand out the pending frame, then end
                raise FrameTimeoutError(f"{self.description}: no colour+depth frame within "
                                        f"{self.frame_timeout_s:g} s (camera.frame_timeout_s)")

    @staticmethod
    def _recorded_ns(frames: Any) -> int:
        """A played-back frameset's time: its recorded stamp."""
        return round(frames.get_color_frame().get_timestamp() * 1e6)

    def _capture_ns(self, frames: Any) -> int | None:
        """The frameset's time: in playback its recorded stamp; live ``live_capture_ns``, None (dropped,
        logged: the first, then every 100th) for a frame too old to use."""
        if self._playback is not None:
            return self._recorded_ns(frames)
        color = frames.get_color_frame()
        global_domain = color.get_frame_timestamp_domain() == self._rs.timestamp_domain.global_time
        wall_ns = time.time_ns()
        t_ns = live_capture_ns(time.monotonic_ns(), wall_ns, float(color.get_timestamp()), global_domain)
        if t_ns is None:
            self.stale_dropped += 1
            if self.stale_dropped % 100 == 1:
                log.warning("%s: a frame %.2f s old by its timestamp dropped (over %g s; %d so far)",
                            self.description, wall_ns / 1e9 - float(color.get_timestamp()) / 1e3,
                            MAX_BACKDATE_S, self.stale_dropped)
        return t_ns

    def _choose(self, frames: Any) -> Any:
        """The frameset to emit now (or None), given a new one from the pipeline."""
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return None
        key = (int(color.get_frame_number()), float(color.get_timestamp()))
        if key == self._emitted_key:
            return None
        if self._playback is None:
            self._emitted_key = key
            return frames
        frames.keep()
        dt_ms = abs(float(color.get_timestamp()) - float(depth.get_timestamp()))
        pending = self._pending
        if dt_ms <= self._match_ms:
            self._pending = None
            self._emitted_key = key
            return frames
        if pending is not None and pending[1] == key:
            if dt_ms < pending[2]:
                self._pending = (frames, key, dt_ms)
            return None
        self._pending = (frames, key, dt_ms)
        if pending is not None:
            self._emitted_key = pending[1]
            return pending[0]
        return None

    def _aligned_frame(self, frames: Any, seq: int, t_ns: int) -> RGBDFrame:
        aligned = self._align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise CameraError(f"{self.description}: alignment lost the colour or depth image")
        return self._to_frame(self._rs, color, depth, seq, t_ns)

    def _to_frame(self, rs: Any, color: Any, depth: Any, seq: int, t_ns: int) -> RGBDFrame:
        K = self.intrinsics
        c = np.asanyarray(color.get_data())
        fmt = color.get_profile().format()
        if fmt == rs.format.bgr8:
            bgr = np.array(c, dtype=np.uint8)
        elif fmt == rs.format.rgb8:
            bgr = np.ascontiguousarray(c[..., ::-1], dtype=np.uint8)
        elif fmt == rs.format.bgra8:
            bgr = np.ascontiguousarray(c[..., :3], dtype=np.uint8)
        elif fmt == rs.format.rgba8:
            bgr = np.ascontiguousarray(c[..., 2::-1], dtype=np.uint8)
        elif fmt == rs.format.yuyv:
            yuyv = np.asarray(c, dtype=np.uint8).reshape(K.height_px, K.width_px, 2)
            bgr = np.asarray(cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV), dtype=np.uint8)
        else:
            raise CameraError(f"{self.description}: unsupported colour format {fmt} (supported: bgr8, rgb8, "
                              "bgra8, rgba8, yuyv)")
        d = np.asanyarray(depth.get_data())
        if d.shape != (K.height_px, K.width_px) or bgr.shape[:2] != d.shape:
            raise CameraError(f"{self.description}: aligned depth {d.shape[1]}x{d.shape[0]} does not match "
                              f"colour {bgr.shape[1]}x{bgr.shape[0]} / intrinsics {K.width_px}x{K.height_px}")
        depth_m = d.astype(np.float32) * np.float32(self.depth_scale_m or 0.001)
        return RGBDFrame(bgr, depth_m.astype(np.float32, copy=False), K, int(t_ns), seq)

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        seq = 0
        while not self._closed:
            frame = await asyncio.to_thread(self.next_frame_sync, seq)
            if frame is None:
                return
            yield frame
            seq += 1


def _stop_quietly(pipeline: Any) -> None:
    try:
        pipeline.stop()
    except RuntimeError as err:  # already stopped (end of a recording) or device gone
        log.debug("pipeline.stop: %s", err)
