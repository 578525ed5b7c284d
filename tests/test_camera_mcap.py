"""MCAP writing and reading: round trips, pairing, atomic writes, extra channels, truncated files."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from companion.camera import (
    FrameTopics,
    McapSource,
    McapWriter,
    RecordingTruncatedError,
    StampPairer,
    list_topics,
    ros_msgs,
)
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.errors import CameraError, RecordingError

try:  # tests/ may or may not be a package
    from tests.fixtures.camera_fixtures import K_SMALL, PERIOD_NS, T0_NS, make_frames
except ImportError:
    from fixtures.camera_fixtures import K_SMALL, PERIOD_NS, T0_NS, make_frames  # type: ignore[no-redef]

COLOR, DEPTH, INFO = FrameTopics().color, FrameTopics().depth, FrameTopics().info


def write(path: Path, frames: list[RGBDFrame], **kw: object) -> Path:
    with McapWriter(path) as w:
        for f in frames:
            w.write_frame(f, **kw)  # type: ignore[arg-type]
    return path


def put(w: McapWriter, topic: str, schema: str, msg: dict[str, object], t_ns: int) -> None:
    w.write_ros2(topic, schema, ros_msgs.MSGDEFS[schema], msg, t_ns)


def read_all(src: McapSource) -> list[RGBDFrame]:
    async def go() -> list[RGBDFrame]:
        async with src:
            return [f async for f in src]

    return asyncio.run(go())


@pytest.mark.parametrize("color_encoding", ["rgb8", "bgr8"])
def test_raw_colour_and_32fc1_depth_round_trip_bit_exact(tmp_path: Path, color_encoding: str) -> None:
    frames = make_frames(5)
    path = write(tmp_path / "a.mcap", frames, color_encoding=color_encoding, depth_encoding="32FC1")
    src = McapSource(path)
    got = read_all(src)
    assert src.intrinsics == K_SMALL
    assert len(got) == len(frames)
    for a, b in zip(frames, got, strict=True):
        assert np.array_equal(a.color_bgr, b.color_bgr)
        assert np.array_equal(a.depth_m, b.depth_m)
        assert b.depth_m.dtype == np.float32
        assert (a.t_ns, a.seq, a.intrinsics) == (b.t_ns, b.seq, b.intrinsics)
    assert src.dropped_color == src.dropped_depth == 0


def test_16uc1_depth_round_trips_within_half_a_millimetre(tmp_path: Path) -> None:
    frames = make_frames(3)
    got = read_all(McapSource(write(tmp_path / "mm.mcap", frames, depth_encoding="16UC1")))
    for a, b in zip(frames, got, strict=True):
        assert np.max(np.abs(a.depth_m - b.depth_m)) <= 0.0005 + 1e-6
        assert np.array_equal(a.depth_m == 0, b.depth_m == 0)


def test_png_compressed_colour_round_trips_exactly_on_the_compressed_topic(tmp_path: Path) -> None:
    frames = make_frames(3)
    path = write(tmp_path / "png.mcap", frames, compress_color="png")
    assert "/camera/camera/color/image_raw/compressed" in list_topics(path)
    assert "/camera/camera/color/image_raw" not in list_topics(path)
    src = McapSource(path)  # configured with the raw topic name; finds .../compressed
    got = read_all(src)
    assert src.resolved is not None and src.resolved.color_compressed
    for a, b in zip(frames, got, strict=True):
        assert np.array_equal(a.color_bgr, b.color_bgr)


@pytest.mark.parametrize(("fmt", "payload_rgb"), [
    ("rgb8; png compressed bgr8", False),  # image_transport's publisher on an rgb8 camera (RealSense ROS 2)
    ("bgr8; png compressed bgr8", False),
    ("png", False),  # older publishers: no encoding named, BGR
    ("rgb8; png compressed rgb8", True),  # compressed from RGB-ordered pixels
])
def test_compressed_colour_is_read_in_the_order_image_transport_gives_it(fmt: str, payload_rgb: bool) -> None:
    import types

    import cv2

    from companion.camera.ros_msgs import color_from_compressed

    red_bgr = np.zeros((4, 6, 3), np.uint8)
    red_bgr[..., 2] = 255
    ok, png = cv2.imencode(".png", red_bgr[..., ::-1] if payload_rgb else red_bgr)
    assert ok
    msg = types.SimpleNamespace(format=fmt, data=png.tobytes())
    got = color_from_compressed(msg, "t")
    assert got[0, 0].tolist() == [0, 0, 255], fmt  # red, in BGR order


def test_frames_before_a_late_first_camera_info_are_all_kept(tmp_path: Path) -> None:
    """100 colour/depth pairs, the first CameraInfo after 80 of them: every pair is a frame, with that
    camera info's intrinsics (a bounded wait for it lost all but the last 64, uncounted)."""
    frames = make_frames(100)
    path = tmp_path / "late.mcap"
    with McapWriter(path) as w:
        for i, f in enumerate(frames):
            if i >= 80:
                put(w, INFO, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(f.intrinsics, f.t_ns, "c"), f.t_ns)
            put(w, COLOR, ros_msgs.IMAGE, ros_msgs.image_msg(f.color_bgr, "bgr8", f.t_ns, "c"), f.t_ns)
            put(w, DEPTH, ros_msgs.IMAGE, ros_msgs.image_msg(f.depth_m, "32FC1", f.t_ns, "c"), f.t_ns)
    src = McapSource(path)
    got = list(src.frames_sync())
    assert [g.t_ns for g in got] == [f.t_ns for f in frames]
    assert all(g.intrinsics == K_SMALL for g in got) and (src.dropped_color, src.dropped_depth) == (0, 0)
    assert np.array_equal(got[0].color_bgr, frames[0].color_bgr)


