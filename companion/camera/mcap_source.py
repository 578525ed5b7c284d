"""``McapSource``: RGB-D frames from an MCAP recording of ROS 2 image topics (no ROS install needed).

Colour: ``sensor_msgs/msg/Image`` (rgb8, bgr8) or ``sensor_msgs/msg/CompressedImage`` (JPEG, PNG; the colour
topic itself or ``<colour topic>/compressed``). Depth: ``Image`` 16UC1 (mm) or 32FC1 (m), aligned to colour.
Intrinsics: ``sensor_msgs/msg/CameraInfo``. Schemas come from the file. Colour and depth are paired by header
stamp: each colour image takes the nearest depth image within ``pair_tolerance_ns``; the rest are dropped and
counted.

The file is read front to back (one pass per iteration), so a truncated file (a recorder that died, a copy
that stopped) yields every frame up to the damage and then raises ``RecordingTruncatedError`` saying at which
byte the valid data ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from companion.camera import ros_msgs
from companion.camera.base import BaseSource
from companion.camera.mcap_writer import FrameTopics, compressed_topic
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.errors import RecordingError

__all__ = ["MCAP_MAGIC", "McapSource", "RecordingTruncatedError", "StampPairer", "check_mcap_file",
           "list_topics"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
T = TypeVar("T")
U = TypeVar("U")


class RecordingTruncatedError(RecordingError):
    """The recording ends (or is damaged) at ``valid_bytes`` of ``size_bytes``; what came before was read."""

    def __init__(self, path: Path, valid_bytes: int, size_bytes: int, reason: str,
                 frames_read: int = 0) -> None:
        self.path = path
        self.valid_bytes = valid_bytes
        self.size_bytes = size_bytes
        self.reason = reason
        self.frames_read = frames_read
        super().__init__(f"{path}: truncated at byte {valid_bytes} of {size_bytes} ({reason}); "
                         f"{frames_read} frames read before it")


def read_file_head(path: str | os.PathLike[str], n: int) -> tuple[Path, bytes]:
    """The first ``n`` bytes of a recording file; ``RecordingError`` (one line) if it is missing or unreadable."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if not p.is_file():
        raise RecordingError(f"{p}: not a file")
    try:
        with open(p, "rb") as f:
            return p, f.read(n)
    except OSError as err:
        raise RecordingError(f"{p}: cannot read: {err.strerror or err}") from err


