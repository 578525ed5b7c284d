"""Bad input to ``replay`` and ``record --source mcap``, and outputs on a full disk: one clear line naming the
file, the topic and the field, exit 2, no traceback, and nothing lost or half-written.

A full disk is simulated without root in two honest ways: ``/dev/full`` (every write fails with ENOSPC) as the
file the recorder writes, and ``RLIMIT_FSIZE`` (every write past N bytes into any file fails with EFBIG, as when
a disk fills up part way; SIGXFSZ is ignored so that the write fails instead of killing the process).
"""

from __future__ import annotations

import contextlib
import json
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.camera import FrameTopics, McapWriter, ros_msgs
from companion.cli import main
from companion.domain import CameraIntrinsics, RGBDFrame

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import K_SMALL, make_frames
    from tests.test_camera_cli import one_error_line, put
except ImportError:
    from fixtures.camera_fixtures import K_SMALL, make_frames  # type: ignore[no-redef]
    from test_camera_cli import one_error_line, put  # type: ignore[no-redef]

T = FrameTopics()
PNG_END = b"IEND\xaeB`\x82"

Msg = dict[str, Any]


def bag(path: Path, n: int = 3, *, color: Callable[[RGBDFrame, int], Msg] | None = None,
        depth: Callable[[RGBDFrame, int], Msg] | None = None, info: Callable[[RGBDFrame, int], Msg] | None = None,
        color_def: str | None = None, info_def: str | None = None,
        extra: Callable[[McapWriter, int], None] | None = None, metadata: dict[str, str] | None = None,
        frames: list[RGBDFrame] | None = None) -> Path:
    """An MCAP of ``n`` frames on the default topics; each message (and the colour / camera info message
    definition stored as the schema) can be replaced; ``extra`` adds side messages after each frame."""
    with McapWriter(path) as w:
        if metadata is not None:
            w.add_metadata("companion", metadata)
        for f in frames or make_frames(n):
            t = f.t_ns
            w.write_ros2(T.info, ros_msgs.CAMERA_INFO, info_def or ros_msgs.MSGDEFS[ros_msgs.CAMERA_INFO],
                         info(f, t) if info else ros_msgs.camera_info_msg(f.intrinsics, t, "c"), t)
            w.write_ros2(T.color, ros_msgs.IMAGE, color_def or ros_msgs.MSGDEFS[ros_msgs.IMAGE],
                         color(f, t) if color else ros_msgs.image_msg(f.color_bgr, "rgb8", t, "c"), t)
            put(w, T.depth, ros_msgs.IMAGE, depth(f, t) if depth else ros_msgs.image_msg(f.depth_m, "32FC1", t, "c"),
                t)
            if extra is not None:
                extra(w, t)
    return path


def without(msg: Msg, *keys: str) -> Msg:
    return {k: v for k, v in msg.items() if k not in keys}


def msgdef_without(schema: str, *lines: str) -> str:
    """The ros2msg definition of ``schema`` without some of its top-level field lines."""
    top, sep, rest = ros_msgs.MSGDEFS[schema].partition("=" * 80)
    return "".join(line + "\n" for line in top.splitlines() if line not in lines) + sep + rest


