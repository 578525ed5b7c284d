"""Recover a trainable checkpoint from a fused ONNX export (the only weights the repository ships).

Training continues from a checkpoint (``train_detector.py --init``), but checkpoints are run outputs and
are not kept; the shipped ``sleeve_obb.onnx`` is. Fusing folds every BatchNorm into its conv and sums each
RepConv's three branches into one 3x3 kernel (paper eq. 2-5), which cannot be undone exactly, but it can be
undone *functionally*: an unfused model that computes the same outputs, with every branch trainable.

- A fused conv ``y = W * x + b`` becomes ``BN(W * x)`` with BN's running statistics set to the measured
  per-channel mean and variance of ``W * x`` on calibration images, and ``gamma = sqrt(var + eps)``,
  ``beta = mean + b``. In eval mode that is ``W * x + b`` exactly, whatever the statistics; in training
  mode BN normalises by the batch's statistics, which the calibrated ones make close to the identity too.
- In a RepConv the fused kernel goes to the 3x3 branch; the 1x1 branch keeps a fresh random kernel and the
  identity branch its BN, both with ``gamma = beta = 0``: they add exactly zero, and since their
  normalised inputs are not zero, their gammas get gradients and training grows them (the zero-gamma
  initialisation of residual branches).
- Plain convs (the head's output layers) and the DFL bins are copied as they are.

    python tools/unfuse.py --onnx companion/data/sleeve_obb.onnx --calib /work/det/train --out init.pt

The command checks its result: the checkpoint's fused export must reproduce the ONNX model's outputs on the
calibration images (printed: the largest difference), and it prints how far training-mode outputs (batch
statistics) are from eval-mode ones.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

from export_onnx import save_init_checkpoint
from rbyolo import CBS, ModelSpec, OBBModel, RepConv

__all__ = ["fused_from_onnx", "main", "unfuse"]


def fused_from_onnx(path: str | Path) -> OBBModel:
    """The fused ``OBBModel`` whose weights are the ONNX file's initialisers (named as its state dict)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    meta = {p.key: p.value for p in m.metadata_props}
    if "spec" not in meta:
        raise ValueError(f"{path}: no 'spec' metadata (not written by tools/export_onnx.py)")
    if meta.get("fused") != "True":
        raise ValueError(f"{path}: not a fused export (metadata fused={meta.get('fused')!r})")
    model = OBBModel(ModelSpec(**json.loads(meta["spec"]))).eval().fuse()
    # The exporter names initialisers after the state dict, but merges equal tensors under one name (the
    # head's output biases before training are all equal), so the convs are matched by execution order,
    # the order the trace wrote the Conv nodes in, and checked by shape and by name where it is kept.
    order: list[str] = []
    hooks = [
        mod.register_forward_hook(lambda _m, _i, _o, n=name: order.append(n))
        for name, mod in model.named_modules()
        if isinstance(mod, nn.Conv2d) and not name.startswith("head.dfl.")
    ]
    imgsz = json.loads(meta.get("imgsz", "[384, 640]"))
    with torch.no_grad():
        model(torch.zeros(1, 3, int(imgsz[0]), int(imgsz[1])))
    for h in hooks:
        h.remove()
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    for n in m.graph.node:  # the merged duplicates are Identity nodes of the one initialiser kept
        if n.op_type == "Identity" and n.input[0] in inits:
            inits[n.output[0]] = inits[n.input[0]]
    convs = [n for n in m.graph.node if n.op_type == "Conv"]
    if len(convs) != len(order):
        raise ValueError(f"{path}: {len(convs)} Conv nodes, the spec's fused graph has {len(order)}")
    sd = model.state_dict()
    for name, node in zip(order, convs, strict=True):
        for k, inp in zip((f"{name}.weight", f"{name}.bias"), node.input[1:3], strict=True):
            if inp not in inits:
                raise ValueError(f"{path}: Conv node {node.name}: input {inp} is not an initialiser")
            a = torch.from_numpy(inits[inp].copy())
            if a.shape != sd[k].shape or (inp in sd and inp != k):
                raise ValueError(f"{path}: Conv node {node.name} ({inp}, {tuple(a.shape)}) does not match {k}")
            sd[k] = a
    model.load_state_dict(sd)
    return model


Stats = dict[str, tuple[torch.Tensor, torch.Tensor]]


@torch.no_grad()
def _pre_bias_stats(fused: OBBModel, images: torch.Tensor, batch: int = 8) -> Stats:
    """Per fused conv (by module name): per-channel mean and variance of its output without the bias."""
    acc: dict[str, tuple[torch.Tensor, torch.Tensor, int]] = {}

    def hook(name: str, m: nn.Conv2d, out: torch.Tensor) -> None:
        assert m.bias is not None
        y = (out - m.bias.view(1, -1, 1, 1)).double()
        s1, s2, n = acc.get(name, (torch.zeros(y.shape[1], dtype=torch.float64), torch.zeros_like(y[0, :, 0, 0]), 0))
        acc[name] = (s1 + y.sum((0, 2, 3)), s2 + (y * y).sum((0, 2, 3)), n + y.shape[0] * y.shape[2] * y.shape[3])

    hooks = [
        mod.register_forward_hook(lambda m, _i, out, name=name: hook(name, m, out))
        for name, mod in fused.named_modules()
        if isinstance(mod, nn.Conv2d) and (name.endswith(".conv") or name.endswith(".fused")) and mod.bias is not None
    ]
    try:
        for i in range(0, len(images), batch):
            fused(images[i : i + batch])
    finally:
        for h in hooks:
            h.remove()
    out: Stats = {}
    for name, (s1, s2, n) in acc.items():
        mean = s1 / n
        out[name] = (mean.float(), (s2 / n - mean * mean).clamp_min(0.0).float())
    return out


