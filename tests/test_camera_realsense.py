"""RealSenseSource on a real librealsense recording made with a software device (no camera needed)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not importable on this platform")

from companion.camera import McapSource, RealSenseSource  # noqa: E402
from companion.cli import main  # noqa: E402
from companion.domain import RGBDFrame  # noqa: E402
from companion.errors import CameraError, RecordingError  # noqa: E402

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import write_realsense_recording
except ImportError:
    from fixtures.camera_fixtures import write_realsense_recording  # type: ignore[no-redef]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    path = tmp_path_factory.mktemp("rs") / "soft.db3"
    info = write_realsense_recording(path)
    return path, info


def read_all(src: RealSenseSource) -> list[RGBDFrame]:
    async def go() -> list[RGBDFrame]:
        async with src:
            return [f async for f in src]

    return asyncio.run(go())


def test_playback_gives_every_frame_once_with_its_own_timestamps(
        recording: tuple[Path, dict[str, Any]]) -> None:
    path, info = recording
    frames = read_all(RealSenseSource(path=path))
    assert [f.t_ns for f in frames] == [round(t * 1e6) for t in info["stamps_ms"]]
    assert [f.seq for f in frames] == list(range(info["n"]))
    # colour RGB (k*10, u, v) arrives as BGR (v, u, k*10)
    for k, f in enumerate(frames):
        assert f.color_bgr[5, 7].tolist() == [5, 7, k * 10]


def test_intrinsics_come_from_the_colour_stream_profile(recording: tuple[Path, dict[str, Any]]) -> None:
    path, info = recording
    src = RealSenseSource(path=path)
    frames = read_all(src)
    ci = info["color_intrinsics"]
    K = src.intrinsics
    assert (K.width_px, K.height_px) == (ci.width, ci.height) == (96, 72)
    assert (K.fx_px, K.fy_px, K.cx_px, K.cy_px) == pytest.approx((ci.fx, ci.fy, ci.ppx, ci.ppy), rel=1e-6)
    assert K.distortion == ()
    assert all(f.intrinsics == K for f in frames)
    assert src.depth_scale_m == pytest.approx(0.001)


def test_depth_is_aligned_to_colour_and_scaled_to_metres(recording: tuple[Path, dict[str, Any]]) -> None:
    path, info = recording
    frames = read_all(RealSenseSource(path=path))
    near_m, far_m = info["depth_mm"] / 1000.0, 2 * info["depth_mm"] / 1000.0
    for f in frames:
        d = f.depth_m
        assert d.shape == (72, 96) and d.dtype == np.float32  # the colour size, not the depth's 64x48
        assert np.mean(d > 0) > 0.9  # the wider depth field of view covers the whole colour image
        valid = d[d > 0]
        assert np.all(np.isclose(valid, near_m, atol=1e-6) | np.isclose(valid, far_m, atol=1e-6))
        # the step on the optical axis lands at the colour image centre (u = 47.5)
        left = d[:, :46][d[:, :46] > 0]
        right = d[:, 50:][d[:, 50:] > 0]
        assert np.allclose(left, near_m, atol=1e-6) and np.allclose(right, far_m, atol=1e-6)


def test_replay_command_reports_a_realsense_recording(recording: tuple[Path, dict[str, Any]],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path, info = recording
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"realsense, {info['n']} frames 96x72" in out and "30.00 Hz" in out


def test_record_converts_a_realsense_recording_to_mcap_losslessly(recording: tuple[Path, dict[str, Any]],
                                                                  tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path, info = recording
    out = tmp_path / "rs.mcap"
    assert main(["record", str(out), "--source", "bag", "--path", str(path)]) == 0
    a = read_all(RealSenseSource(path=path))
    b = list(McapSource(out).frames_sync())
    assert len(a) == len(b) == info["n"]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.color_bgr, y.color_bgr)
        assert np.allclose(x.depth_m, y.depth_m, atol=1e-6)  # 16UC1 millimetres: exact for a 1 mm depth unit
        assert x.t_ns == y.t_ns and x.intrinsics == y.intrinsics


def test_a_missing_recording_is_named(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"nope\.db3: no such file"):
        read_all(RealSenseSource(path=tmp_path / "nope.db3"))


def test_a_file_that_is_not_a_recording_is_refused(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "junk.db3"
    p.write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    with pytest.raises(RecordingError, match=r"junk\.db3: not a playable RealSense recording"):
        read_all(RealSenseSource(path=p))
    assert main(["replay", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a playable RealSense recording" in err[0]


def test_live_camera_absent_is_a_clear_camera_error_at_once() -> None:
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense device is connected")
    with pytest.raises(CameraError, match="no RealSense device connected"):
        read_all(RealSenseSource(serial=None))
    with pytest.raises(CameraError, match="no RealSense device connected"):
        read_all(RealSenseSource(serial="123456789012"))


def test_live_frames_are_back_dated_to_their_global_timestamp_and_too_old_ones_dropped() -> None:
    """A frame 0.5-5 s old used to be stamped "now" and placed with the vehicle pose of now."""
    from companion.camera.realsense import MAX_BACKDATE_S, live_capture_ns

    mono, wall = 5_000_000_000, 1_700_000_000_000_000_000
    taken_ms = (wall - 40_000_000) / 1e6  # 40 ms ago on the wall clock
    assert live_capture_ns(mono, wall, taken_ms, True) == mono - 40_000_000
    assert live_capture_ns(mono, wall, taken_ms, False) == mono  # hardware clock: arrival time
    future_ms = (wall + 5_000_000) / 1e6
    assert live_capture_ns(mono, wall, future_ms, True) == mono  # a clock step: not trusted
    ancient_ms = (wall - round((MAX_BACKDATE_S + 0.1) * 1e9)) / 1e6
    assert live_capture_ns(mono, wall, ancient_ms, True) is None  # dropped: frames go stale, guidance holds
    assert live_capture_ns(mono, wall, (wall - 5_000_000_000) / 1e6, True) is None
    assert live_capture_ns(mono, wall, ancient_ms, False) == mono  # no global stamp: nothing to judge by


def test_a_pipeline_that_will_not_stop_does_not_hold_up_closing(caplog: pytest.LogCaptureFixture) -> None:
    """A driver wedged after a USB fault: closing gives up after CLOSE_TIMEOUT_S and leaves it to its thread."""
    import logging
    import time

    from companion.camera import realsense

    class WedgedPipeline:
        def stop(self) -> None:
            time.sleep(realsense.CLOSE_TIMEOUT_S + 1.0)

    src = RealSenseSource(serial=None)
    src._pipeline = WedgedPipeline()

    async def close() -> float:
        t0 = time.monotonic()
        await src._close()
        return time.monotonic() - t0

    with caplog.at_level(logging.WARNING, logger="companion.camera.realsense"):
        elapsed_s = asyncio.run(close())
    assert realsense.CLOSE_TIMEOUT_S - 0.1 <= elapsed_s < realsense.CLOSE_TIMEOUT_S + 0.5
    assert "did not stop within" in caplog.text


def test_a_frame_exactly_max_backdate_old_is_back_dated_not_dropped() -> None:
    from companion.camera.realsense import MAX_BACKDATE_S, live_capture_ns

    mono, wall = 5_000_000_000, 10_000_000_000
    assert live_capture_ns(mono, wall, (wall - MAX_BACKDATE_S * 1e9) / 1e6, True) == mono - 500_000_000
