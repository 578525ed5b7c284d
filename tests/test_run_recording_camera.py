"""``companion run`` with a recording as its camera (``camera.source: mcap``): played at its own pace, once.

It used to be read as fast as it decoded and, at its end, started again by the daemon's camera restart with
fresh arrival stamps: old frames looked live, and the frames never went stale."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from pathlib import Path

import pytest

from companion.camera.base import PacedRecording, PlayedFlag
from companion.camera.mcap_source import McapSource
from companion.camera.mcap_writer import McapWriter
from companion.commands.run import make_source_factory
from companion.config import CameraConfig, Config
from companion.errors import CameraError

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import make_frames
except ImportError:
    from fixtures.camera_fixtures import make_frames  # type: ignore[no-redef]


def _recording(tmp_path: Path, n: int = 6, dt_ns: int = 100_000_000) -> Path:
    p = tmp_path / "rec.mcap"
    with McapWriter(p) as w:
        for f in make_frames(n, period_ns=dt_ns):
            w.write_frame(f)
    return p


async def _play(src: object) -> tuple[int, float]:
    n, t0 = 0, time.monotonic()
    async with src:  # type: ignore[attr-defined]
        async for _ in src:  # type: ignore[attr-defined]
            n += 1
    return n, time.monotonic() - t0


def test_the_daemons_recording_camera_keeps_the_recorded_pace_and_does_not_start_again(tmp_path: Path) -> None:
    rec = _recording(tmp_path)  # 6 frames over 0.5 s
    f0 = next(iter(McapSource(rec).frames_sync()))
    cfg = Config(camera=CameraConfig(source="mcap", path=str(rec), width_px=f0.intrinsics.width_px,
                                     height_px=f0.intrinsics.height_px))
    factory = make_source_factory(cfg, link=None)
    n, elapsed_s = asyncio.run(_play(factory()))
    assert n == 6 and elapsed_s >= 0.45  # as recorded (read unpaced it takes a few ms)
    with pytest.raises(CameraError, match="has ended"):
        factory()  # the daemon's restart: no second play


def test_a_paced_recording_plays_at_rate_and_once_per_flag(tmp_path: Path) -> None:
    rec = _recording(tmp_path, n=5, dt_ns=200_000_000)  # 0.8 s
    flag = PlayedFlag()
    n, elapsed_s = asyncio.run(_play(PacedRecording(McapSource(rec), rate=4.0, flag=flag)))
    assert n == 5 and elapsed_s >= 0.18 and flag.played
    assert asyncio.run(_play(PacedRecording(McapSource(rec), flag=flag)))[0] == 0
    with pytest.raises(ValueError, match="rate"):
        PacedRecording(McapSource(rec), rate=0.0)


def test_a_gap_longer_than_the_frame_timeout_ends_the_playback_and_says_so(tmp_path: Path) -> None:
    """The daemon's frame timeout restarts the camera during a gap; the restart is refused, naming the gap
    and the setting that plays through it (not "the recording has ended", which it has not)."""
    p = tmp_path / "gap.mcap"
    frames = make_frames(4, period_ns=100_000_000)
    with McapWriter(p) as w:
        for f in frames[:2] + [dataclasses.replace(f, t_ns=f.t_ns + 1_500_000_000) for f in frames[2:]]:
            w.write_frame(f)
    K = frames[0].intrinsics
    cfg = Config(camera=CameraConfig(source="mcap", path=str(p), width_px=K.width_px, height_px=K.height_px,
                                     frame_timeout_s=0.5))
    factory = make_source_factory(cfg, link=None)

    async def until_timeout() -> int:  # the daemon's camera loop: a frame timeout ends the attempt
        n = 0
        async with factory() as src:
            it = aiter(src)
            with contextlib.suppress(TimeoutError):
                while True:
                    async with asyncio.timeout(cfg.camera.frame_timeout_s):
                        await anext(it)
                    n += 1
        return n

    assert asyncio.run(until_timeout()) == 2
    with pytest.raises(CameraError, match=r"stopped 0\.1 s into the recording.*camera\.frame_timeout_s"):
        factory()
