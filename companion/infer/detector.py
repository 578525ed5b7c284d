"""The runtime detector: onnxruntime session, model validation, ``detect(frame) -> list[OrientedBox]``.

Any ONNX model whose output follows the ultralytics YOLOv8-OBB export layout ``(1, 4 + nc + 1, N)`` works:
ours (``companion/data/sleeve_obb.onnx``) and an unchanged ultralytics ``yolov8n-obb`` export. The input
size is read from the model; with dynamic height/width axes it comes from the model's ``imgsz`` metadata
(ultralytics and our exports write it) or defaults to 640x384 (the D455's 848x480 letterboxed).
"""

from __future__ import annotations

import ast
import json
import logging
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import DetectorConfig
from companion.domain import OrientedBox, RGBDFrame
from companion.errors import ModelError, first_line
from companion.infer.decode import decode_obb, preprocess, rotated_nms, to_oriented_boxes

__all__ = ["DEFAULT_DYNAMIC_SIZE", "SHIPPED_MODEL", "Detector", "shipped_model_path"]

log = logging.getLogger(__name__)

SHIPPED_MODEL = "sleeve_obb.onnx"
DEFAULT_DYNAMIC_SIZE = (640, 384)  # (width, height)
_PREFERRED_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


def shipped_model_path() -> Path:
    """The fused RB-YOLOv8-OBB model shipped inside the package."""
    return Path(str(resources.files("companion") / "data" / SHIPPED_MODEL))


def _dim(d: Any) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


def _shape_str(shape: Any) -> str:
    return "(" + ", ".join(str(d) if d is not None else "?" for d in shape) + ")"


def _metadata_imgsz(meta: dict[str, str]) -> tuple[int, int] | None:
    raw = meta.get("imgsz")
    if not raw:
        return None
    try:
        v = json.loads(raw)
    except ValueError:
        try:
            v = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return None
    if isinstance(v, int):
        return (v, v)
    if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v):
        return (int(v[1]), int(v[0]))  # metadata is (h, w)
    return None


def _metadata_class_count(meta: dict[str, str]) -> int | None:
    raw = meta.get("names")
    if not raw:
        return None
    try:
        v = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        try:
            v = json.loads(raw)
        except ValueError:
            return None
    return len(v) if isinstance(v, (dict, list)) else None