def test_a_camera_topic_with_two_message_types_is_one_line_naming_both(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "dup.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = {n: w.register_schema(n, "ros2msg", ros_msgs.MSGDEFS[n].encode())
               for n in (ros_msgs.IMAGE, ros_msgs.COMPRESSED_IMAGE, ros_msgs.CAMERA_INFO)}
        ch = {"info": w.register_channel(INFO, "cdr", sid[ros_msgs.CAMERA_INFO]),
              "raw": w.register_channel(COLOR, "cdr", sid[ros_msgs.IMAGE]),
              "cmp": w.register_channel(COLOR, "cdr", sid[ros_msgs.COMPRESSED_IMAGE]),  # the same topic again
              "depth": w.register_channel(DEPTH, "cdr", sid[ros_msgs.IMAGE])}
        for fr in make_frames(2):
            t = fr.t_ns
            for key, schema, msg in (("info", ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(fr.intrinsics, t, "c")),
                                     ("raw", ros_msgs.IMAGE, ros_msgs.image_msg(fr.color_bgr, "bgr8", t, "c")),
                                     ("depth", ros_msgs.IMAGE, ros_msgs.image_msg(fr.depth_m, "32FC1", t, "c"))):
                w.add_message(ch[key], t, ros_msgs.encode_ros2(schema, ros_msgs.MSGDEFS[schema], msg), t)
        w.finish()
    with pytest.raises(RecordingError) as err:
        read_all(McapSource(path))
    text = str(err.value)
    assert str(path) in text and COLOR in text and "several message types" in text, text
    assert ros_msgs.IMAGE in text and ros_msgs.COMPRESSED_IMAGE in text


def test_jpeg_compressed_colour_round_trips_approximately(tmp_path: Path) -> None:
    K = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    color = np.zeros((48, 64, 3), np.uint8)
    color[:, :32] = (40, 120, 200)  # smooth, so JPEG keeps it close
    f = RGBDFrame(color, np.ones((48, 64), np.float32), K, 0, 0)
    (got,) = read_all(McapSource(write(tmp_path / "j.mcap", [f], compress_color="jpeg")))
    assert np.mean(np.abs(got.color_bgr.astype(int) - color.astype(int))) < 3.0


