"""``companion eval detector [--model M.onnx] [--data DIR] [--json OUT]``: precision, recall, mAP@0.5."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.commands.eval_cmd import get_eval_subparsers


def register(sub: Any) -> None:
    esub = get_eval_subparsers(sub)
    p = esub.add_parser("detector", help="precision, recall and mAP@0.5 (rotated IoU) of the detector")
    p.add_argument("--model", default=None, help="ONNX model (default: the configured / shipped model)")
    p.add_argument(
        "--data",
        default=None,
        help="labelled set in the ultralytics OBB format (images/, labels/); default: 500 held-out "
        "synthetic frames (seed 900001, never used in training)",
    )
    p.add_argument("--config", default=None, help="configuration file (detector section)")
    p.add_argument("--n", type=int, default=None, help="use only the first N images")
    p.add_argument("--iou", type=float, default=0.5, help="IoU threshold for a match (default 0.5)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: configuration)")
    p.add_argument("--json", default=None, help="write the results as JSON here")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from companion.config import Config, load_config
    from companion.errors import CompanionError
    from companion.evaluation.detector_eval import (
        HELD_OUT_N,
        HELD_OUT_SEED,
        evaluate_detector,
        load_labelled_dir,
        synthetic_held_out,
    )
    from companion.infer.detector import Detector
    from companion.outputs import check_output_file, json_text, write_text_atomic

    if args.n is not None and args.n < 1:
        raise CompanionError(f"--n: expected a positive number of images, got {args.n}")
    if not 0.0 < args.iou <= 1.0:
        raise CompanionError(f"--iou: expected a threshold in (0, 1], got {args.iou}")
    if args.threads is not None and not 1 <= args.threads <= 64:
        raise CompanionError(f"--threads: expected 1 to 64, got {args.threads}")
    if args.json:
        check_output_file(args.json, inputs=(args.model, args.config), atomic=True)
        if args.data and Path(args.data).is_dir() and Path(args.json).resolve().is_relative_to(
                Path(args.data).resolve()):
            raise CompanionError(f"{args.json}: is inside the data set being read ({args.data}); "
                                 "write the output elsewhere")
    cfg = load_config(args.config).detector if args.config else Config().detector
    if args.threads:
        cfg = replace(cfg, threads=args.threads)
    det = Detector(args.model, cfg)
    if args.data:
        samples = load_labelled_dir(args.data, args.n, cfg.num_classes, cfg.class_id)
        source = str(args.data)
    else:
        samples = synthetic_held_out(args.n or HELD_OUT_N, HELD_OUT_SEED)
        source = f"synthetic held-out seed {HELD_OUT_SEED}, frames 0..{len(samples) - 1}"
    ev = evaluate_detector(det, samples, iou_threshold=args.iou)
    d = ev.to_dict()
    d["model"] = str(det.model_path)
    d["data"] = source
    print(
        f"{det.model_path.name} on {source}: {ev.n_images} images, {ev.n_truth} sleeves: "
        f"precision {ev.precision:.4f} recall {ev.recall:.4f} mAP@0.5 {ev.map50:.4f} "
        f"(score >= {ev.score_threshold:g}, IoU >= {ev.iou_threshold:g}; ultralytics' AP; COCO 101-point "
        f"AP {ev.map50_coco:.4f})"
    )
    by: dict[str, Any] = d.get("by_distance") or {}  # type: ignore[assignment]
    for k, v in by.items():
        print(f"  {k}: {v['n_truth']} sleeves, recall {v['recall']:.3f}, mAP@0.5 {v['map50']:.3f}")
    vis: dict[str, Any] = d.get("by_visibility") or {}  # type: ignore[assignment]
    for k, v in vis.items():
        print(f"  {k}: {v['n_truth']} sleeves, recall {v['recall']:.3f}, mAP@0.5 {v['map50']:.3f}")
    pos: dict[str, Any] = d.get("recall_by_position") or {}  # type: ignore[assignment]
    for k, v in pos.items():
        print(f"  {k} (border: the box reaches within 2 px of the image edge): {v['n_truth']} sleeves, "
              f"recall {v['recall']:.3f}")
    ig: dict[str, Any] = d.get("ignoring_unlabelled") or {}  # type: ignore[assignment]
    if ig:
        print(f"  ignoring the {ig['n_unlabelled']} unlabelled sleeves in view (below the labelling rule): precision "
              f"{ig['precision']:.4f} recall {ig['recall']:.4f} mAP@0.5 {ig['map50']:.4f} ({ig['fp']} false "
              f"positives left)")
    if args.json:
        write_text_atomic(args.json, json_text(d, indent=1))
        print(f"wrote {args.json}", file=sys.stdout)
    return 0
