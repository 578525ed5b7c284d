"""``companion bench detector [--model M.onnx ...]``: onnxruntime latency, side by side, median of N runs.

Each model gets its own session (``--threads`` intra-op threads); the runs are interleaved round-robin so
every model sees the same machine load. The input is an 848x480 frame letterboxed to each model's input size.
``bench/bench_detector.py`` adds the unfused export and the n-scale YOLOv8n-OBB graph (needs torch).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench_command", metavar="WHAT", required=True)
    d = bsub.add_parser("detector", help="detector latency (onnxruntime), median over --runs")
    d.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="M.onnx",
        help="model to time (repeatable; default: the shipped model)",
    )
    d.add_argument("--runs", type=int, default=100)
    d.add_argument("--warmup", type=int, default=10)
    d.add_argument("--threads", type=int, default=2)
    d.add_argument(
        "--spin-wait",
        choices=("off", "on", "both"),  # companion.infer.bench.SPIN_CHOICES (not imported at start-up)
        default="off",
        help="onnxruntime intra-op spinning (detector.spin_wait; default off as configured); both: each "
        "model timed with each setting in the same run",
    )
    d.add_argument(
        "--full",
        action="store_true",
        help="time detect() (letterbox + network + decode + NMS) instead of the network alone",
    )
    d.add_argument("--json", default=None)
    d.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from companion.errors import CompanionError, first_line
    from companion.infer.bench import bench_models, spin_settings
    from companion.infer.detector import shipped_model_path
    from companion.outputs import check_output_file, json_text, write_text_atomic

    if args.runs < 1 or args.warmup < 0 or not 1 <= args.threads <= 64:
        raise CompanionError(f"--runs, --warmup, --threads: expected >= 1, >= 0, 1 to 64, got {args.runs}, "
                             f"{args.warmup}, {args.threads}")
    models = [Path(m) for m in args.model] or [shipped_model_path()]
    if args.json:
        check_output_file(args.json, inputs=models, atomic=True)
    import onnxruntime as ort

    for m in models:
        if not m.is_file():
            raise CompanionError(f"{m}: model not found")
        try:
            ort.InferenceSession(str(m), providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own exception types, several lines long
            raise CompanionError(f"{m}: not a loadable ONNX model ({first_line(err, 200)})") from err
    spins = spin_settings(args.spin_wait)
    res = bench_models(
        [m for _ in spins for m in models],
        runs=args.runs,
        warmup=args.warmup,
        threads=args.threads,
        full=args.full,
        spin_wait=[s for s in spins for _ in models],
    )
    for r in res:
        print(
            f"{r['model']}: median {r['median_ms']:.2f} ms  p90 {r['p90_ms']:.2f} ms  "
            f"({r['runs']} runs, {r['threads']} threads, spinning {'on' if r['spin_wait'] else 'off'}, "
            f"input {r['input_w']}x{r['input_h']}, {r['size_mb']:.2f} MB)"
        )
    if args.json:
        write_text_atomic(args.json, json_text(res, indent=1))
    return 0
