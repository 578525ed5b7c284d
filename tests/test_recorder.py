"""The flight recorder's queue bounds: a disk slower than the camera costs frames, not memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.camera.mcap_source import McapSource
from companion.config import Config, RecordConfig
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.recorder import FlightRecorder


def test_frames_waiting_for_the_disk_are_bounded_and_json_records_still_pass(tmp_path: Path) -> None:
    """230 frames at 848x480 used to wait in the queue (+695 MB) and took 7.2 s to flush at close."""
    K = CameraIntrinsics(848, 480, 430.0, 430.0, 424.0, 240.0)
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (480, 848, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 8.0, (480, 848)).astype(np.float32)
    cfg = Config(record=RecordConfig(frame_decimation=1, compress_color=True))  # png: slow per frame
    rec = FlightRecorder(tmp_path / "f.mcap", cfg, max_frames_queued=4)
    accepted = sum(rec.frame(RGBDFrame(color, depth, K, k * 33_000_000, k)) for k in range(60))
    for k in range(60):  # the small records are not held back by the frames
        rec.json("/companion/state", "companion.State", {"k": k}, k * 33_000_000)
    path = rec.close()
    # the burst takes well under a frame's png encoding: about the bound gets in, the rest is counted
    assert 4 <= accepted <= 4 + 6
    assert rec.dropped == 60 - accepted
    frames = list(McapSource(path).frames_sync())
    assert len(frames) == accepted
    np.testing.assert_array_equal(frames[0].color_bgr, color)
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        states = [m for _, _, m in make_reader(fh).iter_messages(topics=["/companion/state"])]
    assert len(states) == 60


def test_a_frame_slot_is_given_back_once_written_and_when_the_queue_refused_the_frame(tmp_path: Path) -> None:
    import threading
    import time

    K = CameraIntrinsics(8, 6, 5.0, 5.0, 4.0, 3.0)
    f = RGBDFrame(np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32), K, 0, 0)
    rec = FlightRecorder(tmp_path / "f.mcap", Config(), queue_size=2, max_frames_queued=3)
    gate, busy, real = threading.Event(), threading.Event(), rec._writer.write_frame

    def held(*a, **kw):  # a disk that is slow on demand
        busy.set()
        assert gate.wait(10)
        return real(*a, **kw)

    rec._writer.write_frame = held
    assert rec.frame(f) and busy.wait(10)  # the writer holds it
    rec.json("/t", "T", {}, 0)
    rec.json("/t", "T", {}, 0)  # the queue is full
    assert not rec.frame(f) and not rec.frame(f)  # refused by the queue: their slots are given back
    gate.set()
    deadline = time.monotonic() + 10
    while not rec._queue.empty() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    gate.clear()
    busy.clear()
    assert rec.frame(f) and busy.wait(10)
    assert rec.frame(f) and rec.frame(f)  # all 3 slots free again
    gate.set()
    rec.close()
