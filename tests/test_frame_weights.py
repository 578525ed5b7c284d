"""Frame-level sampling weights (``tools/frame_weights.py``) and how ``train_detector`` draws with them."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

import frame_weights  # noqa: E402
import train_detector  # noqa: E402

from companion.domain import OrientedBox  # noqa: E402
from companion.evaluation.detector_eval import EvalSample, iter_labelled_dir, load_labelled_dir  # noqa: E402

MODEL = Path(__file__).resolve().parent.parent / "companion" / "data" / "sleeve_obb.onnx"
SLEEVE = OrientedBox(424.0, 240.0, 80.0, 10.0, 0.3)


def _sample(truths: tuple[OrientedBox, ...] = (), unlabelled: tuple[OrientedBox, ...] = ()) -> EvalSample:
    return EvalSample("f", np.zeros((480, 848, 3), np.uint8), truths, None, unlabelled)


def test_a_frame_is_hard_when_a_sleeve_is_missed_or_a_detection_matches_nothing() -> None:
    near = OrientedBox(425.0, 240.5, 78.0, 10.0, 0.31)
    elsewhere = OrientedBox(100.0, 100.0, 60.0, 8.0, 0.0)
    assert not frame_weights.frame_is_hard(_sample((SLEEVE,)), [near])
    assert frame_weights.frame_is_hard(_sample((SLEEVE,)), [])  # missed
    assert frame_weights.frame_is_hard(_sample((SLEEVE,)), [elsewhere])  # missed, and a false detection
    assert frame_weights.frame_is_hard(_sample(()), [elsewhere])  # a false detection on an empty frame
    assert not frame_weights.frame_is_hard(_sample(()), [])
    # a detection of a sleeve in view but below the labelling rule is not an error
    assert not frame_weights.frame_is_hard(_sample((), (elsewhere,)), [elsewhere])


def test_frame_weight_is_the_larger_applicable_weight() -> None:
    assert frame_weights.frame_weight(False, False, 2.5, 4.0) == 1.0
    assert frame_weights.frame_weight(True, False, 2.5, 4.0) == 2.5
    assert frame_weights.frame_weight(False, True, 2.5, 4.0) == 4.0
    assert frame_weights.frame_weight(True, True, 2.5, 4.0) == 4.0
    assert frame_weights.frame_weight(True, False, 0.5, 4.0) == 1.0  # a weight never goes below 1


def _write_set(root: Path, fogs: list[float | None], labelled: list[bool]) -> None:
    for d in ("images", "labels", "meta"):
        (root / d).mkdir(parents=True)
    for i, (fog, lab) in enumerate(zip(fogs, labelled, strict=True)):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), np.full((480, 848, 3), 120, np.uint8))
        line = ""
        if lab:
            c = SLEEVE.corners_px()
            line = "0 " + " ".join(f"{x / 848:.6f} {y / 480:.6f}" for x, y in c) + "\n"
        (root / "labels" / f"f{i}.txt").write_text(line)
        (root / "meta" / f"f{i}.json").write_text(json.dumps({"fog_visibility_m": fog, "distance_m": 3.0}))


def test_the_tool_writes_fog_and_hard_weights_for_a_real_set_and_model(tmp_path: Path) -> None:
    # f0 clear and labelled (a flat image: the model misses the sleeve -> hard), f1 foggy without a sleeve,
    # f2 clear without a sleeve (nothing to find, nothing found -> weight 1)
    _write_set(tmp_path / "ds", [None, 35.0, None], [True, False, False])
    out = tmp_path / "w.json"
    args = ["--data", str(tmp_path / "ds"), "--out", str(out), "--fog", "2.5"]
    assert frame_weights.main([*args, "--model", str(MODEL), "--hard", "4"]) == 0
    assert json.loads(out.read_text()) == {"f0": 4.0, "f1": 2.5}
    assert frame_weights.main(args) == 0
    assert json.loads(out.read_text()) == {"f1": 2.5}


def test_the_tool_refuses_bad_options_in_one_line(tmp_path: Path) -> None:
    _write_set(tmp_path / "ds", [None], [False])
    for meta in (tmp_path / "ds" / "meta").glob("*.json"):
        meta.unlink()
    base = ["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "w.json")]
    with pytest.raises(SystemExit, match="--fog: expected a positive weight"):
        frame_weights.main([*base, "--fog", "-1"])
    with pytest.raises(SystemExit, match="--hard needs --model"):
        frame_weights.main([*base, "--hard", "3"])
    with pytest.raises(SystemExit, match="--fog needs the frame meta files"):
        frame_weights.main([*base, "--fog", "2"])
    with pytest.raises(SystemExit, match="no such directory"):
        frame_weights.main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "w.json"), "--fog", "2"])
    assert not (tmp_path / "w.json").exists()


def test_iterating_a_directory_gives_the_same_samples_and_checks_it_at_the_call(tmp_path: Path) -> None:
    _write_set(tmp_path / "ds", [None, 35.0], [True, False])
    a = load_labelled_dir(str(tmp_path / "ds"))
    b = list(iter_labelled_dir(str(tmp_path / "ds")))
    assert [s.name for s in a] == [s.name for s in b] == ["f0", "f1"]
    assert [s.fog_visibility_m for s in b] == [math.inf, 35.0]
    from companion.errors import CompanionError

    with pytest.raises(CompanionError, match="no such directory"):
        iter_labelled_dir(str(tmp_path / "nope"))  # raised before the first sample is asked for


def test_sampling_follows_the_frame_probabilities() -> None:
    imgs = [np.full((384, 640, 3), v, np.uint8) for v in (40, 200)]
    boxes = [np.zeros((0, 5), np.float32)] * 2
    p = train_detector.frame_probabilities(["a", "b"], {"b": 3.0})
    assert np.allclose(p, [0.25, 0.75])
    rng = np.random.default_rng(3)
    drawn = []
    for _ in range(50):
        x, _ = train_detector.sample_batch(rng, imgs, boxes, 8, 64, frame_p=p)
        drawn += [float(v) > 0.4 for v in x.mean((1, 2, 3))]  # the bright image, whatever the jitter
    assert 0.68 < float(np.mean(drawn)) < 0.82  # 400 draws of p = 0.75
    only_a = train_detector.frame_probabilities(["a", "b"], {"a": 1.0, "b": 1e-9})
    x, _ = train_detector.sample_batch(np.random.default_rng(0), imgs, boxes, 8, 64, frame_p=only_a)
    assert float(x.mean((1, 2, 3)).max()) < 0.4


def test_frame_weights_files_are_checked(tmp_path: Path) -> None:
    f = tmp_path / "w.json"
    for text, match in (
        ("not json", "cannot read a JSON object"),
        ("[1, 2]", "expected a JSON object"),
        ('{"a": -1}', "'a': expected a positive finite weight, got -1"),
        ('{"a": true}', "'a': expected a positive finite weight"),
        ('{"a": "2"}', "'a': expected a positive finite weight"),
    ):
        f.write_text(text)
        with pytest.raises(SystemExit, match=match):
            train_detector.read_frame_weights(f)
    with pytest.raises(SystemExit, match="cannot read"):
        train_detector.read_frame_weights(tmp_path / "missing.json")
    with pytest.raises(SystemExit, match="none of its 1 image names is in the training set"):
        train_detector.frame_probabilities(["a", "b"], {"c": 2.0}, "w.json")


def test_training_refuses_a_bad_weights_file_before_loading_any_data(tmp_path: Path) -> None:
    (tmp_path / "w.json").write_text('{"a": 0}')
    args = ["--data", str(tmp_path / "no-such-set"), "--out", str(tmp_path / "run"),
            "--frame-weights", str(tmp_path / "w.json")]
    with pytest.raises(SystemExit, match="expected a positive finite weight"):
        train_detector.main(args)
    assert not (tmp_path / "run").exists()
