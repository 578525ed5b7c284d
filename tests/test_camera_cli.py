"""``companion record`` and ``companion replay`` end to end, and every bad input as one line + exit status."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.camera import FrameTopics, McapSource, McapWriter, ros_msgs
from companion.cli import main

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import K_SMALL, make_frames
except ImportError:
    from fixtures.camera_fixtures import K_SMALL, make_frames  # type: ignore[no-redef]

COLOR, DEPTH, INFO = FrameTopics().color, FrameTopics().depth, FrameTopics().info


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def small_config(tmp_path: Path) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text("camera:\n  width_px: 96\n  height_px: 64\n  fps: 10\n")
    return p


def put(w: McapWriter, topic: str, schema: str, msg: dict[str, object], t_ns: int) -> None:
    w.write_ros2(topic, schema, ros_msgs.MSGDEFS[schema], msg, t_ns)


def recording(tmp_path: Path, n: int = 4) -> Path:
    out = tmp_path / "in.mcap"
    with McapWriter(out) as w:
        for f in make_frames(n):
            w.write_frame(f)
    return out


# --------------------------------------------------------------------------------------------- record

def test_record_synthetic_then_replay_reports_frames_resolution_and_rate(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "syn.mcap"
    cfg = small_config(tmp_path)
    assert main(["record", str(out), "--config", str(cfg), "--source", "synthetic", "--frames", "5"]) == 0
    assert "5 frames 96x64" in capsys.readouterr().out
    assert out.exists() and not (tmp_path / "syn.mcap.partial").exists()
    report = tmp_path / "r.json"
    assert main(["replay", str(out), "--json", str(report)]) == 0
    text = capsys.readouterr().out
    assert "5 frames 96x64" in text and "10.00 Hz" in text and "no gaps" in text
    r = json.loads(report.read_text())
    assert (r["frames"], r["resolution"], r["n_gaps"], r["truncated"]) == (5, "96x64", 0, None)
    assert r["rate_hz"] == pytest.approx(10.0)
    frames = list(McapSource(out).frames_sync())
    assert len(frames) == 5 and float(frames[0].depth_m.max()) > 1.0  # a real rendered scene, metres


def test_record_duration_counts_recording_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.mcap"
    assert main(["record", str(out), "--config", str(small_config(tmp_path)), "--source", "synthetic",
                 "--duration", "0.5"]) == 0
    assert len(list(McapSource(out).frames_sync())) == 5  # 10 fps for 0.5 s


def test_record_from_mcap_copies_frames_exactly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = recording(tmp_path, 4)
    out = tmp_path / "copy.mcap"
    assert main(["record", str(out), "--source", "mcap", "--path", str(src)]) == 0
    a, b = list(McapSource(src).frames_sync()), list(McapSource(out).frames_sync())
    assert len(a) == len(b) == 4
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.color_bgr, y.color_bgr) and np.array_equal(x.depth_m, y.depth_m)
        assert x.t_ns == y.t_ns and x.intrinsics == y.intrinsics


def test_record_png_compression_replays(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = recording(tmp_path, 2)
    out = tmp_path / "png.mcap"
    assert main(["record", str(out), "--source", "mcap", "--path", str(src), "--compress", "png"]) == 0
    assert main(["replay", str(out)]) == 0
    assert "2 frames 64x48" in capsys.readouterr().out


def test_record_refuses_to_overwrite_without_force(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    src = recording(tmp_path, 1)
    out = tmp_path / "exists.mcap"
    out.write_bytes(b"keep me")
    assert main(["record", str(out), "--source", "mcap", "--path", str(src)]) == 2
    assert "already exists" in one_error_line(capsys)
    assert out.read_bytes() == b"keep me"
    assert main(["record", str(out), "--source", "mcap", "--path", str(src), "--force"]) == 0


def test_record_from_mcap_needs_a_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", str(tmp_path / "o.mcap"), "--source", "mcap"]) == 2
    assert "--path" in one_error_line(capsys)
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------- bad input

def test_replay_of_a_missing_file_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap: no such file" in one_error_line(capsys)


def test_record_from_a_missing_file_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = str(tmp_path / "no.mcap")
    assert main(["record", str(tmp_path / "o.mcap"), "--source", "mcap", "--path", missing]) == 2
    assert "no.mcap: no such file" in one_error_line(capsys)
    assert not (tmp_path / "o.mcap").exists()


def test_replay_of_a_file_that_is_not_mcap_says_so(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "fake.mcap"
    p.write_text("hello, not a recording\n")
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert "fake.mcap: not an MCAP file" in line and "hello" in line


def test_replay_of_an_empty_file_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "empty.mcap"
    p.write_bytes(b"")
    assert main(["replay", str(p)]) == 2
    assert "empty" in one_error_line(capsys)


def test_replay_of_a_truncated_file_reports_what_it_read_and_exits_1(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.mcap"
    with McapWriter(full, chunk_size=16 * 1024) as w:
        for f in make_frames(10):
            w.write_frame(f)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    report = tmp_path / "r.json"
    assert main(["replay", str(cut), "--json", str(report)]) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "truncated at byte" in err[0] and "warning" in err[0]
    r = json.loads(report.read_text())
    assert 0 < r["frames"] < 10
    assert f"{r['frames']} frames 64x48" in captured.out
    assert 0 < r["truncated"]["at_byte"] < r["truncated"]["size_bytes"] == len(data) // 2


def test_replay_of_a_file_cut_before_the_first_frame_is_an_error(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    full = recording(tmp_path, 2)
    cut = tmp_path / "stub.mcap"
    cut.write_bytes(full.read_bytes()[:200])
    assert main(["replay", str(cut)]) == 2
    assert "truncated at byte" in one_error_line(capsys)


def test_missing_topics_are_named_with_the_topics_that_are_there(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "nodepth.mcap"
    f = make_frames(1)[0]
    with McapWriter(p) as w:
        put(w, COLOR, ros_msgs.IMAGE, ros_msgs.image_msg(f.color_bgr, "rgb8", f.t_ns, "c"), f.t_ns)
        w.write_json("/companion/state", "companion.State", {"a": 1}, f.t_ns)
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert f"missing topics {DEPTH}, {INFO}" in line
    assert f"{COLOR} (sensor_msgs/msg/Image)" in line and "/companion/state (companion.State)" in line


def test_custom_topics_from_the_config_are_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = recording(tmp_path, 2)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("camera:\n  depth_topic: /other/depth\n")
    assert main(["replay", str(src), "--config", str(cfg)]) == 2
    assert "missing topic /other/depth" in one_error_line(capsys)


def test_a_topic_with_the_wrong_type_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "wrongtype.mcap"
    f = make_frames(1)[0]
    with McapWriter(p) as w:
        put(w, INFO, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(f.intrinsics, f.t_ns, "c"), f.t_ns)
        put(w, COLOR, ros_msgs.IMAGE, ros_msgs.image_msg(f.color_bgr, "rgb8", f.t_ns, "c"), f.t_ns)
        put(w, DEPTH, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(f.intrinsics, f.t_ns, "c"), f.t_ns)
    assert main(["replay", str(p)]) == 2
    assert f"topic {DEPTH} has type 'sensor_msgs/msg/CameraInfo'" in one_error_line(capsys)


def _frame_file(p: Path, color: dict[str, object], depth: dict[str, object], info: dict[str, object]) -> Path:
    with McapWriter(p) as w:
        put(w, INFO, ros_msgs.CAMERA_INFO, info, 0)
        put(w, COLOR, ros_msgs.IMAGE, color, 0)
        put(w, DEPTH, ros_msgs.IMAGE, depth, 0)
    return p


def test_unsupported_colour_encoding_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = make_frames(1)[0]
    color = ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "c") | {"encoding": "yuv422"}
    p = _frame_file(tmp_path / "yuv.mcap", color, ros_msgs.image_msg(f.depth_m, "32FC1", 0, "c"),
                    ros_msgs.camera_info_msg(K_SMALL, 0, "c"))
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert f"topic {COLOR}: unsupported colour encoding 'yuv422'" in line and "rgb8, bgr8" in line


def test_unsupported_depth_encoding_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = make_frames(1)[0]
    depth = ros_msgs.image_msg(f.depth_m, "32FC1", 0, "c") | {"encoding": "64FC1"}
    p = _frame_file(tmp_path / "d64.mcap", ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "c"), depth,
                    ros_msgs.camera_info_msg(K_SMALL, 0, "c"))
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert f"topic {DEPTH}: unsupported depth encoding '64FC1'" in line and "16UC1, 32FC1" in line


def test_colour_and_depth_of_different_sizes_are_refused(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    f = make_frames(1)[0]
    small_depth = np.ascontiguousarray(f.depth_m[::2, ::2])
    p = _frame_file(tmp_path / "mismatch.mcap", ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "c"),
                    ros_msgs.image_msg(small_depth, "32FC1", 0, "c"),
                    ros_msgs.camera_info_msg(K_SMALL, 0, "c"))
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert "resolutions differ" in line and "colour 64x48" in line and "depth 32x24" in line


def test_camera_info_of_another_size_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from companion.domain import CameraIntrinsics

    f = make_frames(1)[0]
    p = _frame_file(tmp_path / "info.mcap", ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "c"),
                    ros_msgs.image_msg(f.depth_m, "32FC1", 0, "c"),
                    ros_msgs.camera_info_msg(CameraIntrinsics(848, 480, 400.0, 400.0, 424.0, 240.0), 0, "c"))
    assert main(["replay", str(p)]) == 2
    assert "camera info 848x480" in one_error_line(capsys)



def test_record_from_a_truncated_mcap_keeps_what_was_read_and_fails(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.mcap"
    with McapWriter(full, chunk_size=16 * 1024) as w:
        for f in make_frames(10):
            w.write_frame(f)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    out = tmp_path / "out.mcap"
    assert main(["record", str(out), "--source", "mcap", "--path", str(cut)]) == 2
    assert "truncated at byte" in one_error_line(capsys)
    n = len(list(McapSource(out).frames_sync()))  # a complete file with the frames before the damage
    assert 0 < n < 10


@pytest.mark.parametrize("sig_name", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_ctrl_c_ends_an_open_ended_recording_with_a_complete_file(tmp_path: Path, sig_name: str) -> None:
    """Ctrl-C, and a kill or a dropped SSH session too (SIGTERM, SIGHUP used to leave only OUT.partial)."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "live.mcap"
    # A shell runs background jobs with SIGINT ignored, and an ignored signal stays ignored across exec, so
    # under `.ci/run &` the child would never see the Ctrl-C: give it the default disposition, as a
    # terminal would.
    proc = subprocess.Popen([sys.executable, "-m", "companion", "record", str(out), "--config",
                             str(small_config(tmp_path)), "--source", "synthetic"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: (signal.signal(signal.SIGINT, signal.SIG_DFL),
                                                signal.signal(signal.SIGHUP, signal.SIG_DFL)))
    try:
        deadline = time.monotonic() + 20.0
        partial = tmp_path / "live.mcap.partial"
        while not partial.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.6)  # a few frames at 10 fps
        proc.send_signal(getattr(signal, sig_name))
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert "frames 96x64" in stdout
    assert out.exists() and not (tmp_path / "live.mcap.partial").exists()
    assert len(list(McapSource(out).frames_sync())) >= 1


