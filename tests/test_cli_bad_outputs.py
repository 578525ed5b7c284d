"""Bad input and bad output paths on the command line: one clear line, a non-zero exit, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import main
from companion.sim.render import RENDERER_VERSION

try:
    from tests.test_camera_cli import one_error_line, recording
except ImportError:  # run from tests/
    from test_camera_cli import one_error_line, recording  # type: ignore[no-redef]


def test_replay_refuses_to_write_over_its_own_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = recording(tmp_path)
    before = rec.read_bytes()
    assert main(["replay", str(rec), "--out", str(rec)]) == 2
    assert "is the input being read" in one_error_line(capsys)
    assert rec.read_bytes() == before


def test_replay_refuses_an_existing_output_without_force_and_checks_outputs_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = recording(tmp_path)
    out = tmp_path / "annotated.mcap"
    out.write_bytes(b"keep me")
    assert main(["replay", str(rec), "--out", str(out)]) == 2
    assert "already exists (use --force" in one_error_line(capsys)
    assert out.read_bytes() == b"keep me"
    fresh = tmp_path / "fresh.mcap"
    assert main(["replay", str(rec), "--out", str(fresh), "--json", str(tmp_path / "no" / "dir" / "s.json")]) == 2
    assert "does not exist" in one_error_line(capsys)
    assert not fresh.exists() and not list(tmp_path.glob("fresh.mcap*"))


def test_run_refuses_an_existing_recording_and_a_failed_start_leaves_it_alone(tmp_path: Path) -> None:
    import subprocess
    import sys

    prev = tmp_path / "prev_flight.mcap"
    prev.write_bytes(b"last flight")

    def run(*args: str) -> subprocess.CompletedProcess[str]:  # the daemon installs signal handlers: a process
        return subprocess.run([sys.executable, "-m", "companion", "run", *args], capture_output=True, text=True,
                              timeout=60, cwd=tmp_path)

    r = run("--record", str(prev))
    assert r.returncode == 2 and "already exists (use --force" in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("mavlink:\n  url: \"udpout:256.1.1.1:1\"\n")
    r = run("--config", str(bad), "--record", str(prev), "--force")
    assert r.returncode != 0 and "error" in r.stderr
    assert prev.read_bytes() == b"last flight" and not list(tmp_path.glob("*.partial"))


def _labelled(tmp_path: Path, label: str) -> Path:
    import cv2
    import numpy as np

    d = tmp_path / "set"
    (d / "images").mkdir(parents=True)
    (d / "labels").mkdir()
    cv2.imwrite(str(d / "images" / "a.png"), np.zeros((48, 64, 3), np.uint8))
    (d / "labels" / "a.txt").write_text(label + "\n")
    return d


@pytest.mark.parametrize(("label", "why"), [
    ("7 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2", "class 7 but the model has 1 class"),
    ("0 0.1 0.1 0.2 0.1 0.2 0.2 0.1 1e9", "normalised image coordinates"),
    ("0 nan 0.1 0.2 0.1 0.2 0.2 0.1 0.2", "normalised image coordinates"),
    ("0 0.5 0.5 0.5 0.5 0.5 0.5 0.5 0.5", "span no area"),
    ("0 0.1 0.1 0.2", "expected 9 fields"),
    ("x 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2", "not numbers"),
])
def test_eval_names_the_file_and_line_of_a_bad_label(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     label: str, why: str) -> None:
    d = _labelled(tmp_path, label)
    assert main(["eval", "detector", "--data", str(d)]) == 2
    line = one_error_line(capsys)
    assert "a.txt" in line and why in line
    if "class" not in why:
        assert "a.txt: line 1" in line


def test_eval_of_a_directory_without_labels_or_missing_is_an_error(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    d = _labelled(tmp_path, "0 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2")
    (d / "labels" / "a.txt").unlink()
    (d / "labels").rmdir()
    assert main(["eval", "detector", "--data", str(d)]) == 2
    assert "no label files" in one_error_line(capsys)
    assert main(["eval", "detector", "--data", str(tmp_path / "nope")]) == 2
    assert "no such directory" in one_error_line(capsys)
    for flags, why in ((["--n", "0"], "--n"), (["--iou", "5"], "--iou"), (["--threads", "-2"], "--threads")):
        assert main(["eval", "detector", "--data", str(d), *flags]) == 2
        assert why in one_error_line(capsys)


@pytest.mark.parametrize(("flags", "why"), [
    (["--seed", "-1"], "--seed"), (["--start", "-5"], "--start"), (["--max-distance", "inf"], "--max-distance"),
])
def test_dataset_synth_refuses_bad_arguments_before_writing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                            flags: list[str], why: str) -> None:
    out = tmp_path / "ds"
    seed = [] if "--seed" in flags else ["--seed", "1"]
    assert main(["dataset", "synth", "--out", str(out), "--n", "2", *seed, *flags]) == 2
    assert why in one_error_line(capsys)
    assert not out.exists()


def test_dataset_synth_into_a_file_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["dataset", "synth", "--out", str(f), "--n", "2", "--seed", "1"]) == 2
    assert "is not a directory" in one_error_line(capsys)


def test_dataset_synth_adds_shards_of_one_set_but_refuses_to_mix_sets(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"

    def synth(*flags: str) -> int:
        return main(["dataset", "synth", "--out", str(out), "--n", "1", "--max-distance", "3", *flags])

    assert synth("--seed", "5") == 0
    assert synth("--seed", "5", "--start", "1") == 0  # a second shard of the same set
    capsys.readouterr()
    names = sorted(p.name for p in (out / "images").iterdir())
    assert names == ["s5_000000.png", "s5_000001.png"]
    for flags, why in ((["--seed", "1"], "seed 5"), (["--seed", "5", "--no-depth"], "depth True"),
                       (["--seed", "5", "--max-distance", "4"], "options")):
        assert synth(*flags, "--start", "2") == 2
        line = one_error_line(capsys)
        assert str(out) in line and "another set" in line and why in line, line
    assert sorted(p.name for p in (out / "images").iterdir()) == names  # nothing added
    manifest = json.loads((out / "dataset.json").read_text())
    older = {k: v for k, v in manifest.items() if k != "renderer"}  # made before renderer 2 (no such key)
    (out / "dataset.json").write_text(json.dumps(older))
    assert synth("--seed", "5", "--start", "2") == 2
    line = one_error_line(capsys)
    assert "another set" in line and "renderer None" in line and f"{RENDERER_VERSION}" in line, line
    (out / "dataset.json").write_text(json.dumps(manifest))
    assert sorted(p.name for p in (out / "images").iterdir()) == names
    (out / "dataset.json").unlink()  # a set written before the manifest: the image names tell its seed
    assert synth("--seed", "1") == 2
    assert "s5_000000.png" in one_error_line(capsys)
    assert synth("--seed", "5", "--start", "2") == 0


def test_bench_refuses_a_file_that_is_not_onnx_and_zero_runs(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not onnx")
    assert main(["bench", "detector", "--model", str(junk), "--runs", "5"]) == 2
    assert "not a loadable ONNX model" in one_error_line(capsys)
    assert main(["bench", "detector", "--runs", "0"]) == 2
    assert "--runs" in one_error_line(capsys)


@pytest.mark.parametrize(("yaml_text", "why"), [
    ("camera:\n  intrinsics: [0, -5, 100, 100]\n", "camera.intrinsics"),
    ("mavlink:\n  gcs_system_ids: [999]\n", "mavlink.gcs_system_ids"),
    ("mavlink:\n  gcs_system_ids: []\n", "mavlink.gcs_system_ids"),
    ("localization:\n  expected_diameter_m: [0.2, 0.01]\n", "localization.expected_diameter_m"),
    ("localization:\n  min_depth_m: 9.0\n  max_depth_m: 5.0\n", "localization.min_depth_m"),
    ("detector: {class_id: 3}\n", "detector.class_id"),  # the daemon refused it at start; config check passed it
])
def test_config_check_refuses_inconsistent_values(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  yaml_text: str, why: str) -> None:
    p = tmp_path / "c.yaml"
    p.write_text(yaml_text)
    assert main(["config", "check", str(p)]) == 2
    assert why in one_error_line(capsys)


@pytest.mark.parametrize(("model", "why"), [("nowhere.onnx", "detector model not found"),
                                           ("junk.onnx", "not a loadable ONNX model")])
def test_config_check_loads_the_model_the_daemon_would(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       model: str, why: str) -> None:
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    p = tmp_path / "c.yaml"
    p.write_text(f"detector: {{model: {tmp_path / model}}}\n")
    assert main(["config", "check", str(p)]) == 2
    line = one_error_line(capsys)
    assert str(tmp_path / model) in line and why in line, line


def test_a_key_given_twice_in_a_config_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("guidance:\n  max_radius_m: 5.0\n  max_radius_m: 50.0\n")
    assert main(["config", "check", str(p)]) == 2
    line = one_error_line(capsys)
    assert "max_radius_m" in line and "given twice" in line and "line 3" in line


def test_an_unknown_key_with_a_newline_stays_on_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "c.yaml"
    p.write_text('"bad\\nkey": 1\n')
    assert main(["config", "check", str(p)]) == 2
    assert "unknown key" in one_error_line(capsys)


def test_a_scenario_with_an_unknown_top_level_key_is_refused(tmp_path: Path) -> None:
    from companion.errors import ScenarioError
    from companion.sim.scenario import load_scenario

    text = (Path(__file__).resolve().parents[1] / "companion" / "data" / "scenarios" / "paper-table5.yaml").read_text()
    p = tmp_path / "s.yaml"
    p.write_text(text + "wind: {speed_mps: 3}\n")
    with pytest.raises(ScenarioError, match="'wind': unknown key"):
        load_scenario(str(p))


def test_a_conversion_cut_short_by_a_broken_recording_says_what_it_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Four good frames, then a colour image in an encoding we cannot read: the shorter recording is a valid
    file, and the one error line says so (it used to say nothing of it)."""
    from companion.camera import McapSource, McapWriter, ros_msgs

    try:
        from tests.fixtures.camera_fixtures import K_SMALL, make_frames
        from tests.test_camera_cli import COLOR, DEPTH, INFO, put
    except ImportError:
        from fixtures.camera_fixtures import K_SMALL, make_frames  # type: ignore[no-redef]
        from test_camera_cli import COLOR, DEPTH, INFO, put  # type: ignore[no-redef]

    frames = make_frames(5)
    src = tmp_path / "broken.mcap"
    with McapWriter(src) as w:
        for f in frames[:4]:
            w.write_frame(f)
        t = frames[4].t_ns
        put(w, INFO, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(K_SMALL, t, "c"), t)
        put(w, COLOR, ros_msgs.IMAGE, ros_msgs.image_msg(frames[4].color_bgr, "rgb8", t, "c")
            | {"encoding": "yuv422"}, t)
        put(w, DEPTH, ros_msgs.IMAGE, ros_msgs.image_msg(frames[4].depth_m, "32FC1", t, "c"), t)
    out = tmp_path / "out.mcap"
    assert main(["record", str(out), "--source", "mcap", "--path", str(src)]) == 2
    line = one_error_line(capsys)
    assert "unsupported colour encoding" in line and f"{out} keeps the 4 frames before it" in line
    assert len(list(McapSource(out).frames_sync())) == 4


