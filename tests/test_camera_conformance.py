"""One contract, run against every FrameSource: synthetic (paced and not), MCAP, RealSense playback."""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from companion.camera import (
    BaseSource,
    FrameSource,
    McapSource,
    McapWriter,
    SyntheticSource,
    hover_pose_provider,
    open_recording,
    open_source,
)
from companion.config import CameraConfig
from companion.domain import RGBDFrame
from companion.errors import CameraError
from companion.sim.render import Renderer, SceneSpec, d455_intrinsics
from companion.sim.scenario import load_scenario

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import make_frames, write_realsense_recording
except ImportError:
    from fixtures.camera_fixtures import make_frames, write_realsense_recording  # type: ignore[no-redef]

N = 3
Factory = Callable[[Path], BaseSource]


def _synthetic(paced: bool) -> Factory:
    def make(tmp: Path) -> BaseSource:
        run = load_scenario("paper-table5").runs[0]
        renderer = Renderer(SceneSpec.from_run(run), intrinsics=d455_intrinsics(96, 64), seed=run.seed)
        pose = hover_pose_provider(run.start.position_ned_m, math.radians(run.start.yaw_deg))
        return SyntheticSource(renderer, pose, fps=50.0, paced=paced)

    return make


def _mcap(tmp: Path) -> BaseSource:
    p = tmp / "c.mcap"
    with McapWriter(p) as w:
        for f in make_frames(N + 1):
            w.write_frame(f)
    return McapSource(p)


def _mcap_paced(tmp: Path) -> BaseSource:
    src = _mcap(tmp)
    assert isinstance(src, McapSource)
    src.rate = 4.0  # 4x the recorded 30 Hz
    return src


def _realsense(tmp: Path) -> BaseSource:
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not importable on this platform")
    p = tmp / "c.db3"
    write_realsense_recording(p, n=N + 1)
    return open_recording(p)


def _registry_synthetic(tmp: Path) -> BaseSource:
    return open_source(CameraConfig(source="synthetic", width_px=64, height_px=48), paced=False)


SOURCES: dict[str, Factory] = {
    "synthetic": _synthetic(paced=False),
    "synthetic-paced": _synthetic(paced=True),
    "synthetic-from-registry": _registry_synthetic,
    "mcap": _mcap,
    "mcap-paced": _mcap_paced,
    "realsense-playback": _realsense,
}


@pytest.fixture(params=sorted(SOURCES))
def make_source(request: pytest.FixtureRequest) -> Factory:
    return SOURCES[request.param]


def test_an_open_source_satisfies_the_protocol(make_source: Factory, tmp_path: Path) -> None:
    src = make_source(tmp_path)

    async def go() -> bool:
        async with src:
            return isinstance(src, FrameSource)

    assert asyncio.run(go())


def test_intrinsics_are_refused_before_open(make_source: Factory, tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="not open"):
        _ = make_source(tmp_path).intrinsics


def test_frames_are_well_formed_in_order_and_match_the_intrinsics(make_source: Factory,
                                                                  tmp_path: Path) -> None:
    src = make_source(tmp_path)

    async def go() -> list[RGBDFrame]:
        out: list[RGBDFrame] = []
        async with src as s:
            assert s is src
            K = src.intrinsics
            async for f in src:
                out.append(f)
                if len(out) == N:
                    break
            assert all(f.intrinsics == K for f in out)
        return out

    frames = asyncio.run(go())
    assert len(frames) == N
    assert [f.seq for f in frames] == list(range(N))
    ts = [f.t_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(ts))
    for f in frames:
        K = f.intrinsics
        assert f.color_bgr.shape == (K.height_px, K.width_px, 3) and f.color_bgr.dtype == np.uint8
        assert f.depth_m.shape == (K.height_px, K.width_px) and f.depth_m.dtype == np.float32
        assert np.all(np.isfinite(f.depth_m)) and np.all(f.depth_m >= 0)
        assert not f.color_bgr.flags.writeable and not f.depth_m.flags.writeable
        assert np.count_nonzero(f.depth_m) > 0


def test_the_event_loop_keeps_running_while_frames_are_read(make_source: Factory, tmp_path: Path) -> None:
    src = make_source(tmp_path)
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            ticks += 1
            await asyncio.sleep(0)

    async def go() -> None:
        t = asyncio.create_task(ticker())
        try:
            async with src:
                n = 0
                async for _ in src:
                    n += 1
                    if n == N:
                        break
        finally:
            t.cancel()

    asyncio.run(go())
    assert ticks >= N  # the loop ran between frames (blocking work is in threads)


def test_close_is_idempotent_and_a_closed_source_does_not_reopen(make_source: Factory,
                                                                 tmp_path: Path) -> None:
    src = make_source(tmp_path)

    async def go() -> None:
        async with src:
            pass
        await src.close()
        with pytest.raises(CameraError, match="closed"):
            await src.open()

    asyncio.run(go())


def test_paced_synthetic_frames_come_at_the_configured_rate(tmp_path: Path) -> None:
    src = _synthetic(paced=True)(tmp_path)

    async def go() -> float:
        async with src:
            n = 0
            t0 = 0.0
            async for _ in src:
                if n == 0:
                    t0 = time.monotonic()
                n += 1
                if n == 6:
                    return time.monotonic() - t0
        return 0.0

    elapsed = asyncio.run(go())
    assert 5 / 50.0 * 0.8 < elapsed < 5 / 50.0 * 3.0  # 5 periods of 20 ms, with room for a busy machine
