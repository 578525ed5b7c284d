"""Export an OBBModel checkpoint (or a fresh model) to ONNX in the ultralytics YOLOv8-OBB layout.

Output ``output0`` is (1, 4 + nc + 1, N): cx, cy, w, h in input pixels, sigmoid class scores, angle (rad).
Input ``images`` is (1, 3, H, W) float32 RGB in [0, 1]. The fused export has no BatchNormalization node.

    python tools/export_onnx.py --ckpt runs/rep/best.pt --out companion/data/sleeve_obb.onnx [--no-fuse]
    python tools/export_onnx.py --random --block c2f --width 0.25 --depth 0.33 --out /tmp/yolov8n_obb.onnx

The input size is fixed (anchors are baked into the graph); export once per deployment size.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rbyolo import ModelSpec, OBBModel

__all__ = ["export_model", "load_checkpoint", "main", "save_init_checkpoint"]


def load_checkpoint(path: str | Path) -> tuple[OBBModel, dict[str, Any]]:
    ck = torch.load(str(path), map_location="cpu", weights_only=False)
    model = OBBModel(ModelSpec(**ck["spec"]))
    model.load_state_dict(ck["ema"] if ck.get("ema") is not None else ck["model"])
    model.eval()
    return model, ck


def save_init_checkpoint(model: OBBModel, out: str | Path, info: dict[str, Any]) -> Path:
    """A checkpoint ``train_detector.py --init`` (and ``load_checkpoint``) takes: the weights as model and EMA."""
    sd = model.state_dict()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"spec": model.spec.to_dict(), "model": sd, "ema": sd, "info": info}, out)
    return out


def export_model(
    model: OBBModel,
    out: str | Path,
    imgsz: tuple[int, int] = (384, 640),
    fuse: bool = True,
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write ``model`` (fused first unless ``fuse=False``) to ``out``; returns the path."""
    import onnx

    model = model.eval()
    if fuse:
        model.fuse()
    x = torch.zeros(1, 3, imgsz[0], imgsz[1])
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (x,),
            buf,  # type: ignore[arg-type]  # a file-like object works; the stub names paths only
            input_names=["images"],
            output_names=["output0"],
            opset_version=17,
            do_constant_folding=True,
            dynamo=False,
        )
    m = onnx.load_from_string(buf.getvalue())
    spec = model.spec
    meta = {
        "names": json.dumps({str(i): "sleeve" if i == 0 else f"class{i}" for i in range(spec.nc)}),
        "task": "obb",
        "stride": "32",
        "imgsz": json.dumps(list(imgsz)),
        "spec": json.dumps(spec.to_dict()),
        "fused": str(bool(fuse)),
    }
    meta.update(metadata or {})
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(out))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", help="checkpoint from tools/train_detector.py")
    ap.add_argument(
        "--random", action="store_true", help="export a randomly initialised model (latency only)"
    )
    ap.add_argument("--block", default="c2f", choices=("rep", "c2f"))
    ap.add_argument("--width", type=float, default=0.25)
    ap.add_argument("--depth", type=float, default=0.33)
    ap.add_argument("--head-ch", type=int, default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--imgsz", type=int, nargs=2, default=(384, 640), metavar=("H", "W"))
    ap.add_argument("--no-fuse", action="store_true", help="keep BN and RepConv branches (unfused export)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    if args.ckpt:
        model, _ = load_checkpoint(args.ckpt)
    elif args.random:
        model = OBBModel(
            ModelSpec(block=args.block, width=args.width, depth=args.depth, head_ch=args.head_ch)
        )
        model.eval()
    else:
        ap.error("give --ckpt or --random")
    path = export_model(model, args.out, tuple(args.imgsz), fuse=not args.no_fuse)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