def test_a_garbage_schema_is_one_error_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The vendored rosidl parser prints a line of its own before raising; only ours reaches stderr."""
    from companion.camera import FrameTopics, McapWriter, ros_msgs

    try:
        from tests.fixtures.camera_fixtures import K_SMALL, make_frames
        from tests.test_camera_cli import put
    except ImportError:
        from fixtures.camera_fixtures import K_SMALL, make_frames  # type: ignore[no-redef]
        from test_camera_cli import put  # type: ignore[no-redef]

    f = make_frames(1)[0]
    topics = FrameTopics()
    p = tmp_path / "g.mcap"
    with McapWriter(p) as w:
        put(w, topics.info, ros_msgs.CAMERA_INFO, ros_msgs.camera_info_msg(K_SMALL, 0, "c"), 0)
        w.write(topics.color, "sensor_msgs/msg/Image", "ros2msg", "this is not a msgdef !!!", "cdr",
                b"\x00\x01\x00\x00", 0)
        put(w, topics.depth, ros_msgs.IMAGE, ros_msgs.image_msg(f.depth_m, "32FC1", 0, "c"), 0)
    assert main(["replay", str(p)]) == 2
    assert "cannot parse its schema" in one_error_line(capsys)


def test_yaml_merge_keys_still_work_and_a_list_key_is_one_line(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from companion.config import load_config

    merged = tmp_path / "merged.yaml"
    merged.write_text("guidance:\n  <<: {max_radius_m: 7.0}\n  dock_height_m: 1.0\n")
    assert load_config(merged).guidance.max_radius_m == 7.0
    lkey = tmp_path / "l.yaml"
    lkey.write_text("? [1, 2]\n: x\n")
    assert main(["config", "check", str(lkey)]) == 2
    assert "a key must be a plain value" in one_error_line(capsys)


def test_a_json_output_may_be_an_existing_writable_file_such_as_dev_null(tmp_path: Path) -> None:
    from companion.outputs import check_output_file

    assert check_output_file("/dev/null") == Path("/dev/null")
    with pytest.raises(Exception, match="is a directory"):
        check_output_file(tmp_path)


def test_write_text_atomic_replaces_whole_files_and_never_a_device(tmp_path: Path) -> None:
    from companion.errors import CompanionError
    from companion.outputs import check_output_file, write_text_atomic

    p = tmp_path / "out.json"
    p.write_text("old")
    write_text_atomic(p, "new")
    assert p.read_text() == "new" and not (tmp_path / "out.json.partial").exists()
    assert check_output_file("/dev/null", atomic=True) == Path("/dev/null")
    write_text_atomic("/dev/null", "x")
    assert Path("/dev/null").is_char_device()
    with pytest.raises(CompanionError, match=r"missing/out.json: cannot write"):
        write_text_atomic(tmp_path / "missing" / "out.json", "x")
    if Path("/dev/full").exists():  # Linux: every write fails with ENOSPC, like a full disk
        with pytest.raises(CompanionError, match="/dev/full: cannot write"):
            write_text_atomic("/dev/full", "x" * 100_000)


def test_eval_and_bench_refuse_to_write_their_json_over_their_inputs(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from companion.infer.detector import shipped_model_path

    model = tmp_path / "m.onnx"
    model.write_bytes(shipped_model_path().read_bytes())
    assert main(["bench", "detector", "--model", str(model), "--runs", "1", "--json", str(model)]) == 2
    assert "is the input being read" in capsys.readouterr().err
    assert model.read_bytes() == shipped_model_path().read_bytes()
    data = tmp_path / "set"
    (data / "labels").mkdir(parents=True)
    label = data / "labels" / "a.txt"
    label.write_text("0 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2\n")
    assert main(["eval", "detector", "--data", str(data), "--json", str(label)]) == 2
    assert "is inside the data set being read" in capsys.readouterr().err
    assert label.read_text().startswith("0 0.1")
    assert main(["bench", "detector", "--threads", "100000", "--runs", "1"]) == 2
    assert "1 to 64" in capsys.readouterr().err


def test_dataset_synth_names_an_image_it_could_not_write(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    (out / "images" / "s1_000000.png").mkdir(parents=True)  # where the first image must go: cv2 cannot write it
    assert main(["dataset", "synth", "--out", str(out), "--n", "1", "--seed", "1"]) == 2
    line = one_error_line(capsys)
    assert "s1_000000.png: cannot write the image" in line


@pytest.mark.parametrize("argv", [
    ["gcs", "arm", "--mavlink", "udpout:127.0.0.1:9", "--system-id", "999"],
    ["gcs", "arm", "--mavlink", "udpout:127.0.0.1:9", "--target-system", "0"],
    ["gcs", "status", "--mavlink", "udpout:127.0.0.1:9", "--timeout", "nan"],
    ["gcs", "arm", "--mavlink", "udpout:127.0.0.1:9", "--timeout", "-1"],
    ["gcs", "arm", "--mavlink", "udpout:127.0.0.1:9", "--retries", "-5"],
    ["vehicle-sim", "--duration", "-1"],
    ["vehicle-sim", "--duration", "nan"],
])
def test_gcs_and_vehicle_sim_refuse_out_of_range_arguments(argv: list[str],
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    flag = next(a for a in argv if a.startswith("--") and a != "--mavlink")
    assert flag in one_error_line(capsys)


def test_atomic_outputs_keep_a_symlink_and_the_permissions_and_write_devices_in_place(tmp_path: Path) -> None:
    from companion.camera.mcap_writer import McapWriter
    from companion.outputs import replace_atomic, write_text_atomic

    target = tmp_path / "target.json"
    target.write_text("old")
    target.chmod(0o640)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_text_atomic(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    assert (target.stat().st_mode & 0o777) == 0o640
    assert sorted(q.name for q in tmp_path.iterdir()) == ["link.json", "target.json"]
    replace_atomic("/dev/null", lambda p: p.write_bytes(b"plot"))
    assert Path("/dev/null").is_char_device()
    rec = tmp_path / "rec.mcap"
    rec.write_bytes(b"old")
    rec.chmod(0o600)
    with McapWriter(rec) as w:
        w.write_json("/x", "X", {"a": 1}, 1)
    assert (rec.stat().st_mode & 0o777) == 0o600 and rec.read_bytes()[:5] == b"\x89MCAP"
    with McapWriter("/dev/null") as w:
        w.write_json("/x", "X", {"a": 1}, 1)
    assert Path("/dev/null").is_char_device() and not Path("/dev/null.partial").exists()


@pytest.mark.parametrize(("argv", "why"), [
    (["dataset", "synth", "--n", "abc", "--seed", "1", "--out", "o"], "argument --n: invalid int value: 'abc'"),
    (["bogus"], "invalid choice: 'bogus'"),
    (["eval", "detector", "--threads"], "--threads: expected one argument"),
    (["replay"], "the following arguments are required"),
])
def test_a_usage_error_is_one_line_naming_the_argument(capsys: pytest.CaptureFixture[str], argv: list[str],
                                                       why: str) -> None:
    assert main(argv) == 2
    line = one_error_line(capsys)
    assert why in line and "--help" in line, line
    assert "usage:" not in line


def test_help_still_prints_the_usage_and_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dataset", "synth", "--help"]) == 0
    assert "usage: companion dataset synth" in capsys.readouterr().out


def test_dataset_synth_stopped_at_a_label_leaves_no_image_without_its_label(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The image was written first: a label write that failed (disk full) or a Ctrl-C between the two left an
    image that training and evaluation read as a frame without a sleeve."""
    out = tmp_path / "ds"
    (out / "labels" / "s1_000000.txt").mkdir(parents=True)  # the first label cannot be written
    assert main(["dataset", "synth", "--out", str(out), "--n", "1", "--seed", "1"]) == 2
    assert "s1_000000.txt: cannot write" in one_error_line(capsys)
    assert not list((out / "images").iterdir())
    assert not list(out.rglob("*.partial"))
    # and a whole run writes every file of every frame, none left partial
    ok = tmp_path / "ok"
    assert main(["dataset", "synth", "--out", str(ok), "--n", "2", "--seed", "1"]) == 0
    names = sorted(p.stem for p in (ok / "images").glob("*.png"))
    assert names == ["s1_000000", "s1_000001"]
    assert sorted(p.stem for p in (ok / "labels").glob("*.txt")) == names
    assert sorted(p.stem for p in (ok / "meta").glob("*.json")) == names
    assert not list(ok.rglob("*.partial"))


def test_json_outputs_are_strict_json_with_null_for_what_is_not_a_number(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`eval detector --json` wrote a bare NaN (recall over no border sleeves), which is not JSON: other readers
    (JavaScript's JSON.parse, jq) refuse the whole file."""
    import json
    import math

    from companion.outputs import json_text

    def strict(text: str) -> object:
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))

    assert strict(json_text({"a": math.nan, "b": [1.0, -math.inf, (2, math.inf)], "c": "x"})) == {
        "a": None, "b": [1.0, None, [2, None]], "c": "x"}
    data = tmp_path / "set"
    assert main(["dataset", "synth", "--out", str(data), "--n", "1", "--seed", "3", "--no-depth"]) == 0
    out = tmp_path / "ev.json"
    assert main(["eval", "detector", "--data", str(data), "--json", str(out)]) == 0
    capsys.readouterr()
    d = strict(out.read_text())
    assert isinstance(d, dict) and {"precision", "recall", "map50", "n_images"} <= set(d)