class Detector:
    """Loads and validates the model at construction; ``detect`` runs one frame."""

    def __init__(
        self,
        model_path: str | Path | None,
        cfg: DetectorConfig | None = None,
        providers: tuple[str, ...] | None = None,
    ) -> None:
        import onnxruntime as ort

        self.cfg = cfg or DetectorConfig()
        path = (
            Path(model_path)
            if model_path is not None
            else (Path(self.cfg.model) if self.cfg.model else shipped_model_path())
        )
        self.model_path = path
        if path.is_dir():
            raise ModelError(f"{path}: detector model is a directory, not an ONNX file")
        if not path.is_file():
            raise ModelError(f"{path}: detector model not found")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(self.cfg.threads)
        so.inter_op_num_threads = 1
        # onnxruntime's pool threads spin-wait between operators by default: faster for the network alone
        # (bench/bench_detector.py), but on a 2-core board they hold cores the camera and the loop need
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.cfg.spin_wait else "0")
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        available = ort.get_available_providers()
        wanted = (
            providers or tuple(p for p in _PREFERRED_PROVIDERS if p in available) or ("CPUExecutionProvider",)
        )
        try:
            self.session = ort.InferenceSession(str(path), so, providers=list(wanted))
        except Exception as err:  # onnxruntime raises its own exception types
            raise ModelError(f"{path}: not a loadable ONNX model ({first_line(err)})") from err
        self.provider = self.session.get_providers()[0]
        self._validate()
        log.info(
            "detector %s: input %dx%d, %d class(es), %s, %d thread(s)",
            path.name,
            self.input_size[0],
            self.input_size[1],
            self.cfg.num_classes,
            self.provider,
            self.cfg.threads,
        )

    # --------------------------------------------------------------------------------------- validation

    def _validate(self) -> None:
        path = self.model_path
        nc = int(self.cfg.num_classes)
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"{path}: expected one input (1, 3, H, W), found {len(inputs)} inputs")
        inp = inputs[0]
        ishape = list(inp.shape)
        if len(ishape) != 4:
            raise ModelError(
                f"{path}: input '{inp.name}' has shape {_shape_str(ishape)} (rank {len(ishape)}); "
                f"expected (1, 3, H, W)"
            )
        if _dim(ishape[1]) not in (None, 3) or _dim(ishape[0]) not in (None, 1):
            raise ModelError(
                f"{path}: input '{inp.name}' has shape {_shape_str(ishape)}; expected (1, 3, H, W)"
            )
        if inp.type != "tensor(float)":  # float16 (an ultralytics half=True export) would fail on every frame
            raise ModelError(f"{path}: input '{inp.name}' is {inp.type}; expected tensor(float) (float32; "
                             "export without half precision)")
        h, w = _dim(ishape[2]), _dim(ishape[3])
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        if h is None or w is None:
            size = _metadata_imgsz(meta) or DEFAULT_DYNAMIC_SIZE
            self.dynamic = True
        else:
            size = (w, h)
            self.dynamic = False
        if size[0] % 32 or size[1] % 32:
            raise ModelError(f"{path}: input size {size[0]}x{size[1]} is not a multiple of the stride 32")
        self.input_size: tuple[int, int] = (int(size[0]), int(size[1]))
        self.input_name = inp.name
        outputs = self.session.get_outputs()
        if not outputs:
            raise ModelError(f"{path}: the model has no output")
        out = outputs[0]
        self.output_name = out.name
        oshape = list(out.shape)
        self._check_output_shape(oshape, static=True)
        mc = _metadata_class_count(meta)
        if mc is not None and mc != nc:
            raise ModelError(
                f"{path}: the model's metadata names {mc} classes but detector.num_classes is {nc}"
            )
        if not (0 <= self.cfg.class_id < nc):
            raise ModelError(f"{path}: detector.class_id {self.cfg.class_id} is not below num_classes {nc}")

    def _check_output_shape(self, oshape: list[Any], static: bool) -> None:
        path, nc = self.model_path, int(self.cfg.num_classes)
        rows = 4 + nc + 1
        if len(oshape) != 3:
            raise ModelError(
                f"{path}: output '{self.output_name}' has shape {_shape_str(oshape)}; expected the "
                f"YOLOv8-OBB layout (1, 4 + nc + 1, N) = (1, {rows}, N)"
            )
        r, n = _dim(oshape[1]), _dim(oshape[2])
        if r is not None and n is not None and r > n:
            raise ModelError(
                f"{path}: output '{self.output_name}' has shape {_shape_str(oshape)}: rows and "
                f"anchors look transposed; expected (1, {rows}, N)"
            )
        if r is not None and r != rows:
            if r < 6:
                raise ModelError(
                    f"{path}: output '{self.output_name}' has shape {_shape_str(oshape)}: {r} rows "
                    f"cannot be cx, cy, w, h, class scores, angle; expected (1, {rows}, N)"
                )
            raise ModelError(
                f"{path}: output '{self.output_name}' has shape {_shape_str(oshape)}: {r} rows = "
                f"4 + {r - 5} classes + 1 angle, but detector.num_classes is {nc} "
                f"(expected (1, {rows}, N))"
            )

    # --------------------------------------------------------------------------------------------- run

    def raw(self, x: np.ndarray) -> np.ndarray:
        """Run the network on a preprocessed (1, 3, H, W) batch; returns (1, 4 + nc + 1, N)."""
        try:
            y = self.session.run([self.output_name], {self.input_name: x})[0]
        except Exception as err:  # onnxruntime's own exception types (Fail, InvalidArgument, ...), multi-line
            raise ModelError(f"{self.model_path}: inference failed on a {tuple(x.shape)} input "
                             f"({first_line(err, 200)})") from err
        self._check_output_shape(list(y.shape), static=False)
        return np.asarray(y)

    def detect(self, frame: RGBDFrame) -> list[OrientedBox]:
        """Oriented boxes of the configured class in original image pixels, best first, after NMS."""
        t0 = time.perf_counter()
        img = frame.color_bgr
        x, lb = preprocess(img, self.input_size[0], self.input_size[1])
        y = self.raw(x)
        cfg = self.cfg
        dets = decode_obb(
            y,
            cfg.num_classes,
            cfg.class_id,
            cfg.score_threshold,
            max_candidates=max(10 * cfg.max_detections, 100),
        )
        kept = rotated_nms(dets, cfg.nms_iou, cfg.max_detections)
        boxes = to_oriented_boxes(kept, lb)
        self.last_latency_s = time.perf_counter() - t0
        return boxes

    def detect_image(self, color_bgr: np.ndarray, score_threshold: float | None = None) -> list[OrientedBox]:
        """Same as ``detect`` on a bare BGR image, optionally with another score threshold (evaluation)."""
        x, lb = preprocess(color_bgr, self.input_size[0], self.input_size[1])
        y = self.raw(x)
        cfg = self.cfg
        thr = cfg.score_threshold if score_threshold is None else score_threshold
        dets = decode_obb(
            y, cfg.num_classes, cfg.class_id, thr, max_candidates=max(10 * cfg.max_detections, 100)
        )
        return to_oriented_boxes(rotated_nms(dets, cfg.nms_iou, cfg.max_detections), lb)