def test_custom_topics_and_distortion_survive_the_round_trip(tmp_path: Path) -> None:
    K = CameraIntrinsics(64, 48, 50.0, 49.0, 30.0, 22.0, (0.1, -0.05, 0.001, 0.002, 0.01))
    frames = make_frames(2, K=K)
    topics = FrameTopics("/c/img", "/d/img", "/c/info")
    got = read_all(McapSource(write(tmp_path / "t.mcap", frames, topics=topics), topics))
    assert got[0].intrinsics == K
    assert list_topics(tmp_path / "t.mcap").keys() == {"/c/img", "/d/img", "/c/info"}


def test_writer_writes_to_partial_and_renames_on_close(tmp_path: Path) -> None:
    out = tmp_path / "atomic.mcap"
    w = McapWriter(out)
    w.write_frame(make_frames(1)[0])
    assert not out.exists() and (tmp_path / "atomic.mcap.partial").exists()
    w.close()
    assert out.exists() and not (tmp_path / "atomic.mcap.partial").exists()
    assert w.close() == out  # idempotent


def test_aborted_writer_leaves_nothing_under_either_name(tmp_path: Path) -> None:
    out = tmp_path / "gone.mcap"
    w = McapWriter(out)
    w.write_frame(make_frames(1)[0])
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_writer_finishes_the_file_when_the_recording_loop_fails(tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    with pytest.raises(CameraError), McapWriter(out) as w:
        w.write_frame(make_frames(1)[0])
        raise CameraError("camera unplugged")
    assert len(read_all(McapSource(out))) == 1


def test_json_channels_sit_beside_the_frames(tmp_path: Path) -> None:
    out = tmp_path / "mixed.mcap"
    frames = make_frames(2)
    with McapWriter(out) as w:
        for f in frames:
            w.write_frame(f)
            state = {"t_ns": f.t_ns, "p_ned_m": (1.0, 2.0, np.float32(3.0)), "bad": float("nan")}
            w.write_json("/companion/vehicle_state", "companion.VehicleState", state, f.t_ns)
    with open(out, "rb") as fh:
        msgs = [(c.topic, s.encoding, c.message_encoding, m.data)
                for s, c, m in make_reader(fh).iter_messages(topics=["/companion/vehicle_state"])]
    assert len(msgs) == 2
    _, schema_enc, msg_enc, data = msgs[0]
    assert (schema_enc, msg_enc) == ("jsonschema", "json")
    assert json.loads(data) == {"t_ns": frames[0].t_ns, "p_ned_m": [1.0, 2.0, 3.0], "bad": None}
    assert len(read_all(McapSource(out))) == 2  # the extra channel does not disturb frame reading


def test_a_topic_cannot_change_its_schema(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "s.mcap") as w:
        w.write_json("/x", "A", {"a": 1}, 0)
        with pytest.raises(RecordingError, match="/x"):
            w.write_json("/x", "B", {"a": 1}, 1)


def test_a_ros2_message_of_any_type_can_be_written_and_decoded(tmp_path: Path) -> None:
    out = tmp_path / "ros.mcap"
    text = "float64 x\nfloat64 y\nstring label\n"
    with McapWriter(out) as w:
        w.write_ros2("/p", "companion_msgs/msg/Point", text, {"x": 1.5, "y": -2.0, "label": "sleeve"}, 7)
    from mcap_ros2.decoder import DecoderFactory

    with open(out, "rb") as fh:
        (dm,) = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert (dm.decoded_message.x, dm.decoded_message.y, dm.decoded_message.label) == (1.5, -2.0, "sleeve")


def test_camera_info_written_after_the_images_still_gives_every_frame(tmp_path: Path) -> None:
    # Third-party recorders do not promise any order within a frame.
    frames = make_frames(3)
    out = tmp_path / "late_info.mcap"
    with McapWriter(out) as w:
        for f in frames:
            w.write_frame(f, write_info=False)
            put(w, INFO, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(f.intrinsics, f.t_ns, "cam"), f.t_ns)
    got = read_all(McapSource(out))
    assert [g.t_ns for g in got] == [f.t_ns for f in frames]


def test_depth_with_jittered_stamps_pairs_with_the_nearest_colour(tmp_path: Path) -> None:
    frames = make_frames(4)
    jitter = [3_000_000, -4_000_000, 0, 2_000_000]
    # depth stamps off the colour stamps, and written before the colour: pairing goes by stamp, not order
    out2 = tmp_path / "jitter2.mcap"
    with McapWriter(out2) as w:
        for f, j in zip(frames, jitter, strict=True):
            put(w, INFO, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(f.intrinsics, f.t_ns, "c"), f.t_ns)
            put(w, DEPTH, ros_msgs.IMAGE, ros_msgs.image_msg(f.depth_m, "32FC1", f.t_ns + j, "c"), f.t_ns + j)
            put(w, COLOR, ros_msgs.IMAGE, ros_msgs.image_msg(f.color_bgr, "rgb8", f.t_ns, "c"), f.t_ns)
    got = read_all(McapSource(out2))
    assert len(got) == 4
    for a, b in zip(frames, got, strict=True):
        assert np.array_equal(a.depth_m, b.depth_m) and b.t_ns == a.t_ns
    # With a tolerance below the 4 ms jitter, the frame whose depth is 4 ms off is dropped.
    src = McapSource(out2, pair_tolerance_ns=3_500_000)
    assert [g.t_ns for g in read_all(src)] == [frames[i].t_ns for i in (0, 2, 3)]
    assert src.dropped_color == 1 and src.dropped_depth == 1


def test_truncated_file_yields_the_frames_before_the_cut_then_says_where(tmp_path: Path) -> None:
    frames = make_frames(12)
    full = tmp_path / "full.mcap"
    with McapWriter(full, chunk_size=16 * 1024) as w:  # small chunks: about one frame per chunk
        for f in frames:
            w.write_frame(f)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    got: list[RGBDFrame] = []

    async def go() -> None:
        async with McapSource(cut) as src:
            async for f in src:
                got.append(f)

    with pytest.raises(RecordingTruncatedError) as ei:
        asyncio.run(go())
    err = ei.value
    assert 0 < len(got) < len(frames)
    assert err.frames_read == len(got)
    assert 0 < err.valid_bytes < err.size_bytes == len(data) * 6 // 10
    assert f"truncated at byte {err.valid_bytes}" in str(err)
    for a, b in zip(frames, got, strict=False):
        assert np.array_equal(a.color_bgr, b.color_bgr)


def test_file_cut_in_the_summary_still_gives_every_frame_but_reports_the_cut(tmp_path: Path) -> None:
    frames = make_frames(3)
    full = write(tmp_path / "full.mcap", frames)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-40])  # loses the footer and the end of the summary
    src = McapSource(cut)
    got: list[RGBDFrame] = []
    with pytest.raises(RecordingTruncatedError, match="summary"):
        for f in src.frames_sync():
            got.append(f)
    assert len(got) == 3