def replay_error(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    assert main(["replay", *args, "--detections", "none"]) == 2
    line = one_error_line(capsys)
    assert "Traceback" not in line
    return line


@contextlib.contextmanager
def disk_full_after(nbytes: int) -> Iterator[None]:
    """Every write past ``nbytes`` into any file fails (EFBIG), as on a disk that fills up."""
    resource = pytest.importorskip("resource")
    if not hasattr(signal, "SIGXFSZ"):
        pytest.skip("no SIGXFSZ")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # font caches are built before the limit, not under it

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


# ------------------------------------------------------------------------ 1: a message that lacks a field

IMAGE_NO_ENCODING = msgdef_without(ros_msgs.IMAGE, "string encoding")
IMAGE_NO_HEADER = msgdef_without(ros_msgs.IMAGE, "std_msgs/Header header")
INFO_NO_WIDTH = msgdef_without(ros_msgs.CAMERA_INFO, "uint32 width")


@pytest.mark.parametrize(("kind", "topic", "field"), [
    ("colour without encoding", T.color, "'encoding'"),
    ("colour without header", T.color, "'header'"),
    ("camera info without width", T.info, "'width'"),
])
def test_a_message_that_lacks_a_field_is_one_line_naming_file_topic_and_field(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, topic: str, field: str) -> None:
    def img(f: RGBDFrame, t: int) -> Msg:
        m = ros_msgs.image_msg(f.color_bgr, "rgb8", t, "c")
        return without(m, "encoding") if "encoding" in kind else without(m, "header")

    p = tmp_path / "bad.mcap"
    if "info" in kind:
        bag(p, info=lambda f, t: without(ros_msgs.camera_info_msg(f.intrinsics, t, "c"), "width"),
            info_def=INFO_NO_WIDTH)
    else:
        bag(p, color=img, color_def=IMAGE_NO_ENCODING if "encoding" in kind else IMAGE_NO_HEADER)
    line = replay_error(capsys, str(p))
    assert str(p) in line and f"topic {topic}" in line and f"no field {field}" in line, line


def test_a_px4_odometry_without_its_attitude_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from companion.replay import ODOMETRY_TOPIC, ODOMETRY_TYPE

    msgdef = "uint64 timestamp\nfloat32[3] position\nfloat32[3] velocity\n"

    def odometry(w: McapWriter, t: int) -> None:
        w.write_ros2(ODOMETRY_TOPIC, ODOMETRY_TYPE, msgdef,
                     {"timestamp": 1000, "position": [0.0, 0.0, -5.0], "velocity": [0.0, 0.0, 0.0]}, t)

    p = bag(tmp_path / "odo.mcap", extra=odometry)
    line = replay_error(capsys, str(p))
    assert str(p) in line and ODOMETRY_TOPIC in line and "'q'" in line, line


# ----------------------------------------------------------------------- 4: no colour/depth pair at all

def _unpaired(tmp_path: Path) -> Path:
    return bag(tmp_path / "nopair.mcap",
               depth=lambda f, t: ros_msgs.image_msg(f.depth_m, "32FC1", t + 100 * 10**9, "c"))


def test_replay_of_a_recording_without_one_colour_depth_pair_is_an_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _unpaired(tmp_path)
    line = replay_error(capsys, str(p))
    assert str(p) in line and T.color in line and T.depth in line and "tolerance of 15 ms" in line, line
    assert "+100.000 s" in line


def test_record_from_a_recording_without_pairs_fails_and_keeps_the_old_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _unpaired(tmp_path)
    out = tmp_path / "out.mcap"
    assert main(["record", str(out), "--source", "mcap", "--path", str(src)]) == 2
    assert "tolerance of 15 ms" in one_error_line(capsys)
    assert not out.exists() and not list(tmp_path.glob("out.mcap*"))
    out.write_bytes(b"an older recording")
    assert main(["record", str(out), "--source", "mcap", "--path", str(src), "--force"]) == 2
    assert "tolerance of 15 ms" in one_error_line(capsys)
    assert out.read_bytes() == b"an older recording" and not (tmp_path / "out.mcap.partial").exists()


# ------------------------------------------------------------------------- 5: bad side messages, metadata

def _side(topic: str, payload: bytes) -> Callable[[McapWriter, int], None]:
    def write(w: McapWriter, t: int) -> None:
        w.write(topic, "companion/" + topic.rsplit("/", 1)[-1], "jsonschema", "{}", "json", payload, t)
    return write


DEEP = b"[" * 100_000 + b"]" * 100_000


@pytest.mark.parametrize(("topic", "payload", "why"), [
    ("/companion/setpoint", json.dumps({"state": "IDLE", "setpoint": [1, 2]}).encode(),
     "setpoint: expected a JSON object, got list"),
    ("/companion/perception", DEEP, "JSON nested too deeply"),
    ("/companion/tick", DEEP, "JSON nested too deeply"),
    ("/companion/tick", json.dumps({"now_ns": 5, "command": ["x"]}).encode(),
     "command ['x'] is not one of NONE"),
    ("/companion/tick", json.dumps({"command": "NONE"}).encode(), "missing key 'now_ns'"),
    ("/companion/perception", json.dumps({"t_ns": 5, "boxes": {"a": 1}}).encode(), "boxes: expected a list"),
    ("/companion/perception", json.dumps({"t_ns": 5, "boxes": [
        {"cx_px": 1.0, "cy_px": float("nan"), "length_px": 9.0, "width_px": 3.0, "angle_rad": 0.0}]}).encode(),
     "boxes[0].cy_px: expected a finite number, got nan"),
    ("/companion/tick", json.dumps({"now_ns": 5, "vehicle": {
        "t_ns": 5, "p_ned_m": [0, 0, -3], "v_ned_mps": [0, 0, 0], "q_ned_frd": [0, 0, 0, 0]}}).encode(),
     "vehicle.q_ned_frd: expected a unit quaternion"),
    ("/companion/perception", json.dumps({"t_ns": 5, "boxes": [], "vehicle": {
        "t_ns": 5, "p_ned_m": [0, float("inf"), -3], "v_ned_mps": [0, 0, 0], "q_ned_frd": [1, 0, 0, 0]}}).encode(),
     "vehicle.p_ned_m: expected a finite number, got inf"),
    ("/companion/setpoint", json.dumps({"state": "HOLD", "setpoint": {
        "t_ns": 5, "p_ned_m": [0, 0, float("nan")], "yaw_rad": 0.0}}).encode(),
     "setpoint.p_ned_m: expected a finite number"),
])
def test_a_bad_side_message_is_one_line_naming_file_and_topic(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], topic: str, payload: bytes, why: str) -> None:
    p = bag(tmp_path / "side.mcap", n=2, extra=_side(topic, payload))
    line = replay_error(capsys, str(p))
    assert str(p) in line and topic in line and why in line, line
    assert "KeyError" not in line and "Recursion" not in line


