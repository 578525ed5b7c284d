"""A one-minute smoke run: synthetic data set -> training -> fusion -> ONNX export -> runtime detection."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

import export_onnx  # noqa: E402
import train_detector  # noqa: E402

from companion.config import DetectorConfig  # noqa: E402
from companion.dataset import generate_dataset, read_labels  # noqa: E402
from companion.domain import OrientedBox  # noqa: E402
from companion.infer.detector import Detector  # noqa: E402


@pytest.mark.slow
def test_training_fusion_and_export_run_end_to_end_on_a_tiny_generated_set(tmp_path: Path) -> None:
    data = generate_dataset(tmp_path / "ds", 6, seed=424242, write_depth=True)
    labels = sorted((data / "labels").glob("*.txt"))
    assert len(labels) == 6 and len(list((data / "depth").glob("*.png"))) == 6
    boxes = [b for p in labels for _, b in read_labels(p, 848, 480)]
    assert boxes and all(isinstance(b, OrientedBox) for b in boxes)
    meta = json.loads(next((data / "meta").glob("*.json")).read_text())
    assert 1.0 <= meta["distance_m"] <= 8.0

    run = tmp_path / "run"
    assert (
        train_detector.main(
            [
                "--data",
                str(data),
                "--val",
                str(data),
                "--out",
                str(run),
                "--iters",
                "6",
                "--batch",
                "2",
                "--crop",
                "128",
                "--warmup",
                "2",
                "--val-limit",
                "3",
                "--threads",
                "1",
                "--log-every",
                "2",
            ]
        )
        == 0
    )
    assert (run / "best.pt").exists() and (run / "last.pt").exists()
    info = json.loads((run / "train_info.json").read_text())
    assert info["iterations"] == 6

    out = tmp_path / "m.onnx"
    assert export_onnx.main(["--ckpt", str(run / "best.pt"), "--out", str(out)]) == 0
    det = Detector(str(out), DetectorConfig(threads=1, score_threshold=0.0, max_detections=5))
    assert det.input_size == (640, 384)
    import cv2

    img = cv2.imread(str(next((data / "images").glob("*.png"))))
    found = det.detect_image(img, score_threshold=0.0)
    assert 1 <= len(found) <= 5