@torch.no_grad()
def _set_bn(bn: nn.BatchNorm2d, mean: torch.Tensor, var: torch.Tensor, bias: torch.Tensor) -> None:
    assert bn.running_mean is not None and bn.running_var is not None
    bn.running_mean.copy_(mean)
    bn.running_var.copy_(var)
    bn.weight.copy_(torch.sqrt(var + bn.eps))
    bn.bias.copy_(mean + bias)


@torch.no_grad()
def _zero_branch(bn: nn.BatchNorm2d) -> None:
    assert bn.running_mean is not None and bn.running_var is not None
    bn.weight.zero_()
    bn.bias.zero_()
    bn.running_mean.zero_()
    bn.running_var.fill_(1.0)


@torch.no_grad()
def unfuse(fused: OBBModel, images: torch.Tensor, seed: int = 0) -> OBBModel:
    """An unfused model computing what ``fused`` computes (eval mode: exactly), calibrated on ``images``."""
    if not fused.is_fused:
        raise ValueError("unfuse needs a fused model")
    stats = _pre_bias_stats(fused.eval(), images)
    torch.manual_seed(seed)
    model = OBBModel(fused.spec)
    fmods = dict(fused.named_modules())
    for name, mod in model.named_modules():
        if isinstance(mod, CBS):
            src = fmods[f"{name}.conv"]
            assert isinstance(src, nn.Conv2d) and src.bias is not None and mod.bn is not None
            mod.conv.weight.copy_(src.weight)
            _set_bn(mod.bn, *stats[f"{name}.conv"], src.bias)
        elif isinstance(mod, RepConv):
            src = fmods[f"{name}.fused"]
            assert isinstance(src, nn.Conv2d) and src.bias is not None
            mod.conv3.weight.copy_(src.weight)
            _set_bn(mod.bn3, *stats[f"{name}.fused"], src.bias)
            _zero_branch(mod.bn1)
            if mod.bn0 is not None:
                _zero_branch(mod.bn0)
    # what fusing leaves alone: the head's plain output convs and the DFL bins
    fsd = fused.state_dict()
    sd = model.state_dict()
    for i in range(fused.head.nl):
        for seq in ("cv2", "cv3", "cv4"):
            k = f"head.{seq}.{i}.2"
            sd[f"{k}.weight"] = fsd[f"{k}.weight"].clone()
            sd[f"{k}.bias"] = fsd[f"{k}.bias"].clone()
    sd["head.dfl.conv.weight"] = fsd["head.dfl.conv.weight"].clone()
    model.load_state_dict(sd)
    return model.eval()


def _calibration_batches(root: Path, n: int, crops: int, crop: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Training-like crops of the first ``n`` frames of ``root`` (``train_detector.sample_batch``: the batch
    statistics training will see) and the first 8 whole letterboxed frames (to check the result on)."""
    from train_detector import load_split, sample_batch

    if not sorted((root / "images").glob("*.png")):
        raise SystemExit(f"{root}/images: no .png images to calibrate on")
    imgs, boxes, _, _ = load_split(root, limit=n)
    rng = np.random.default_rng(seed)
    x, _ = sample_batch(rng, imgs, boxes, crops, crop)
    whole = torch.stack([torch.from_numpy(im[:, :, ::-1].copy()).permute(2, 0, 1) for im in imgs[:8]])
    return x, whole.float().div_(255.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", required=True, help="fused export (tools/export_onnx.py)")
    ap.add_argument("--calib", required=True, help="data set directory with images/ (training frames)")
    ap.add_argument("--n", type=int, default=200, help="frames to draw calibration crops from")
    ap.add_argument("--crops", type=int, default=128, help="calibration crops")
    ap.add_argument("--crop", type=int, default=384, help="crop size (as train_detector.py --crop)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        fused = fused_from_onnx(args.onnx)
    except (ValueError, OSError) as e:
        raise SystemExit(str(e)) from None
    crops, x = _calibration_batches(Path(args.calib), args.n, args.crops, args.crop, args.seed)
    model = unfuse(fused, crops, args.seed)

    import onnxruntime as ort

    sess = ort.InferenceSession(args.onnx, providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = np.concatenate([sess.run(None, {"images": x[i : i + 1].numpy()})[0] for i in range(min(8, len(x)))])
        got = model.eval()(x[: len(ref)]).numpy()
        again = copy.deepcopy(model).eval().fuse()(x[: len(ref)]).numpy()
        ev = model.head.raw(model.features(crops[:8]))
        tr = copy.deepcopy(model).train()(crops[:8])  # (moves BN's running statistics: on a copy)
    d_eval = float(np.abs(got - ref).max())
    d_fused = float(np.abs(again - ref).max())
    d_train = float((tr["cls"] - ev["cls"]).abs().max())
    print(f"eval outputs vs {args.onnx}: max |diff| {d_eval:.2e}; fused again and run: {d_fused:.2e}")
    print(f"training-mode class logits vs eval-mode (batch statistics of 8 crops): max |diff| {d_train:.3f}")
    if d_fused > 1e-2:
        raise SystemExit(f"{args.onnx}: the unfused model does not reproduce the export (max |diff| {d_fused:.3g})")
    info = {
        "unfused_from": str(args.onnx),
        "calibration": f"{args.calib}: {len(crops)} crops of {args.crop} from {args.n} frames, seed {args.seed}",
    }
    print(f"wrote {save_init_checkpoint(model, args.out, info)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