def test_a_configuration_nested_too_deeply_in_the_metadata_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = bag(tmp_path / "meta.mcap", n=2, metadata={"config": DEEP.decode()})
    line = replay_error(capsys, str(p))
    assert str(p) in line and "metadata companion.config" in line and "nested too deeply" in line, line


@pytest.mark.parametrize("clash", ["json=out", "json=report-summary", "out=report-plot"])
def test_one_file_named_for_two_outputs_is_refused_before_anything_is_written(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], clash: str) -> None:
    p = bag(tmp_path / "in.mcap", n=3)
    rep = tmp_path / "rep"
    rep.mkdir()  # (a report directory that does not exist yet is created; a file in it is then refused as such)
    same = {"json=out": tmp_path / "x.mcap", "json=report-summary": rep / "summary.json",
            "out=report-plot": rep / "estimate.png"}[clash]
    args = {"json=out": ["--out", str(same), "--json", str(same)],
            "json=report-summary": ["--report", str(rep), "--json", str(same)],
            "out=report-plot": ["--report", str(rep), "--out", str(same)]}[clash]
    line = replay_error(capsys, str(p), *args)
    assert str(same) in line and "named for two outputs" in line, line
    assert not same.exists() and not (tmp_path / "x.mcap.partial").exists()


@pytest.mark.parametrize(("flag", "nested"), [("--out", False), ("--json", False), ("--out", True)])
def test_a_file_output_named_as_the_report_folder_is_refused_before_anything_is_written(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, nested: bool) -> None:
    """Before, the whole replay ran and wrote the file, then the report folder could not be created."""
    p = bag(tmp_path / "in.mcap", n=3)
    same = tmp_path / "rep"
    rep = same / "sub" if nested else same
    line = replay_error(capsys, str(p), "--report", str(rep), flag, str(same))
    assert str(same) in line and "named for two outputs" in line and "--report" in line, line
    assert not same.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["in.mcap"]


# ------------------------------------------------------------------------------------- 2, 3: full disk

@pytest.mark.parametrize("limit", [64, 20_000])  # the first file fails; a later, larger plot fails
def test_a_report_on_a_full_disk_is_one_line_and_leaves_no_half_written_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], limit: int) -> None:
    p = bag(tmp_path / "in.mcap", n=3)
    rep = tmp_path / "rep"
    with disk_full_after(limit):
        code = main(["replay", str(p), "--detections", "none", "--report", str(rep)])
    assert code == 2
    line = one_error_line(capsys)
    assert str(rep) in line and "cannot write" in line, line
    assert not (rep / "summary.json").exists()  # written last: a summary.json means a whole report
    assert not list(rep.glob("*.partial"))
    for png in rep.glob("*.png"):
        assert png.read_bytes().endswith(PNG_END), png


def test_a_json_summary_on_a_full_disk_keeps_the_old_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = bag(tmp_path / "in.mcap", n=3)
    js = tmp_path / "s.json"
    js.write_text('{"old": true}\n')
    with disk_full_after(64):
        code = main(["replay", str(p), "--detections", "none", "--json", str(js)])
    assert code == 2
    line = one_error_line(capsys)
    assert str(js) in line and "cannot write" in line, line
    assert js.read_text() == '{"old": true}\n' and not (tmp_path / "s.json.partial").exists()