def test_depth_in_another_frame_than_colour_is_refused_as_not_aligned(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The unaligned depth topic at the colour resolution passed the size check and was read as aligned: the
    sleeve's depth came from the wrong pixels."""
    f = make_frames(1)[0]
    p = _frame_file(tmp_path / "unaligned.mcap",
                    ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "camera_color_optical_frame"),
                    ros_msgs.image_msg(f.depth_m, "32FC1", 0, "camera_depth_optical_frame"),
                    ros_msgs.camera_info_msg(f.intrinsics, 0, "camera_color_optical_frame"))
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert "not aligned to colour" in line and "camera_depth_optical_frame" in line and str(p) in line
    same = _frame_file(tmp_path / "aligned.mcap",
                       ros_msgs.image_msg(f.color_bgr, "rgb8", 0, "camera_color_optical_frame"),
                       ros_msgs.image_msg(f.depth_m, "32FC1", 0, "camera_color_optical_frame"),
                       ros_msgs.camera_info_msg(f.intrinsics, 0, "camera_color_optical_frame"))
    assert len(list(McapSource(same).frames_sync())) == 1


def test_a_recording_started_under_nohup_ignores_the_hang_up(tmp_path: Path) -> None:
    """nohup ignores SIGHUP, and an installed handler replaced that: the recording stopped at hang-up."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "nohup.mcap"

    def nohup() -> None:
        signal.signal(signal.SIGHUP, signal.SIG_IGN)

    proc = subprocess.Popen([sys.executable, "-m", "companion", "record", str(out), "--config",
                             str(small_config(tmp_path)), "--source", "synthetic"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=nohup)
    try:
        deadline = time.monotonic() + 20.0
        partial = tmp_path / "nohup.mcap.partial"
        while not partial.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.6)
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert proc.poll() is None, "the hang-up stopped a recording started under nohup"
        proc.send_signal(signal.SIGTERM)
        _stdout, stderr = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert out.exists() and not (tmp_path / "nohup.mcap.partial").exists()
