"""The runtime Detector on small hand-built ONNX graphs: validation errors and end-to-end decoding."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from companion.config import DetectorConfig
from companion.domain import CameraIntrinsics, RGBDFrame
from companion.errors import ModelError
from companion.infer.detector import Detector


def _const_model(
    path: Path, in_shape: list[int | str], out: np.ndarray, names: str | None = None, imgsz: str | None = None
) -> Path:
    """A graph whose output is ``out`` plus 0 * mean(input), so it really consumes the input."""
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, in_shape)
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))
    c = helper.make_node(
        "Constant",
        [],
        ["c"],
        value=helper.make_tensor("cv", TensorProto.FLOAT, out.shape, out.flatten().tolist()),
    )
    z = helper.make_node(
        "Constant", [], ["zero"], value=helper.make_tensor("zv", TensorProto.FLOAT, [], [0.0])
    )
    m = helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0)
    mz = helper.make_node("Mul", ["m", "zero"], ["mz"])
    add = helper.make_node("Add", ["c", "mz"], ["output0"])
    g = helper.make_graph([c, z, m, mz, add], "g", [x], [y])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (("names", names), ("imgsz", imgsz)):
        if v is not None:
            p = model.metadata_props.add()
            p.key, p.value = k, v
    onnx.save(model, str(path))
    return path


def _frame() -> RGBDFrame:
    K = CameraIntrinsics.from_hfov(848, 480, 90.0)
    return RGBDFrame(np.zeros((480, 848, 3), np.uint8), np.zeros((480, 848), np.float32), K, 0, 0)


def _one_box_output(n: int = 50) -> np.ndarray:
    out = np.zeros((1, 6, n), np.float32)
    out[0, :, 0] = (320.0, 203.0, 64.0, 8.0, 0.8, 0.5)
    out[0, :, 1] = (321.0, 203.0, 60.0, 8.0, 0.7, 0.5)  # duplicate: suppressed by NMS
    out[0, :, 2] = (100.0, 100.0, 20.0, 4.0, 0.1, 0.0)  # below the score threshold
    return out


def test_detector_maps_a_known_output_to_boxes_in_original_pixels(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], _one_box_output(), names="{0: 'sleeve'}")
    with caplog.at_level(logging.INFO, logger="companion.infer.detector"):
        det = Detector(str(p), DetectorConfig(threads=1))
    assert "CPUExecutionProvider" in caplog.text
    assert det.input_size == (640, 384)
    boxes = det.detect(_frame())
    assert len(boxes) == 1
    s = 848 / 640
    b = boxes[0]
    assert (b.cx_px, b.cy_px) == pytest.approx((320 * s - 0.5, 192 * 480 / 362 - 0.5), abs=1e-3)
    assert (b.length_px, b.width_px, b.angle_rad, b.score) == pytest.approx(
        (64 * s, 8 * s, 0.5, 0.8), abs=1e-4
    )


def test_dynamic_input_axes_take_the_size_from_the_metadata_or_the_default(tmp_path: Path) -> None:
    out = _one_box_output()
    p = _const_model(tmp_path / "d.onnx", [1, 3, "h", "w"], out, imgsz="[640, 640]")
    assert Detector(p, DetectorConfig()).input_size == (640, 640)
    q = _const_model(tmp_path / "e.onnx", ["b", 3, "h", "w"], out)
    assert Detector(q, DetectorConfig()).input_size == (640, 384)


@pytest.mark.parametrize(
    ("in_shape", "out_shape", "nc", "message"),
    [
        (
            [3, 384, 640],
            (1, 6, 50),
            1,
            r"input 'images' has shape \(3, 384, 640\) \(rank 3\); expected \(1, 3, H, W\)",
        ),
        (
            [1, 1, 384, 640],
            (1, 6, 50),
            1,
            r"input 'images' has shape \(1, 1, 384, 640\); expected \(1, 3, H, W\)",
        ),
        (
            [1, 3, 384, 640],
            (6, 50),
            1,
            r"output 'output0' has shape \(6, 50\); expected the YOLOv8-OBB layout",
        ),
        ([1, 3, 384, 640], (1, 50, 6), 1, r"shape \(1, 50, 6\): rows and anchors look transposed"),
        (
            [1, 3, 384, 640],
            (1, 20, 50),
            1,
            r"\(1, 20, 50\): 20 rows = 4 \+ 15 classes \+ 1 angle, but "
            r"detector.num_classes is 1",
        ),
        (
            [1, 3, 384, 640],
            (1, 6, 50),
            2,
            r"\(1, 6, 50\): 6 rows = 4 \+ 1 classes \+ 1 angle, but "
            r"detector.num_classes is 2",
        ),
        ([1, 3, 384, 640], (1, 5, 50), 1, r"5 rows cannot be cx, cy, w, h, class scores, angle"),
        ([1, 3, 380, 640], (1, 6, 50), 1, r"input size 640x380 is not a multiple of the stride 32"),
    ],
)
def test_every_model_validation_error_names_the_file_and_the_shapes(
    tmp_path: Path, in_shape: list[int], out_shape: tuple[int, ...], nc: int, message: str
) -> None:
    p = _const_model(tmp_path / "bad.onnx", in_shape, np.zeros(out_shape, np.float32))
    with pytest.raises(ModelError, match=message) as ei:
        Detector(str(p), DetectorConfig(num_classes=nc))
    assert str(p) in str(ei.value)
    assert "\n" not in str(ei.value)


def test_a_class_count_in_the_metadata_that_differs_from_the_configuration_is_refused(tmp_path: Path) -> None:
    p = _const_model(
        tmp_path / "m.onnx", [1, 3, 384, 640], np.zeros((1, 6, 50), np.float32), names="{0: 'a', 1: 'b'}"
    )
    with pytest.raises(
        ModelError,
        match=r"m.onnx: the model's metadata names 2 classes but "
        r"detector.num_classes is 1",
    ):
        Detector(p, DetectorConfig())


def test_a_missing_or_unreadable_model_file_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"nope.onnx: detector model not found"):
        Detector(str(tmp_path / "nope.onnx"), DetectorConfig())
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ModelError, match=r"junk.onnx: not a loadable ONNX model"):
        Detector(junk, DetectorConfig())


def test_an_ultralytics_style_dota_export_with_15_classes_works_unchanged(tmp_path: Path) -> None:
    # yolov8n-obb.pt exported by ultralytics: images (1, 3, 640, 640) -> output0 (1, 20, 8400), names metadata
    out = np.zeros((1, 20, 8400), np.float32)
    out[0, :4, 7] = (320.0, 320.0, 100.0, 10.0)
    out[0, 4 + 9, 7] = 0.9  # class 9
    out[0, 4 + 15, 7] = -0.3  # angle
    names = "{" + ", ".join(f"{i}: 'c{i}'" for i in range(15)) + "}"
    p = _const_model(tmp_path / "yolov8n-obb.onnx", [1, 3, 640, 640], out, names=names, imgsz="[640, 640]")
    det = Detector(str(p), DetectorConfig(num_classes=15, class_id=9))
    assert det.input_size == (640, 640)
    (b,) = det.detect(_frame())
    s = 848 / 640  # 848x480 -> 640x362, padded 139 px top
    assert (b.cx_px, b.cy_px) == pytest.approx((320 * s - 0.5, (320 - 139) * 480 / 362 - 0.5), abs=1e-3)
    assert (b.length_px, b.width_px, b.angle_rad) == pytest.approx((100 * s, 10 * s, -0.3), abs=1e-4)
    assert Detector(str(p), DetectorConfig(num_classes=15, class_id=3)).detect(_frame()) == []


@pytest.mark.parametrize(("spin", "expected"), [(False, "0"), (True, "1")])
def test_the_spinning_setting_reaches_the_onnxruntime_session(tmp_path: Path, spin: bool, expected: str) -> None:
    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], _one_box_output())
    det = Detector(str(p), DetectorConfig(threads=2, spin_wait=spin))
    opts = det.session.get_session_options()
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == expected
    assert len(det.detect(_frame())) == 1  # same results either way


def test_bench_times_each_model_with_each_spinning_setting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from companion.cli import main

    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], _one_box_output())
    js = tmp_path / "bench.json"
    args = ["bench", "detector", "--model", str(p), "--runs", "3", "--warmup", "1", "--threads", "2"]
    assert main([*args, "--spin-wait", "both", "--json", str(js)]) == 0
    rows = json.loads(js.read_text())
    assert [r["spin_wait"] for r in rows] == [False, True]
    assert all(r["runs"] == 3 and r["median_ms"] > 0 for r in rows)
    assert "spinning off" in capsys.readouterr().out


def test_bench_names_a_missing_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from companion.cli import main

    assert main(["bench", "detector", "--model", str(tmp_path / "nope.onnx"), "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.onnx" in err[0] and "not found" in err[0]


def test_bench_models_wants_one_spinning_value_per_model(tmp_path: Path) -> None:
    from companion.infer.bench import bench_models

    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], _one_box_output())
    with pytest.raises(ValueError, match="2 values for 1 models"):
        bench_models([p], runs=1, warmup=0, spin_wait=[False, True])


def test_a_model_that_loads_but_fails_at_inference_is_one_model_error(tmp_path: Path) -> None:
    """A dynamic input and a fixed Reshape: it passes validation, and onnxruntime fails on the first frame."""
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, "h", "w"])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 6, 50])
    shape = helper.make_node("Constant", [], ["s"], value=helper.make_tensor("sv", TensorProto.INT64, [3],
                                                                             [1, 6, 50]))
    r = helper.make_node("Reshape", ["images", "s"], ["output0"])
    model = helper.make_model(helper.make_graph([shape, r], "g", [x], [y]),
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    p = tmp_path / "runfail.onnx"
    onnx.save(model, str(p))
    det = Detector(p, DetectorConfig())
    with pytest.raises(ModelError) as info:
        det.detect(_frame())
    msg = str(info.value)
    assert str(p) in msg and "inference failed" in msg and "\n" not in msg


def test_a_half_precision_model_is_refused_at_load_not_on_every_frame(tmp_path: Path) -> None:
    """An ultralytics ``half=True`` export has a float16 input: onnxruntime would refuse each float32 frame."""
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT16, [1, 3, 384, 640])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT16, [1, 6, 50])
    c = helper.make_node("Constant", [], ["c"],
                         value=onnx.numpy_helper.from_array(np.zeros((1, 6, 50), np.float16), "cv"))
    m = helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0)
    z = helper.make_node("Mul", ["m", "m"], ["mz"])
    add = helper.make_node("Add", ["c", "mz"], ["output0"])
    model = helper.make_model(helper.make_graph([c, m, z, add], "g", [x], [y]),
                              opset_imports=[helper.make_opsetid("", 17)])
    p = tmp_path / "half.onnx"
    onnx.save(model, str(p))
    with pytest.raises(ModelError, match=r"input 'images' is tensor\(float16\); expected tensor\(float\)") as ei:
        Detector(str(p), DetectorConfig(threads=1))
    assert str(p) in str(ei.value)


def test_candidates_with_a_non_finite_box_or_angle_are_no_detections(tmp_path: Path) -> None:
    out = _one_box_output()
    out[0, :, 3] = (500.0, 100.0, 40.0, 6.0, 0.95, np.inf)  # the best score, an overflowed angle
    out[0, :, 4] = (200.0, 300.0, np.nan, 6.0, 0.9, 0.0)
    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], out)
    boxes = Detector(str(p), DetectorConfig(threads=1)).detect(_frame())
    assert len(boxes) == 1 and boxes[0].score == pytest.approx(0.8)


def test_an_operating_threshold_below_the_ap_floor_still_counts_its_detections(tmp_path: Path) -> None:
    from companion.domain import OrientedBox
    from companion.evaluation.detector_eval import EvalSample, evaluate_detector

    out = _one_box_output()
    out[0, 4, 0] = 0.007  # the one box, scored between the operating threshold and the AP floor (0.01)
    out[0, 4, 1:] = 0.0
    p = _const_model(tmp_path / "m.onnx", [1, 3, 384, 640], out)
    det = Detector(str(p), DetectorConfig(threads=1, score_threshold=0.005))
    s = 848 / 640
    truth = OrientedBox.from_sides(320 * s - 0.5, 192 * 480 / 362 - 0.5, 64 * s, 8 * s, 0.5)
    ev = evaluate_detector(det, [EvalSample("a", _frame().color_bgr, (truth,))])
    assert ev.recall == 1.0 and ev.precision == 1.0