@pytest.mark.parametrize("size", ["small", "large"])  # fails when the file is finished; mid-way, in a chunk
def test_record_on_a_full_disk_is_one_error_and_keeps_the_partial_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], size: str) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    k = K_SMALL if size == "small" else CameraIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    src = bag(tmp_path / "in.mcap", frames=make_frames(3, K=k))  # large: 2 MB a frame, over one 4 MB chunk
    out = tmp_path / "rec.mcap"
    partial = tmp_path / "rec.mcap.partial"
    partial.symlink_to("/dev/full")  # what the recorder writes: every write fails with ENOSPC
    assert main(["record", str(out), "--source", "mcap", "--path", str(src)]) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "No space left on device" in line, line
    assert not out.exists() and partial.is_symlink()  # what was recorded before stays in the .partial
    assert "what was recorded before is in rec.mcap.partial" in line


def test_an_annotated_mcap_on_a_full_disk_names_no_partial_file_it_then_deletes(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    p = bag(tmp_path / "in.mcap", n=3)
    out = tmp_path / "ann.mcap"
    (tmp_path / "ann.mcap.partial").symlink_to("/dev/full")  # every write of the annotation fails
    line = replay_error(capsys, str(p), "--out", str(out))
    assert str(out) in line and "No space left on device" in line and "(not written)" in line, line
    assert ".partial" not in line  # replay discards a failed annotation: it would name a file that is gone
    assert not out.exists() and not (tmp_path / "ann.mcap.partial").exists()


def test_record_onto_a_full_device_does_not_claim_it_kept_the_frames(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    src = bag(tmp_path / "in.mcap", n=3)
    assert main(["record", "/dev/full", "--force", "--source", "mcap", "--path", str(src)]) == 2
    line = one_error_line(capsys)
    assert "No space left on device" in line and "(written in place)" in line, line
    assert "keeps the" not in line and "recorded before is in" not in line, line


def test_a_writer_that_failed_does_not_pretend_to_close(tmp_path: Path) -> None:
    from companion.errors import RecordingError

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    out = tmp_path / "rec.mcap"
    (tmp_path / "rec.mcap.partial").symlink_to("/dev/full")
    w = McapWriter(out, chunk_size=1024)
    with pytest.raises(RecordingError, match="No space left on device"):
        w.write_frame(make_frames(1)[0])
    assert w.failed
    with pytest.raises(RecordingError, match="No space left on device"):
        w.close()
    w.abort()
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_recording_made_before_the_heartbeat_timeout_split_replays_with_what_it_flew_with() -> None:
    """Recordings store their configuration; the old default mavlink.heartbeat_timeout_s 1.5 is refused by
    today's deployment check, which made every older recording fail to replay without --config."""
    from companion.config import Config, ConfigError, config_to_dict, parse_config
    from companion.replay import SideChannels, recorded_config

    old = config_to_dict(Config())
    old["mavlink"]["heartbeat_timeout_s"] = 1.5
    del old["guidance"]["heartbeat_timeout_s"]
    side = SideChannels(metadata={"companion": {"config": json.dumps(old)}})
    cfg = recorded_config(side)
    assert cfg is not None
    assert cfg.guidance.heartbeat_timeout_s == cfg.guidance.link_timeout_s == 1.5  # what its guidance used
    assert cfg.mavlink.heartbeat_timeout_s == 1.5
    with pytest.raises(ConfigError, match="heartbeat_timeout_s: expected more than twice"):
        parse_config(old | {"guidance": {**old["guidance"], "heartbeat_timeout_s": 1.5}})  # a deployment


def test_a_model_named_by_the_recordings_stored_configuration_is_named_as_such(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The recording's own configuration names a model this machine lacks: the line says where the path
    came from and how to give another, not only "not found"."""
    from companion.config import Config, config_to_dict

    d = config_to_dict(Config())
    d["detector"]["model"] = str(tmp_path / "custom.onnx")  # type: ignore[index]
    p = bag(tmp_path / "stored.mcap", 2, metadata={"config": json.dumps(d)})
    assert main(["replay", str(p)]) == 2
    line = one_error_line(capsys)
    assert "custom.onnx: detector model not found" in line
    assert "configuration stored in the recording" in line and "--model" in line
    (tmp_path / "adir.onnx").mkdir()
    assert main(["replay", str(p), "--model", str(tmp_path / "adir.onnx")]) == 2
    assert "adir.onnx: detector model is a directory" in one_error_line(capsys)
