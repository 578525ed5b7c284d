"""Write MCAP recordings that ``McapSource`` (and Foxglove, ``ros2 bag``) read back.

Camera frames go out as ROS 2 ``sensor_msgs/msg/Image`` / ``CompressedImage`` + ``CameraInfo`` (CDR, ros2msg
schemas) on the configured topics. Any other channel can be added with ``write_json`` (JSON messages with a
JSON schema: vehicle states, detections, setpoints), ``write_ros2`` (any ros2msg type) or the raw ``write``.

Writing is atomic: everything goes to ``OUT.partial``; ``close()`` finishes the file (summary, footer),
flushes it to disk and renames it to ``OUT``. A write that fails (disk full, read-only) is one
``RecordingError`` naming ``OUT``; ``OUT`` (an older file included) is left as it was, and what was written
before the failure stays in ``OUT.partial`` (a flight's recording is worth keeping: MCAP readers read such a
file up to the damage, and ``companion replay`` says what it kept).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as _McapWriter

from companion import __version__
from companion.camera import ros_msgs
from companion.config import CameraConfig
from companion.domain import RGBDFrame
from companion.errors import RecordingError
from companion.outputs import keep_mode, rename_target, writes_in_place

__all__ = ["FrameTopics", "McapWriter", "compressed_topic", "to_jsonable"]

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class FrameTopics:
    """Where camera frames live in a recording (defaults: the RealSense ROS 2 wrapper's names)."""

    color: str = "/camera/camera/color/image_raw"
    depth: str = "/camera/camera/aligned_depth_to_color/image_raw"
    info: str = "/camera/camera/color/camera_info"

    @staticmethod
    def from_config(cfg: CameraConfig) -> FrameTopics:
        return FrameTopics(cfg.color_topic, cfg.depth_topic, cfg.info_topic)


def to_jsonable(value: Any) -> Any:
    """Plain JSON values from dataclasses, enums, tuples, numpy scalars/arrays (non-finite floats -> None)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return to_jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class McapWriter:
    """An MCAP file being written. Use as a context manager or call ``close()``.

    ``path``: the final file name; data goes to ``path + '.partial'`` until ``close()``.
    ``compression``: "zstd" (default), "lz4" or "none".
    ``keep_partial``: after a failed write the .partial file keeps what came before (a flight recording); False
    when the caller discards it (``abort()``), so that the error does not name a file that will be gone.
    """

    def __init__(self, path: str | os.PathLike[str], *, compression: str = "zstd",
                 chunk_size: int = 4 * 1024 * 1024, overwrite: bool = True, keep_partial: bool = True) -> None:
        self.path = Path(path)
        self.keep_partial = keep_partial
        # /dev/null and the like are written in place; a symlink's target is what the rename replaces
        self._in_place = writes_in_place(self.path)
        target = rename_target(self.path)
        self._target = target
        self.partial_path = self.path if self._in_place else target.with_name(target.name + ".partial")
        if not overwrite and self.path.exists():
            raise RecordingError(f"{self.path}: already exists")
        try:
            comp = _COMPRESSION[compression]
        except KeyError:
            raise RecordingError(f"unknown MCAP compression {compression!r} "
                                 "(expected zstd, lz4 or none)") from None
        try:
            self._file: IO[bytes] = open(self.partial_path, "wb")  # noqa: SIM115 - closed in close()/abort()
        except OSError as err:
            raise RecordingError(f"{self.partial_path}: cannot create: {err.strerror or err}") from err
        self._closed = False
        self._error: RecordingError | None = None  # the write that failed (the .partial keeps what came before)
        self._writer = _McapWriter(self._file, chunk_size=chunk_size, compression=comp)
        with self._writing():
            self._writer.start(profile="ros2", library=f"companion {__version__}")
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, int]] = {}  # topic -> (channel id, schema id)
        self._sequence: dict[str, int] = {}
        self.messages_written = 0

    @contextlib.contextmanager
    def _writing(self, what: str = "cannot write the recording") -> Iterator[None]:
        """An OS error in the block (disk full, read-only) ends the recording: the file is closed without a
        second error, the .partial kept (what was written before), and one ``RecordingError`` naming the file
        raised (and kept, so ``close()`` says it again instead of pretending that ``OUT`` was written)."""
        try:
            yield
        except OSError as err:
            self._closed = True
            with contextlib.suppress(OSError):  # closing flushes what is buffered: the same error again
                self._file.close()
            kept = ("written in place" if self._in_place
                    else f"not written; what was recorded before is in {self.partial_path.name}"
                    if self.keep_partial else "not written")
            self._error = RecordingError(f"{self.path}: {what}: {err.strerror or err} ({kept})")
            raise self._error from err

    @property
    def failed(self) -> bool:
        """A write failed: ``OUT`` was not written (what was recorded before is in the .partial file)."""
        return self._error is not None

    # -------------------------------------------------------------------------------- generic channels

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[key] = sid
        return sid

    def write(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes | str,
              message_encoding: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Write one encoded message. The channel is created on first use; a topic keeps its schema."""
        self._check_open()
        sd = schema_data.encode() if isinstance(schema_data, str) else bytes(schema_data)
        with self._writing():
            sid = self._schema_id(schema_name, schema_encoding, sd)
            ch = self._channels.get(topic)
            if ch is None:
                cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                                    schema_id=sid)
                self._channels[topic] = ch = (cid, sid)
            elif ch[1] != sid:
                raise RecordingError(f"{self.path}: topic {topic} already has another schema than "
                                     f"{schema_name}")
            seq = self._sequence.get(topic, 0)
            self._sequence[topic] = seq + 1
            self._writer.add_message(channel_id=ch[0], log_time=int(log_time_ns),
                                     publish_time=int(log_time_ns if publish_time_ns is None
                                                      else publish_time_ns),
                                     sequence=seq, data=data)
        self.messages_written += 1

    def _check_open(self) -> None:
        if self._error is not None:
            raise RecordingError(str(self._error))
        if self._closed:
            raise RecordingError(f"{self.path}: writer is closed")

    def write_ros2(self, topic: str, schema_name: str, msgdef_text: str, message: Any,
                   log_time_ns: int) -> None:
        """Write a ROS 2 message (a dict) as CDR under its ros2msg definition (schema encoding ros2msg)."""
        data = ros_msgs.encode_ros2(schema_name, msgdef_text, message)
        self.write(topic, schema_name, SchemaEncoding.ROS2, msgdef_text, MessageEncoding.CDR, data,
                   log_time_ns)

    def write_json(self, topic: str, schema_name: str, message: Any, log_time_ns: int,
                   json_schema: dict[str, Any] | str | None = None) -> None:
        """Write a JSON message (dicts, dataclasses, enums, numpy values are converted by ``to_jsonable``).

        ``json_schema`` defaults to ``{"type": "object"}``; Foxglove shows the fields either way.
        """
        schema = json_schema if json_schema is not None else {"type": "object"}
        schema_text = schema if isinstance(schema, str) else json.dumps(schema, sort_keys=True)
        try:
            data = json.dumps(to_jsonable(message), allow_nan=False, separators=(",", ":")).encode()
        except (TypeError, ValueError) as err:
            raise RecordingError(f"{self.path}: {topic}: message is not JSON-serialisable: {err}") from err
        self.write(topic, schema_name, SchemaEncoding.JSONSchema, schema_text, MessageEncoding.JSON, data,
                   log_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._check_open()
        with self._writing():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # ---------------------------------------------------------------------------------- camera frames

    def write_frame(self, frame: RGBDFrame, topics: FrameTopics | None = None, *,
                    color_encoding: str = "rgb8", depth_encoding: str = "32FC1",
                    compress_color: str | None = None, log_time_ns: int | None = None,
                    frame_id: str = "camera_color_optical_frame", write_info: bool = True) -> None:
        """Write colour, depth and camera info of one frame, all stamped ``frame.t_ns``.

        ``color_encoding``: rgb8 | bgr8 (raw ``Image``), ignored when ``compress_color`` is png | jpeg
        (``CompressedImage`` on ``<color topic>/compressed``). ``depth_encoding``: 32FC1 (metres, exact) or
        16UC1 (millimetres). ``log_time_ns`` defaults to the frame time.
        """
        tp = topics or FrameTopics()
        t = frame.t_ns if log_time_ns is None else log_time_ns
        if write_info:  # first, so a reader knows the intrinsics before the images arrive
            imsg = ros_msgs.camera_info_msg(frame.intrinsics, frame.t_ns, frame_id)
            self.write_ros2(tp.info, ros_msgs.CAMERA_INFO, ros_msgs.MSGDEFS[ros_msgs.CAMERA_INFO], imsg, t)
        if color_encoding not in ros_msgs.COLOR_ENCODINGS:
            raise RecordingError(f"unsupported colour encoding {color_encoding!r} "
                                 f"(supported: {', '.join(ros_msgs.COLOR_ENCODINGS)})")
        if depth_encoding not in ros_msgs.DEPTH_ENCODINGS:
            raise RecordingError(f"unsupported depth encoding {depth_encoding!r} "
                                 f"(supported: {', '.join(ros_msgs.DEPTH_ENCODINGS)})")
        if compress_color is not None:
            msg = ros_msgs.compressed_msg(frame.color_bgr, compress_color, frame.t_ns, frame_id)
            self.write_ros2(compressed_topic(tp.color), ros_msgs.COMPRESSED_IMAGE,
                            ros_msgs.MSGDEFS[ros_msgs.COMPRESSED_IMAGE], msg, t)
        else:
            msg = ros_msgs.image_msg(frame.color_bgr, color_encoding, frame.t_ns, frame_id)
            self.write_ros2(tp.color, ros_msgs.IMAGE, ros_msgs.MSGDEFS[ros_msgs.IMAGE], msg, t)
        dmsg = ros_msgs.image_msg(frame.depth_m, depth_encoding, frame.t_ns, frame_id)
        self.write_ros2(tp.depth, ros_msgs.IMAGE, ros_msgs.MSGDEFS[ros_msgs.IMAGE], dmsg, t)

    # ------------------------------------------------------------------------------------------ close

    def close(self) -> Path:
        """Finish the file, flush it to disk and move it to its final name. Idempotent. Returns the path.
        After a failed write it raises that ``RecordingError`` again (no file was written)."""
        if self._error is not None:
            raise RecordingError(str(self._error))
        if self._closed:
            return self.path
        with self._writing("cannot finish the recording"):
            self._writer.finish()
            self._file.flush()
            if not self._in_place:
                os.fsync(self._file.fileno())
            self._file.close()
            if not self._in_place:
                keep_mode(self._target, self.partial_path)
                os.replace(self.partial_path, self._target)
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Stop writing and delete the partial file (nothing appears under the final name); after a failed
        write too (the caller discards what was recorded)."""
        if self._closed and self._error is None:
            return
        self._closed = True
        with contextlib.suppress(OSError):  # closing flushes what is buffered, which may fail (disk full)
            self._file.close()
        if not self._in_place:
            with contextlib.suppress(OSError):
                self.partial_path.unlink(missing_ok=True)

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # A recording stopped by an error elsewhere (camera gone, Ctrl-C, cancellation) is still a valid,
        # shorter recording, unless nothing was recorded: then no empty file replaces what is at the path.
        # After a failed write the .partial keeps what was recorded before, and that error propagates.
        if exc is not None and self._error is not None:
            return
        if exc is not None and self.messages_written == 0:
            self.abort()
            return
        self.close()


def compressed_topic(color_topic: str) -> str:
    """The image_transport name of the compressed colour topic."""
    return color_topic if color_topic.endswith("/compressed") else color_topic + "/compressed"
