"""`companion eval detector` and its maths: matching by rotated IoU, 101-point AP, the operating point,
the border/interior split, and the command over a real generated set with the shipped model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from companion.cli import main
from companion.domain import OrientedBox
from companion.evaluation.detector_eval import (
    average_precision,
    average_precision_coco,
    evaluate,
    fog_from_meta,
    load_labelled_dir,
    match_image,
    touches_border,
    unlabelled_from_meta,
)

T1 = OrientedBox(100.0, 100.0, 60.0, 8.0, 0.3)
T2 = OrientedBox(300.0, 200.0, 40.0, 6.0, -1.0)


def _det(t: OrientedBox, score: float, dx: float = 0.0) -> OrientedBox:
    return OrientedBox(t.cx_px + dx, t.cy_px, t.length_px, t.width_px, t.angle_rad, score)


def test_perfect_detections_give_precision_and_recall_one_and_ultralytics_ap_0995() -> None:
    ev = evaluate([[_det(T1, 0.9), _det(T2, 0.8)]], [[T1, T2]], score_threshold=0.35)
    assert ev.precision == 1.0 and ev.recall == 1.0
    assert ev.map50 == pytest.approx(0.995)  # ultralytics' trapezoid over the (1, 0) sentinel
    assert ev.map50_coco == pytest.approx(1.0)
    assert (ev.tp, ev.fp, ev.fn) == (2, 0, 0)


def test_a_box_in_its_other_equivalent_form_still_matches() -> None:
    # the same rectangle written with length and width swapped and the angle turned by 90 degrees
    alt = OrientedBox(T1.cx_px, T1.cy_px, T1.width_px, T1.length_px, T1.angle_rad + math.pi / 2, 0.9)
    r = match_image([alt], [T1])
    assert r.tp == (True,) and r.ious[0] == pytest.approx(1.0, abs=1e-6)


def test_a_shifted_thin_box_below_the_iou_threshold_is_a_false_positive_and_a_miss() -> None:
    # shifted by its own width across the axis: no overlap with the thin truth
    off = OrientedBox(T1.cx_px - 8.0 * math.sin(T1.angle_rad), T1.cy_px + 8.0 * math.cos(T1.angle_rad),
                      T1.length_px, T1.width_px, T1.angle_rad, 0.9)
    ev = evaluate([[off]], [[T1]], score_threshold=0.35)
    assert (ev.tp, ev.fp, ev.fn) == (0, 1, 1) and ev.map50 == 0.0


def test_one_truth_matches_one_detection_and_duplicates_are_false_positives() -> None:
    r = match_image([_det(T1, 0.9), _det(T1, 0.8, dx=1.0)], [T1])
    assert r.tp == (True, False) and r.matched_truth == (0, -1)


def test_a_confident_false_positive_lowers_ap_but_not_recall() -> None:
    fp = OrientedBox(500.0, 50.0, 30.0, 5.0, 0.0, 0.95)
    clean = evaluate([[_det(T1, 0.9), _det(T2, 0.8)]], [[T1, T2]], 0.35)
    noisy = evaluate([[fp, _det(T1, 0.9), _det(T2, 0.8)]], [[T1, T2]], 0.35)
    assert noisy.recall == clean.recall == 1.0
    assert noisy.map50 < clean.map50 and noisy.precision == pytest.approx(2 / 3)


def test_detections_below_the_operating_threshold_count_for_ap_only() -> None:
    ev = evaluate([[_det(T1, 0.9), _det(T2, 0.2)]], [[T1, T2]], score_threshold=0.35)
    assert ev.recall == 0.5 and ev.map50 == pytest.approx(0.995) and ev.map50_coco == pytest.approx(1.0)


def test_average_precision_edge_cases() -> None:
    assert average_precision([], [], 3) == 0.0
    assert math.isnan(average_precision([0.5], [False], 0))
    # half the sleeves found, all at precision 1: ultralytics' line to (1, 0) credits 0.25 more than COCO
    assert average_precision([0.9, 0.8], [True, True], 4) == pytest.approx(0.75)
    assert average_precision_coco([0.9, 0.8], [True, True], 4) == pytest.approx(51 / 101)
    assert average_precision_coco([], [], 3) == 0.0


def test_touches_border() -> None:
    assert not touches_border(T1, 848, 480)
    assert touches_border(OrientedBox(20.0, 240.0, 60.0, 8.0, 0.0), 848, 480)  # reaches x = -10
    assert touches_border(OrientedBox(424.0, 477.0, 60.0, 8.0, 0.0), 848, 480)  # bottom edge
    assert touches_border(OrientedBox(424.0, 30.0, 80.0, 6.0, math.pi / 2), 848, 480)  # vertical, top


def test_a_detection_of_an_unlabelled_sleeve_is_ignored_not_counted_false() -> None:
    stub = OrientedBox(840.0, 6.0, 22.0, 11.0, 0.0)  # a sleeve mostly out of frame, below the labelling rule
    dets = [[_det(T1, 0.8), _det(stub, 0.9)]]  # the stub ranks first: it costs AP unless ignored
    plain = evaluate(dets, [[T1]], score_threshold=0.35)
    ig = evaluate(dets, [[T1]], score_threshold=0.35, ignore=[[stub]])
    assert (plain.tp, plain.fp) == (1, 1) and plain.precision == 0.5
    assert (ig.tp, ig.fp) == (1, 0) and ig.precision == 1.0
    assert ig.map50 > plain.map50


def test_an_ignored_box_never_takes_a_true_positive_or_a_far_false_positive() -> None:
    far = OrientedBox(500.0, 300.0, 30.0, 6.0, 0.0)
    dets = [[_det(T1, 0.9), _det(far, 0.8)]]
    ig = evaluate(dets, [[T1]], score_threshold=0.35, ignore=[[T1, OrientedBox(700.0, 50.0, 30.0, 6.0, 0.0)]])
    assert (ig.tp, ig.fp, ig.fn) == (1, 1, 0)
    with pytest.raises(ValueError, match="1 ignore lists for 2 images"):
        evaluate([[], []], [[], []], 0.35, ignore=[[]])


def test_unlabelled_sleeves_come_from_the_meta_of_a_frame() -> None:
    meta = {
        "sleeves": [
            {"labelled": True, "box": [1.0, 2.0, 30.0, 5.0, 0.1]},
            {"labelled": False, "box": [836.0, 5.5, 23.0, 12.0, 0.0]},
            {"labelled": False, "box": None},
        ]
    }
    assert unlabelled_from_meta(meta) == (OrientedBox(836.0, 5.5, 23.0, 12.0, 0.0),)
    assert unlabelled_from_meta({}) == ()


def test_fog_visibility_comes_from_the_meta_of_a_frame() -> None:
    assert fog_from_meta({"fog_visibility_m": None}) == math.inf  # the generator writes null for clear air
    assert fog_from_meta({"fog_visibility_m": 35.5}) == 35.5
    assert fog_from_meta({}) is None  # not a synthetic frame: no split
    with pytest.raises(ValueError, match="fog_visibility_m"):
        fog_from_meta({"fog_visibility_m": -3})


@pytest.fixture(scope="module")
def small_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "set"
    assert main(["dataset", "synth", "--out", str(out), "--n", "6", "--seed", "4242", "--no-depth"]) == 0
    return out


def test_the_command_writes_the_json_on_a_labelled_set(small_set: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    js = tmp_path / "eval.json"
    assert main(["eval", "detector", "--data", str(small_set), "--json", str(js), "--threads", "1"]) == 0
    d = json.loads(js.read_text())
    assert d["n_images"] == 6
    n_labels = sum(len(p.read_text().splitlines()) for p in (small_set / "labels").glob("*.txt"))
    assert d["n_truth"] == n_labels
    for k in ("precision", "recall", "map50"):
        assert 0.0 <= d[k] <= 1.0 or (k == "recall" and n_labels == 0)
    pos = d["recall_by_position"]
    assert pos["border"]["n_truth"] + pos["interior"]["n_truth"] == n_labels
    # the split by visibility covers every image of a generated set, each in the bin its meta names
    vis = d["by_visibility"]
    assert sum(v["n_images"] for v in vis.values()) == 6
    fogs = [json.loads(p.read_text())["fog_visibility_m"] for p in (small_set / "meta").glob("*.json")]
    assert vis.get("clear", {}).get("n_images", 0) == sum(1 for f in fogs if f is None)
    assert vis.get("fog, visibility < 40 m", {}).get("n_images", 0) == sum(1 for f in fogs if f and f < 40)
    assert "mAP@0.5" in capsys.readouterr().out


def test_the_command_names_a_directory_without_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["eval", "detector", "--data", str(tmp_path / "empty")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "empty: no images found" in err[0]


def test_the_command_names_a_malformed_label_file(small_set: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad"
    (bad / "images").mkdir(parents=True)
    (bad / "labels").mkdir()
    first = sorted((small_set / "images").glob("*.png"))[0]
    (bad / "images" / first.name).write_bytes(first.read_bytes())
    (bad / "labels" / f"{first.stem}.txt").write_text("0 0.1 0.2 0.3\n")
    assert main(["eval", "detector", "--data", str(bad)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{first.stem}.txt" in err[0]


def test_a_generated_set_carries_its_unlabelled_sleeves_to_the_evaluation(small_set: Path) -> None:
    samples = load_labelled_dir(str(small_set))
    for smp in samples:
        meta = json.loads((small_set / "meta" / f"{smp.name}.json").read_text())
        n_unl = sum(1 for sl in meta["sleeves"] if not sl["labelled"] and sl["box"] is not None)
        assert len(smp.unlabelled) == n_unl
        assert len(smp.truths) == sum(1 for sl in meta["sleeves"] if sl["labelled"])


def test_the_command_names_a_malformed_meta_file(small_set: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "badmeta"
    for sub in ("images", "labels", "meta"):
        (bad / sub).mkdir(parents=True)
    first = sorted((small_set / "images").glob("*.png"))[0]
    (bad / "images" / first.name).write_bytes(first.read_bytes())
    (bad / "labels" / f"{first.stem}.txt").write_text("")
    (bad / "meta" / f"{first.stem}.json").write_text("{not json")
    assert main(["eval", "detector", "--data", str(bad)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{first.stem}.json" in err[0]
    (bad / "meta" / f"{first.stem}.json").write_text('{"distance_m": 3.0, "fog_visibility_m": "thick"}')
    assert main(["eval", "detector", "--data", str(bad)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{first.stem}.json" in err[0]