def test_intrinsics_are_unavailable_before_open(tmp_path: Path) -> None:
    src = McapSource(write(tmp_path / "a.mcap", make_frames(1)))
    with pytest.raises(CameraError, match="not open"):
        _ = src.intrinsics


# ------------------------------------------------------------------------------------------ pairing

stamps = st.lists(st.integers(0, 2_000_000_000), min_size=0, max_size=40).map(sorted)


@settings(max_examples=200, deadline=None)
@given(color=stamps, depth=stamps, tol=st.integers(0, 50_000_000))
def test_pairer_pairs_within_tolerance_in_order_without_reuse(color: list[int], depth: list[int],
                                                              tol: int) -> None:
    p: StampPairer[int, int] = StampPairer(tol, max_pending=1000)
    events = sorted([(t, 0, i) for i, t in enumerate(color)] + [(t, 1, i) for i, t in enumerate(depth)])
    pairs = []
    for t, kind, i in events:
        pairs += p.push_color(t, i) if kind == 0 else p.push_depth(t, i)
    pairs += p.flush()
    ci = [c for _, c, _, _ in pairs]
    di = [d for _, _, _, d in pairs]
    assert ci == sorted(set(ci)) and di == sorted(set(di))  # monotone, no reuse
    assert all(abs(tc - td) <= tol for tc, _, td, _ in pairs)
    assert p.dropped_color + len(pairs) == len(color)
    assert p.dropped_depth + len(pairs) == len(depth)
    # an unpaired colour had no depth within tolerance that was free and would not cross another pair
    used = set(di)
    for i, tc in enumerate(color):
        if i in ci or tc in color[:i]:  # (a repeated colour stamp is dropped: the same frame again)
            continue
        for j, td in enumerate(depth):
            crosses = any((c < i and d > j) or (c > i and d < j) for _, c, _, d in pairs)
            assert abs(td - tc) > tol or j in used or crosses


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 30), jitter=st.lists(st.integers(-5_000_000, 5_000_000), min_size=30, max_size=30))
def test_pairer_matches_every_twin_when_jitter_is_below_half_the_period(n: int, jitter: list[int]) -> None:
    p: StampPairer[int, int] = StampPairer(8_000_000)
    pairs = []
    for i in range(n):
        t = T0_NS + i * PERIOD_NS
        pairs += p.push_depth(t + jitter[i], i)
        pairs += p.push_color(t, i)
    pairs += p.flush()
    assert [(c, d) for _, c, _, d in pairs] == [(i, i) for i in range(n)]


