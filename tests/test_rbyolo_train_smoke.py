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
                "--cut-frac",
                "0.5",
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


def test_sleeve_crops_hold_the_sleeve_whole_unless_asked_to_cut_it() -> None:
    import numpy as np

    img = np.full((384, 640, 3), 90, np.uint8)
    sleeve = np.array([[320.0, 192.0, 80.0, 8.0, 0.4]], np.float32)
    whole, cut = [], []
    for frac, out in ((0.0, whole), (1.0, cut)):
        rng = np.random.default_rng(7)
        for _ in range(40):
            _, ts = train_detector.sample_batch(rng, [img], [sleeve], 4, 128, pos_frac=1.0, cut_frac=frac)
            out += [t.numpy() for t in ts]
    # whole: always exactly one label of the sleeve's full length
    assert all(len(t) == 1 and abs(float(t[0, 2]) - 80.0) < 1e-3 for t in whole)
    # cut: some crops keep the sleeve whole, some a shorter visible part, some (< 25 % inside) no label
    lengths = [float(t[0, 2]) for t in cut if len(t)]
    assert any(length < 70.0 for length in lengths) and any(abs(length - 80.0) < 1e-3 for length in lengths)
    assert any(len(t) == 0 for t in cut)
    assert all(length <= 80.0 + 1e-3 for length in lengths)


def test_a_non_finite_loss_or_gradient_never_reaches_the_weights_or_the_ema() -> None:
    """One bad batch used to go through the step into the weights and the EMA that is saved: a run turned
    to NaN at 104 of 112 minutes and lost its last checkpoint."""
    from rbyolo import ModelSpec, OBBModel
    from train_detector import EMA, training_step

    torch.manual_seed(0)
    model = OBBModel(ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32)).train()
    ema = EMA(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = torch.rand(1, 3, 64, 64)

    def snapshot() -> list[torch.Tensor]:  # the weights and the EMA (BatchNorm statistics move in the forward)
        return [t.detach().clone() for t in (*model.parameters(), *ema.ema.state_dict().values())]

    before = snapshot()
    nan_loss = model(x)["cls"].sum() * float("nan")
    assert not training_step(nan_loss, model, opt, ema)
    p = next(model.parameters())
    nan_grad = (p - p.detach()).abs().sqrt().sum()  # finite (0), its gradient NaN (inf * 0)
    assert torch.isfinite(nan_grad)
    assert not training_step(nan_grad, model, opt, ema)
    after = snapshot()
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert training_step(model(x)["cls"].sigmoid().sum(), model, opt, ema)  # a good step still steps
    assert any(not torch.equal(a, b) for a, b in zip(after, snapshot(), strict=True))
    assert all(torch.isfinite(t).all() for t in snapshot() if t.is_floating_point())


def test_inside_crops_never_show_padding_beside_an_edge_sleeve() -> None:
    """A sleeve at the left or right image edge lies at the input edge at inference; the crops used to put
    a grey strip between it and the crop edge every time."""
    import numpy as np

    img = np.full((128, 320, 3), 200, np.uint8)  # uniform: a crop is uniform unless it shows padding
    boxes = [np.array([[3.0, 64.0, 6.0, 4.0, 0.0], [316.0, 40.0, 8.0, 4.0, 0.0]], np.float32)]
    for inside, padded in ((True, False), (False, True)):
        rng = np.random.default_rng(3)
        x, ts = train_detector.sample_batch(rng, [img], boxes, 64, 96, pos_frac=0.8, inside=inside)
        flat = x.flatten(2).std(2).amax(1)  # per crop: largest channel std
        assert bool((flat > 1e-6).any()) == padded
        if inside:  # the left sleeve, when in a crop, is where it is in the image (the crop starts at x 0)
            xs = [float(v) for t in ts for v in t[:, 0]]
            assert 3.0 in xs


def test_cut_min_frac_decides_whether_a_cut_sleeve_keeps_its_label() -> None:
    import numpy as np

    half_out = np.array([[0.0, 50.0, 40.0, 4.0, 0.0]], np.float32)  # half of it left of the crop
    assert len(train_detector._clip_boxes(half_out, 0.0, 0.0, 100, min_frac=0.4)) == 1
    assert len(train_detector._clip_boxes(half_out, 0.0, 0.0, 100, min_frac=0.6)) == 0
    kept = train_detector._clip_boxes(half_out, 0.0, 0.0, 100, min_frac=0.4)
    assert abs(float(kept[0, 2]) - 20.0) < 1e-3 and abs(float(kept[0, 0]) - 10.0) < 1e-3


def test_a_cut_min_frac_outside_zero_to_one_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--cut-min-frac"):
        train_detector.main(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "run"),
                             "--cut-min-frac", "0"])
    assert not (tmp_path / "run").exists()
