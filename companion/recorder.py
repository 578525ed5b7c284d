"""Flight recorder: frames, vehicle states, detections, estimates, guidance ticks and setpoints to one MCAP.

Writing (compression, disk) happens in a dedicated thread fed by a bounded queue, so the event loop and the
setpoint stream never wait for the disk; when the queue is full, the record is dropped and counted. Frames
(2.4 MB each at 848x480) have their own, smaller bound (``max_frames_queued``): a disk slower than the
camera costs frames, not hundreds of MB of memory and a close that outlasts systemd's stop timeout.

Topics (JSON messages unless noted):
- camera frames on the configured ROS 2 topics (``sensor_msgs/msg/Image`` + ``CameraInfo``), the frames
  perception processed, every ``record.frame_decimation``-th;
- ``/companion/perception``: per processed frame, the vehicle state used, the boxes, the observation, the
  estimate after it, timings;
- ``/companion/tick``: per guidance tick, the inputs (``TickInputs`` minus the estimate, which is referenced by
  ``estimate_frame_t_ns``, the time of the frame whose perception produced it), so replay can re-run guidance
  exactly;
- ``/companion/setpoint``: per tick, the state and the setpoint streamed (or null);
- ``/companion/state``: state changes with their reason.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from pathlib import Path
from typing import Any

from companion.camera.mcap_writer import FrameTopics, McapWriter
from companion.config import Config, config_to_dict
from companion.domain import RGBDFrame

__all__ = ["TOPIC_PERCEPTION", "TOPIC_SETPOINT", "TOPIC_STATE", "TOPIC_TICK", "FlightRecorder"]

log = logging.getLogger(__name__)

TOPIC_PERCEPTION = "/companion/perception"
TOPIC_TICK = "/companion/tick"
TOPIC_SETPOINT = "/companion/setpoint"
TOPIC_STATE = "/companion/state"

_STOP = object()


class FlightRecorder:
    def __init__(self, path: str | Path, cfg: Config, *, queue_size: int = 256, max_frames_queued: int = 8) -> None:
        self._writer = McapWriter(path)  # raises RecordingError (one line) if it cannot be created
        self._writer.add_metadata("companion", {"source": cfg.camera.source, "scenario": cfg.camera.scenario,
                                                "config": json.dumps(config_to_dict(cfg))})
        if cfg.record.frame_decimation > 1:
            log.warning("record.frame_decimation is %d: replay will not reproduce the estimates exactly "
                        "(the tracker needs every processed frame)", cfg.record.frame_decimation)
        self._topics = FrameTopics.from_config(cfg.camera)
        self._compress = "png" if cfg.record.compress_color else None
        self._decimation = cfg.record.frame_decimation
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._frame_slots = threading.BoundedSemaphore(max_frames_queued)  # frames queued, not yet written
        self.dropped = 0
        self.frames_seen = 0
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def path(self) -> Path:
        return self._writer.path

    def _put(self, item: Any) -> bool:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def frame(self, frame: RGBDFrame) -> bool:
        """Queue a processed frame (decimated). True when it will be written (False: decimated, or dropped
        and counted because ``max_frames_queued`` frames wait for the disk already)."""
        self.frames_seen += 1
        if (self.frames_seen - 1) % self._decimation:
            return False
        if not self._frame_slots.acquire(blocking=False):
            self.dropped += 1
            return False
        if not self._put(("frame", frame)):
            self._frame_slots.release()
            return False
        return True

    def json(self, topic: str, schema_name: str, message: Any, t_ns: int) -> None:
        self._put(("json", topic, schema_name, message, t_ns))

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            try:
                if item[0] == "frame":
                    try:
                        self._writer.write_frame(item[1], self._topics, compress_color=self._compress)
                    finally:
                        self._frame_slots.release()
                else:
                    _, topic, schema, msg, t_ns = item
                    self._writer.write_json(topic, schema, msg, t_ns)
            except Exception as err:  # a bad record must not kill the recorder; keep the first error
                if self._error is None:
                    self._error = err
                    log.error("recorder: %s", err)

    def abort(self) -> None:
        """Stop and delete the partial file: nothing appears under the final name (a run that never started)."""
        self._queue.put(_STOP)
        self._thread.join()
        self._writer.abort()

    def close(self) -> Path:
        """Flush everything queued and finish the file (atomic rename). Returns the final path."""
        self._queue.put(_STOP)
        self._thread.join()
        self._writer.add_metadata("companion.recorder", {"dropped": str(self.dropped),
                                                         "frames_seen": str(self.frames_seen)})
        path = self._writer.close()
        if self.dropped:
            log.warning("recorder: %d records dropped (disk too slow)", self.dropped)
        return path
