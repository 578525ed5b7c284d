"""Per-frame sampling weights for ``train_detector.py --frame-weights``: focus training on the hard frames.

Writes a JSON object ``{image stem: weight}`` (frames not in it weigh 1). Two sources, combined by taking the
larger weight of a frame:

- ``--fog W``: frames whose meta (``meta/<stem>.json``, written by ``companion dataset synth``) has a fog
  visibility (``fog_visibility_m`` not null) weigh W;
- ``--model M.onnx --hard W``: frames where the model misses a labelled sleeve (no detection at score >=
  ``--score`` with rotated IoU >= 0.5) or has a false detection at that score weigh W.

    python tools/frame_weights.py --data /work/det/train --fog 2 --model companion/data/sleeve_obb.onnx \\
        --hard 4 --out /work/det/weights.json

Frame-level hard-example mining only changes how often frames are drawn; labels and crops are unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.domain import OrientedBox
from companion.errors import CompanionError
from companion.evaluation.detector_eval import EvalSample, boxes_array, iter_labelled_dir
from companion.infer.rotated_iou import rotated_iou_matrix

__all__ = ["frame_is_hard", "frame_weight", "is_foggy", "main"]


def frame_is_hard(sample: EvalSample, dets: Sequence[OrientedBox], iou: float = 0.5) -> bool:
    """A missed labelled sleeve or a detection matching no sleeve (labelled or in view but unlabelled)."""
    # (labelled truths, then unlabelled sleeves) x detections, computed once
    known = rotated_iou_matrix(boxes_array((*sample.truths, *sample.unlabelled)), boxes_array(dets))
    missed = bool((known[: len(sample.truths)].max(axis=1, initial=0.0) < iou).any())
    false = bool((known.max(axis=0, initial=0.0) < iou).any())
    return missed or false


def frame_weight(foggy: bool, hard: bool, fog_weight: float = 1.0, hard_weight: float = 1.0) -> float:
    """A frame's weight: the larger of its fog and hard weights where they apply, else 1."""
    return max(1.0, fog_weight if foggy else 1.0, hard_weight if hard else 1.0)


def is_foggy(sample: EvalSample) -> bool:
    v = sample.fog_visibility_m
    return v is not None and v != float("inf")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="training set (images/, labels/, meta/)")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--fog", type=float, default=1.0, help="weight of the frames with fog")
    ap.add_argument("--model", default=None, help="ONNX model whose errors mark the hard frames")
    ap.add_argument("--hard", type=float, default=1.0, help="weight of the frames the model gets wrong")
    ap.add_argument("--score", type=float, default=0.35, help="score threshold for the model's detections")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--limit", type=int, default=None)
    a = ap.parse_args(argv)
    for name, v in (("--fog", a.fog), ("--hard", a.hard)):
        if not v > 0:
            raise SystemExit(f"{name}: expected a positive weight, got {v}")
    if a.hard != 1.0 and a.model is None:
        raise SystemExit("--hard needs --model (the model whose errors mark the hard frames)")
    det = None
    if a.model is not None:
        from companion.config import DetectorConfig
        from companion.infer.detector import Detector

        try:
            det = Detector(a.model, DetectorConfig(threads=a.threads))
        except CompanionError as err:
            raise SystemExit(str(err)) from None
    w: dict[str, float] = {}
    n = n_fog_known = n_hard = 0
    try:
        for s in iter_labelled_dir(a.data, limit=a.limit):  # one at a time: a training set needn't fit in memory
            n += 1
            n_fog_known += s.fog_visibility_m is not None
            hard = det is not None and frame_is_hard(s, det.detect_image(s.color_bgr, a.score))
            n_hard += hard
            wi = frame_weight(is_foggy(s), hard, a.fog, a.hard)
            if wi != 1.0:
                w[s.name] = wi
    except CompanionError as err:
        raise SystemExit(str(err)) from None
    if a.fog != 1.0 and n_fog_known == 0:
        raise SystemExit(f"{a.data}: --fog needs the frame meta files (meta/<stem>.json with fog_visibility_m)")
    if det is not None:
        print(f"{n_hard} of {n} frames hard for {a.model} at score >= {a.score}", flush=True)
    out = Path(a.out)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(w, indent=0, sort_keys=True))
    tmp.replace(out)
    print(f"{len(w)} of {n} frames weigh other than 1 -> {out}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
