"""Detector latency side by side (table 3 of the paper, on this machine), onnxruntime, 640x384 input.

Times, interleaved round-robin in one process with the same thread count: the shipped fused model, its
unfused export (same weights, RepConv branches and BN kept), the n-scale YOLOv8n-OBB C2f graph (width 0.25,
depth 0.33; random weights, latency only), when given the C2f ablation model and other ONNX graphs (say an
ultralytics ``yolov8n-obb`` export), each with onnxruntime's intra-op spinning off (``detector.spin_wait:
false``, the configured default) and on (onnxruntime's default), in one run: models take turns in blocks,
each spinning setting in its own phase (``companion.infer.bench.bench_models``). Also reports parameters
and file sizes.

    python bench/bench_detector.py --ckpt /work/det/runs/rep/best.pt \\
        [--c2f-ckpt /work/det/runs/c2f/best.pt] [--onnx ultralytics=yolov8n-obb.onnx] \\
        --runs 200 --threads 2 --json bench_detector.json
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from export_onnx import export_model, load_checkpoint  # noqa: E402
from rbyolo import ModelSpec, OBBModel, count_parameters  # noqa: E402

from companion.infer.bench import SPIN_CHOICES, bench_models, spin_settings  # noqa: E402
from companion.infer.detector import shipped_model_path  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="checkpoint of the shipped model (for its unfused export)")
    ap.add_argument("--model", default=None, help="fused model to time (default: the shipped one)")
    ap.add_argument("--c2f-ckpt", default=None, help="checkpoint of the C2f ablation model (optional)")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--spin-wait", choices=SPIN_CHOICES, default="both",
                    help="onnxruntime intra-op spinning: off (detector.spin_wait default), on, or both")
    ap.add_argument("--onnx", action="append", default=[], metavar="NAME=PATH",
                    help="another YOLOv8-OBB-layout ONNX graph to time beside (repeatable)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    tmp = Path(tempfile.mkdtemp(prefix="bench_det_"))
    fused = Path(args.model) if args.model else shipped_model_path()
    model, _ = load_checkpoint(args.ckpt)
    rows: list[tuple[str, Path, int]] = []
    n_train = count_parameters(model)
    unfused = export_model(copy.deepcopy(model), tmp / "unfused.onnx", fuse=False)
    n_fused = count_parameters(copy.deepcopy(model).fuse())
    rows.append(("shipped RB (fused)", fused, n_fused))
    rows.append(("shipped RB (unfused export)", unfused, n_train))
    base = OBBModel(ModelSpec(block="c2f", width=0.25, depth=0.33)).eval()
    n_base = count_parameters(base)
    rows.append(
        ("YOLOv8n-OBB C2f n-scale (random weights)", export_model(base, tmp / "yolov8n_obb.onnx"), n_base)
    )
    if args.c2f_ckpt:
        cm, _ = load_checkpoint(args.c2f_ckpt)
        rows.append(
            (
                "C2f ablation, same width/depth (fused BN)",
                export_model(cm, tmp / "c2f_ablation.onnx"),
                count_parameters(cm),
            )
        )
    for spec in args.onnx:
        name, sep, path = spec.partition("=")
        if not sep or not Path(path).is_file():
            print(f"--onnx {spec}: expected NAME=PATH of an existing ONNX file", file=sys.stderr)
            return 2
        rows.append((name, Path(path), _onnx_params(Path(path))))
    spins = spin_settings(args.spin_wait)
    res = bench_models(
        [p for _ in spins for _, p, _ in rows],
        runs=args.runs,
        warmup=args.warmup,
        threads=args.threads,
        spin_wait=[s for s in spins for _ in rows],
    )
    out = []
    for k, spin in enumerate(spins):
        print(f"-- {args.threads} onnxruntime thread(s), intra-op spinning {'on' if spin else 'off'}")
        part = res[k * len(rows) : (k + 1) * len(rows)]
        for (name, _, npar), r in zip(rows, part, strict=True):
            r = {"name": name, "params": npar, **r}
            out.append(r)
            print(
                f"{name:45s} median {r['median_ms']:7.2f} ms  p90 {r['p90_ms']:7.2f} ms  "
                f"params {npar / 1e6:5.2f} M  file {r['size_mb']:6.2f} MB"
            )
        base_ms = part[2]["median_ms"]
        extra = "".join(
            f"; over {name}: {r['median_ms'] / part[0]['median_ms']:.2f}x"
            for (name, _, _), r in zip(rows[3:], part[3:], strict=True)
            if not name.startswith("C2f ablation")
        )
        print(
            f"speed-up of the shipped fused model over the n-scale YOLOv8n-OBB graph: "
            f"{base_ms / part[0]['median_ms']:.2f}x; "
            f"fused over unfused: {part[1]['median_ms'] / part[0]['median_ms']:.2f}x{extra}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def _onnx_params(path: Path) -> int:
    import onnx

    return int(sum(int(np.prod(t.dims)) for t in onnx.load(str(path)).graph.initializer))


if __name__ == "__main__":
    sys.exit(main())