def check_mcap_file(path: str | os.PathLike[str]) -> Path:
    """Raise ``RecordingError`` unless ``path`` is a readable file that starts with the MCAP magic."""
    p, head = read_file_head(path, len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        what = "empty" if not head else f"starts with {head[:8]!r}"
        raise RecordingError(f"{p}: not an MCAP file ({what})")
    return p


# ------------------------------------------------------------------------------------ record stream

@dataclass(frozen=True)
class _Msg:
    channel: Channel
    schema: Schema | None
    message: Message


def _iter_messages(path: Path, on_channel: Callable[[Channel, Schema | None], None] | None = None
                   ) -> Iterator[_Msg]:
    """Every message in file order; raises RecordingTruncatedError where the file stops making sense."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        reader = StreamReader(f, skip_magic=False, emit_chunks=True)
        records = iter(reader.records)
        good = len(MCAP_MAGIC)
        data_end = False

        def handle(rec: Any) -> Iterator[_Msg]:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
                if on_channel is not None:
                    on_channel(rec, schemas.get(rec.schema_id))
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    raise RecordingError(f"{path}: message on unknown channel id {rec.channel_id} "
                                         f"near byte {good}")
                yield _Msg(ch, schemas.get(ch.schema_id), rec)

        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except Exception as err:
                if data_end:
                    reason = "summary section cut off; all messages were read"
                elif f.tell() >= size:
                    reason = "file ends inside a record"
                else:
                    reason = f"unreadable record: {type(err).__name__}: {err}"
                raise RecordingTruncatedError(path, good, size, reason) from err
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as err:
                    raise RecordingTruncatedError(path, good, size, f"damaged chunk: {err}") from err
                for r in inner:
                    yield from handle(r)
            else:
                if isinstance(rec, DataEnd):
                    data_end = True
                yield from handle(rec)
                if isinstance(rec, Footer):
                    return
            good = f.tell()


def list_topics(path: str | os.PathLike[str]) -> dict[str, str]:
    """``{topic: schema name}`` of every channel (from the summary, or by reading the file if it has none;
    of a truncated file, the channels before the damage)."""
    return _scan_topics(check_mcap_file(path))[0]


def _joined(types: dict[str, set[str]]) -> dict[str, str]:
    """``{topic: schema name}``; a topic on channels of several types gets them all, ", "-joined."""
    return {t: ", ".join(sorted(names)) for t, names in types.items()}


def _scan_topics(p: Path) -> tuple[dict[str, str], RecordingTruncatedError | None]:
    from mcap.reader import SeekingReader

    types: dict[str, set[str]] = {}
    try:
        with open(p, "rb") as f:
            summary = SeekingReader(f).get_summary()
        if summary is not None and summary.channels:
            for c in summary.channels.values():
                name = summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else ""
                types.setdefault(c.topic, set()).add(name)
            return _joined(types), None
    except Exception:  # no usable summary (e.g. truncated): read the channels instead
        types.clear()

    def on_channel(ch: Channel, schema: Schema | None) -> None:
        types.setdefault(ch.topic, set()).add(schema.name if schema is not None else "")

    try:
        for _ in _iter_messages(p, on_channel):
            pass
    except RecordingTruncatedError as err:
        return _joined(types), err
    return _joined(types), None


# -------------------------------------------------------------------------------------------- pairing

class StampPairer(Generic[T, U]):
    """Pairs two stamped streams (colour ``T``, depth ``U``): each colour takes the nearest depth within
    ``tolerance_ns``, never reusing a depth, in stamp order. Streams must be (roughly) increasing; a colour
    stamped at or before the last colour (the same frame written twice, or one out of order) is dropped, so
    that no frame reaches the tracker twice as if it were two observations.

    ``push_color``/``push_depth`` return the pairs that became certain; ``flush`` the rest at the end.
    A colour is decided only once no nearer depth can still arrive (a depth at or after its stamp was seen,
    or beyond its tolerance window when none matched yet), or at flush. ``dropped_color`` and
    ``dropped_depth`` count what found no partner.
    """

    def __init__(self, tolerance_ns: int, max_pending: int = 64) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self.max_pending = max_pending
        self._color: deque[tuple[int, T]] = deque()
        self._depth: deque[tuple[int, U]] = deque()
        self._last_depth_ns: int | None = None
        self._last_color_ns: int | None = None
        self.dropped_color = 0
        self.dropped_depth = 0

    def push_color(self, t_ns: int, item: T) -> list[tuple[int, T, int, U]]:
        if self._last_color_ns is not None and t_ns <= self._last_color_ns:
            self.dropped_color += 1
            return []
        self._last_color_ns = t_ns
        self._color.append((t_ns, item))
        if len(self._color) > self.max_pending:
            self._color.popleft()
            self.dropped_color += 1
        return self._drain(final=False)

    def push_depth(self, t_ns: int, item: U) -> list[tuple[int, T, int, U]]:
        self._depth.append((t_ns, item))
        self._last_depth_ns = t_ns if self._last_depth_ns is None else max(self._last_depth_ns, t_ns)
        if len(self._depth) > self.max_pending:
            self._depth.popleft()
            self.dropped_depth += 1
        return self._drain(final=False)

    def flush(self) -> list[tuple[int, T, int, U]]:
        out = self._drain(final=True)
        self.dropped_depth += len(self._depth)
        self._depth.clear()
        return out

    def _drain(self, final: bool) -> list[tuple[int, T, int, U]]:
        out: list[tuple[int, T, int, U]] = []
        tol = self.tolerance_ns
        while self._color:
            tc, c = self._color[0]
            while self._depth and self._depth[0][0] < tc - tol:
                self._depth.popleft()  # too old for this colour and every later one
                self.dropped_depth += 1
            best = None
            for i, (td, _) in enumerate(self._depth):
                if td > tc + tol:
                    break
                if best is None or abs(td - tc) < abs(self._depth[best][0] - tc):
                    best = i
            if not final:
                last = self._last_depth_ns
                if last is None or (best is None and last <= tc + tol) or (best is not None and last < tc):
                    break  # a (nearer) depth within tolerance may still come
            self._color.popleft()
            if best is None:
                self.dropped_color += 1
                continue
            for _ in range(best):
                self._depth.popleft()
                self.dropped_depth += 1
            td, d = self._depth.popleft()
            out.append((tc, c, td, d))
        return out


# --------------------------------------------------------------------------------------------- source

@dataclass(frozen=True)
class _Resolved:
    color: str
    color_compressed: bool
    depth: str
    info: str


def _resolve_topics(path: Path, topics: FrameTopics, present: dict[str, str]) -> _Resolved:
    listing = ", ".join(f"{t} ({s})" for t, s in sorted(present.items())) or "none"
    color = topics.color
    if color not in present and compressed_topic(color) in present:
        color = compressed_topic(color)
    missing = [t for t, ok in ((topics.color, color in present), (topics.depth, topics.depth in present),
                               (topics.info, topics.info in present)) if not ok]
    if missing:
        raise RecordingError(f"{path}: missing topic{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                             f"(topics in the file: {listing})")
    for t in (color, topics.depth, topics.info):
        if ", " in present[t]:
            raise RecordingError(f"{path}: topic {t} has several message types ({present[t]}); a camera topic "
                                 "must carry one")
    cs = present[color]
    if cs not in (ros_msgs.IMAGE, ros_msgs.COMPRESSED_IMAGE):
        raise RecordingError(f"{path}: topic {color} has type {cs!r}, expected {ros_msgs.IMAGE} "
                             f"or {ros_msgs.COMPRESSED_IMAGE}")
    if present[topics.depth] != ros_msgs.IMAGE:
        raise RecordingError(f"{path}: topic {topics.depth} has type {present[topics.depth]!r}, "
                             f"expected {ros_msgs.IMAGE}")
    if present[topics.info] != ros_msgs.CAMERA_INFO:
        raise RecordingError(f"{path}: topic {topics.info} has type {present[topics.info]!r}, "
                             f"expected {ros_msgs.CAMERA_INFO}")
    return _Resolved(color, cs == ros_msgs.COMPRESSED_IMAGE, topics.depth, topics.info)


def _frame_id(msg: Any) -> str:
    """A decoded message's ``header.frame_id`` ("" where it has none)."""
    fid = getattr(getattr(msg, "header", None), "frame_id", "")
    return fid if isinstance(fid, str) else ""


class McapSource(BaseSource):
    """Frames from an MCAP file. ``rate``: None = as fast as read; 1.0 = the recording's own pace."""

    def __init__(self, path: str | os.PathLike[str], topics: FrameTopics | None = None, *,
                 pair_tolerance_ns: int = 15_000_000, rate: float | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.topics = topics or FrameTopics()
        self.pair_tolerance_ns = int(pair_tolerance_ns)
        if rate is not None and rate <= 0:
            raise RecordingError(f"{self.path}: replay rate must be positive, got {rate}")
        self.rate = rate
        self.resolved: _Resolved | None = None
        self.dropped_color = 0
        self.dropped_depth = 0
        self.frames_read = 0
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        from mcap_ros2.decoder import DecoderFactory

        self._factory = DecoderFactory()

    # ------------------------------------------------------------------------------------- decoding

    def _decode(self, m: _Msg) -> Any:
        dec = self._decoders.get(m.channel.id)
        if dec is None:
            if m.channel.message_encoding != "cdr":
                raise RecordingError(f"{self.path}: topic {m.channel.topic}: unsupported message encoding "
                                     f"{m.channel.message_encoding!r} (expected cdr)")
            try:
                # the vendored rosidl parser prints its own line to stderr before raising: our error says it
                with contextlib.redirect_stderr(io.StringIO()):
                    found = self._factory.decoder_for(m.channel.message_encoding, m.schema)
            except Exception as err:
                raise RecordingError(f"{self.path}: topic {m.channel.topic}: cannot parse its schema: "
                                     f"{err}") from err
            if found is None:
                enc = m.schema.encoding if m.schema is not None else "none"
                raise RecordingError(f"{self.path}: topic {m.channel.topic}: unsupported schema encoding "
                                     f"{enc!r} (expected ros2msg)")
            self._decoders[m.channel.id] = dec = found
        try:
            return dec(m.message.data)
        except Exception as err:
            raise RecordingError(f"{self.path}: topic {m.channel.topic}: message at log time "
                                 f"{m.message.log_time} ns cannot be decoded: {err}") from err

    def _color(self, msg: Any, r: _Resolved) -> Any:
        where = f"{self.path}: topic {r.color}"
        if r.color_compressed:
            return ros_msgs.color_from_compressed(msg, where)
        return ros_msgs.color_from_image(msg, where)

    def _frame(self, r: _Resolved, cmsg: Any, dmsg: Any, info: CameraIntrinsics, seq: int) -> RGBDFrame:
        color = self._color(cmsg, r)
        depth = ros_msgs.depth_from_image(dmsg, f"{self.path}: topic {r.depth}")
        t_ns = ros_msgs.stamp_ns(cmsg, f"{self.path}: topic {r.color}")
        c_id, d_id = _frame_id(cmsg), _frame_id(dmsg)
        if c_id and d_id and c_id != d_id:  # aligned depth carries the colour camera's frame
            raise RecordingError(
                f"{self.path}: depth ({r.depth}) is in frame {d_id!r}, colour ({r.color}) in {c_id!r}: the depth "
                "is not aligned to colour (record the aligned depth topic, e.g. "
                "/camera/camera/aligned_depth_to_color/image_raw)")
        ch, cw = color.shape[:2]
        dh, dw = depth.shape
        if (cw, ch) != (dw, dh) or (cw, ch) != (info.width_px, info.height_px):
            raise RecordingError(
                f"{self.path}: resolutions differ at stamp {t_ns} ns: colour {cw}x{ch} "
                f"({r.color}), depth {dw}x{dh} ({r.depth}), camera info {info.width_px}x{info.height_px} "
                f"({r.info})")
        return RGBDFrame(color, depth, info, t_ns, seq)

    # ------------------------------------------------------------------------------------------ open

    async def _open(self) -> CameraIntrinsics:
        return await asyncio.to_thread(self._open_sync)

    def _open_sync(self) -> CameraIntrinsics:
        """Check the file, the topics and the first frame; return the first camera info's intrinsics."""
        check_mcap_file(self.path)
        present, cut = _scan_topics(self.path)
        try:
            r = _resolve_topics(self.path, self.topics, present)
        except RecordingError as err:
            if cut is None:
                raise
            raise RecordingTruncatedError(cut.path, cut.valid_bytes, cut.size_bytes,
                                          f"{cut.reason}, before the camera topics appeared") from err
        self.resolved = r
        # Decode the first message of each topic, so encodings and sizes fail here, not mid-flight.
        first: dict[str, Any] = {}
        try:
            for m in _iter_messages(self.path):
                if m.channel.topic in (r.color, r.depth, r.info) and m.channel.topic not in first:
                    first[m.channel.topic] = self._decode(m)
                    if len(first) == 3:
                        break
        except RecordingTruncatedError as err:
            raise RecordingTruncatedError(err.path, err.valid_bytes, err.size_bytes,
                                          f"{err.reason}, before a first frame") from err
        for t in (r.color, r.depth, r.info):
            if t not in first:
                raise RecordingError(f"{self.path}: topic {t} has no messages")
        info = ros_msgs.intrinsics_from_camera_info(first[r.info], f"{self.path}: topic {r.info}")
        ros_msgs.stamp_ns(first[r.depth], f"{self.path}: topic {r.depth}")  # a depth without a header
        self._frame(r, first[r.color], first[r.depth], info, 0)
        return info

    # -------------------------------------------------------------------------------------- frames

    def frames_sync(self) -> Iterator[RGBDFrame]:
        """The frames, synchronously (no pacing). Raises RecordingTruncatedError after the last good frame."""
        first_info = self._intrinsics
        if self.resolved is None or first_info is None:
            self._intrinsics = first_info = self._open_sync()
        r = self.resolved
        assert r is not None  # set by _open_sync
        pairer: StampPairer[Any, Any] = StampPairer(self.pair_tolerance_ns)
        # frames before the first CameraInfo message get its intrinsics (read at open): none waits or is lost
        info: CameraIntrinsics = first_info
        seq = 0
        self.frames_read = 0

        def emit(pairs: list[tuple[int, Any, int, Any]]) -> Iterator[RGBDFrame]:
            nonlocal seq
            for _tc, cmsg, _td, dmsg in pairs:
                yield self._frame(r, cmsg, dmsg, info, seq)
                seq += 1
                self.frames_read = seq

        where_info = f"{self.path}: topic {r.info}"
        first_stamp: dict[str, int] = {}  # topic -> first header stamp, for the error when nothing pairs
        counts = {r.color: 0, r.depth: 0}
        try:
            for m in _iter_messages(self.path):
                topic = m.channel.topic
                if topic == r.info:
                    info = ros_msgs.intrinsics_from_camera_info(self._decode(m), where_info)
                elif topic == r.color or topic == r.depth:
                    msg = self._decode(m)
                    t = ros_msgs.stamp_ns(msg, f"{self.path}: topic {topic}")
                    first_stamp.setdefault(topic, t)
                    counts[topic] += 1
                    pushed = pairer.push_color(t, msg) if topic == r.color else pairer.push_depth(t, msg)
                    yield from emit(pushed)
                self.dropped_color, self.dropped_depth = pairer.dropped_color, pairer.dropped_depth
        except RecordingTruncatedError as err:
            yield from emit(pairer.flush())
            self.dropped_color, self.dropped_depth = pairer.dropped_color, pairer.dropped_depth
            raise RecordingTruncatedError(err.path, err.valid_bytes, err.size_bytes, err.reason, seq) from err
        yield from emit(pairer.flush())
        self.dropped_color, self.dropped_depth = pairer.dropped_color, pairer.dropped_depth
        if seq == 0:
            c0, d0 = first_stamp.get(r.color), first_stamp.get(r.depth)
            off = ("" if c0 is None or d0 is None
                   else f"; the first depth stamp is {(d0 - c0) / 1e9:+.3f} s from the first colour stamp")
            raise RecordingError(
                f"{self.path}: no frames: none of the {counts[r.color]} colour images ({r.color}) has a depth "
                f"image ({r.depth}, {counts[r.depth]} images) within the pairing tolerance of "
                f"{self.pair_tolerance_ns / 1e6:g} ms of its header stamp{off}")

    async def _frames(self) -> AsyncIterator[RGBDFrame]:
        it = self.frames_sync()
        sentinel = object()
        loop = asyncio.get_running_loop()
        t0_wall: float | None = None
        t0_ns = 0
        try:
            while True:
                frame = await asyncio.to_thread(next, it, sentinel)
                if frame is sentinel:
                    return
                assert isinstance(frame, RGBDFrame)
                if self.rate is not None:
                    if t0_wall is None:
                        t0_wall, t0_ns = loop.time(), frame.t_ns
                    due = t0_wall + (frame.t_ns - t0_ns) * 1e-9 / self.rate
                    delay = due - loop.time()
                    if delay > 0:
                        await asyncio.sleep(delay)
                yield frame
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                # cancelled mid-read, the worker thread is still inside next(it): "generator already
                # executing"; the generator ends when that read returns
                with contextlib.suppress(ValueError):
                    close()

