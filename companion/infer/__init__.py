"""onnxruntime detector for YOLOv8-OBB-layout models (ours or any ultralytics OBB export)."""

from companion.infer.detector import SHIPPED_MODEL, Detector, shipped_model_path

__all__ = ["SHIPPED_MODEL", "Detector", "shipped_model_path"]