def test_a_frame_written_twice_comes_out_once(tmp_path: Path) -> None:
    """The same colour and depth stamps twice in a recording: the frame used to come out twice with one
    ``t_ns``, and the tracker fused the copies as independent observations (a narrower, wrong sigma)."""
    frames = make_frames(3)
    p = tmp_path / "dup.mcap"
    with McapWriter(p) as w:
        for f in (frames[0], frames[1], frames[1], frames[2]):
            w.write_frame(f)
    src = McapSource(p)
    got = list(src.frames_sync())
    assert [f.t_ns for f in got] == [f.t_ns for f in frames]


def test_a_truncated_file_still_counts_the_unpaired_images_at_its_end(tmp_path: Path) -> None:
    """Colour without depth at the end (the recorder died between the two writes): the whole file and the
    file cut in its summary report the same unpaired count (the cut one reported 0)."""
    from companion.camera.mcap_source import RecordingTruncatedError

    p = tmp_path / "tail.mcap"
    frames = make_frames(6)
    topics = FrameTopics()
    with McapWriter(p, chunk_size=1 << 30) as w:
        for f in frames[:4]:
            w.write_frame(f)
        for f in frames[4:]:
            w.write_ros2(topics.color, ros_msgs.IMAGE, ros_msgs.MSGDEFS[ros_msgs.IMAGE],
                         ros_msgs.image_msg(f.color_bgr, "rgb8", f.t_ns, "x"), f.t_ns)

    def read(path: Path) -> tuple[int, int, int, bool]:
        src, n, cut = McapSource(path), 0, False
        try:
            for _ in src.frames_sync():
                n += 1
        except RecordingTruncatedError:
            cut = True
        return n, src.dropped_color, src.dropped_depth, cut

    assert read(p) == (4, 2, 0, False)
    q = tmp_path / "tail_cut.mcap"
    data = p.read_bytes()
    q.write_bytes(data[: len(data) - 40])  # cut inside the summary / footer: every message is still there
    assert read(q) == (4, 2, 0, True)
