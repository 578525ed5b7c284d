"""Widen a trained RB-YOLOv8-OBB model without changing what it computes (Net2Net-style, zero-initialised).

The detector underfits at width 0.125 (the same mAP on its training frames as on held-out ones), and a
wider model trained from scratch needs more CPU hours than it has. So: build the wider model, put every
old weight where its channel now lives, and give every new channel zero incoming weights. A new channel
then carries exactly zero everywhere (zero conv, BatchNorm with beta 0, SiLU(0) = 0), so the wider model
computes the old outputs to float precision, in eval mode and in training mode (batch statistics of the
old channels are untouched). The new channels' outgoing weights keep their random initialisation: they
multiply zeros, and they give the new channels a gradient, so training grows them from the old optimum.

Channel layout: a tensor's old channel k moves to new index k, except in a concatenation, where each part
keeps its own offset (``cat(a, b)``: a's channels at 0.., b's at ``a_new``..), and SPPF's four pooled copies.

    python tools/widen.py --ckpt runs/rep_s2/best.pt --width 0.1875 --head-ch 48 --out runs/wide/init.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, cast

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

from export_onnx import save_init_checkpoint
from rbyolo import CBS, SPPF, ModelSpec, OBBModel, RepBlock, RepConv

__all__ = ["main", "widen"]

Map = torch.Tensor  # old channel index -> new channel index


def _a(old: int) -> Map:
    return torch.arange(old)


def _cat(*parts: tuple[int, int]) -> Map:
    """Concatenation of parts given as (old channels, new channels)."""
    out, off = [], 0
    for old, new in parts:
        out.append(torch.arange(old) + off)
        off += new
    return torch.cat(out)


@torch.no_grad()
def _conv(old: nn.Conv2d, new: nn.Conv2d, imap: Map, omap: Map) -> None:
    if old.groups != 1 or new.groups != 1:
        raise ValueError("grouped convolutions are not supported")
    w = new.weight
    keep = torch.zeros(w.shape[0], dtype=torch.bool)
    keep[omap] = True
    w[~keep] = 0.0  # new output channels: no incoming weight, so they stay exactly zero
    rows = w[omap]  # old output channels; their columns of new (zero) inputs keep the random init
    rows[:, imap] = old.weight
    w[omap] = rows
    if old.bias is not None:
        assert new.bias is not None
        new.bias.zero_()
        new.bias[omap] = old.bias


@torch.no_grad()
def _bn(old: nn.BatchNorm2d, new: nn.BatchNorm2d, cmap: Map) -> None:
    assert new.running_mean is not None and new.running_var is not None
    assert old.running_mean is not None and old.running_var is not None
    new.weight.fill_(1.0)
    new.bias.zero_()
    new.running_mean.zero_()
    new.running_var.fill_(1.0)
    new.weight[cmap] = old.weight
    new.bias[cmap] = old.bias
    new.running_mean[cmap] = old.running_mean
    new.running_var[cmap] = old.running_var
    if old.num_batches_tracked is not None and new.num_batches_tracked is not None:
        new.num_batches_tracked.copy_(old.num_batches_tracked)


def _cbs(old: CBS, new: CBS, imap: Map, omap: Map) -> None:
    if old.bn is None or new.bn is None:
        raise ValueError("widen the training (unfused) model")
    _conv(old.conv, new.conv, imap, omap)
    _bn(old.bn, new.bn, omap)


def _repconv(old: RepConv, new: RepConv, imap: Map, omap: Map) -> None:
    if old.fused is not None:
        raise ValueError("widen the training (unfused) model")
    _conv(old.conv3, new.conv3, imap, omap)
    _bn(old.bn3, new.bn3, omap)
    _conv(old.conv1, new.conv1, imap, omap)
    _bn(old.bn1, new.bn1, omap)
    if (old.bn0 is None) != (new.bn0 is None):
        raise ValueError("identity branches differ")
    if old.bn0 is not None and new.bn0 is not None:
        _bn(old.bn0, new.bn0, imap)


def _block(old: nn.Module, new: nn.Module, imap: Map, omap: Map) -> None:
    if not (isinstance(old, RepBlock) and isinstance(new, RepBlock)):
        raise ValueError("only the RepBlock (block='rep') model can be widened")
    units_old, units_new = list(old.m), list(new.m)
    if len(units_old) != len(units_new):
        raise ValueError("depth differs")
    for k, (uo, un) in enumerate(zip(units_old, units_new, strict=True)):
        assert isinstance(uo, RepConv) and isinstance(un, RepConv)
        _repconv(uo, un, imap if k == 0 else omap, omap)


def _sppf(old: SPPF, new: SPPF, imap: Map, omap: Map) -> None:
    c_old, c_new = old.cv1.conv.out_channels, new.cv1.conv.out_channels
    _cbs(old.cv1, new.cv1, imap, _a(c_old))
    _cbs(old.cv2, new.cv2, _cat(*[(c_old, c_new)] * 4), omap)


def widen(model: OBBModel, width: float, head_ch: int, stem_ch: int | None = None) -> OBBModel:
    """A model of ``width`` / ``head_ch`` (and ``stem_ch`` channels in the first conv; None: as ``model``)
    that computes what ``model`` computes (see the module doc)."""
    s = model.spec
    if s.block != "rep":
        raise ValueError("only the RepBlock (block='rep') model can be widened")
    if width < s.width or (s.head_ch is not None and head_ch < s.head_ch):
        raise ValueError(f"cannot narrow: width {s.width} -> {width}, head_ch {s.head_ch} -> {head_ch}")
    if s.head_ch is None:
        raise ValueError("the model must have an explicit head_ch")
    spec = ModelSpec(**{**s.to_dict(), "width": width, "head_ch": head_ch,
                         "stem_ch": s.stem_ch if stem_ch is None else stem_ch})
    new = OBBModel(spec).train(model.training)
    o, n = model, new
    if new.b0.conv.out_channels < model.b0.conv.out_channels:
        raise ValueError(
            f"cannot narrow the stem: {model.b0.conv.out_channels} -> {new.b0.conv.out_channels} channels"
        )

    def c(mod: nn.Module) -> int:
        if isinstance(mod, CBS):
            return int(mod.conv.out_channels)
        if isinstance(mod, RepBlock):
            return cast(RepConv, mod.m[0]).c2
        raise TypeError(type(mod))

    def oc(name: str) -> tuple[int, int]:
        return c(getattr(o, name)), c(getattr(n, name))

    _cbs(o.b0, n.b0, _a(3), _a(oc("b0")[0]))
    _cbs(o.b1, n.b1, _a(oc("b0")[0]), _a(oc("b1")[0]))
    _block(o.b2, n.b2, _a(oc("b1")[0]), _a(oc("b2")[0]))
    _cbs(o.b3, n.b3, _a(oc("b2")[0]), _a(oc("b3")[0]))
    _block(o.b4, n.b4, _a(oc("b3")[0]), _a(oc("b4")[0]))
    _cbs(o.b5, n.b5, _a(oc("b4")[0]), _a(oc("b5")[0]))
    _block(o.b6, n.b6, _a(oc("b5")[0]), _a(oc("b6")[0]))
    _cbs(o.b7, n.b7, _a(oc("b6")[0]), _a(oc("b7")[0]))
    _block(o.b8, n.b8, _a(oc("b7")[0]), _a(oc("b8")[0]))
    p5 = (o.b9.cv2.conv.out_channels, n.b9.cv2.conv.out_channels)
    _sppf(o.b9, n.b9, _a(oc("b8")[0]), _a(p5[0]))
    p4, p3 = oc("b6"), oc("b4")
    h12 = oc("n12")
    _block(o.n12, n.n12, _cat(p5, p4), _a(h12[0]))
    o15 = oc("n15")
    _block(o.n15, n.n15, _cat(h12, p3), _a(o15[0]))
    n16 = oc("n16")
    _cbs(o.n16, n.n16, _a(o15[0]), _a(n16[0]))
    o18 = oc("n18")
    _block(o.n18, n.n18, _cat(n16, h12), _a(o18[0]))
    n19 = oc("n19")
    _cbs(o.n19, n.n19, _a(o18[0]), _a(n19[0]))
    o21 = oc("n21")
    _block(o.n21, n.n21, _cat(n19, p5), _a(o21[0]))
    feats = (o15[0], o18[0], o21[0])
    for branch in ("cv2", "cv3", "cv4"):
        for lvl in range(len(feats)):
            so, sn = getattr(o.head, branch)[lvl], getattr(n.head, branch)[lvl]
            hid = so[0].conv.out_channels
            _cbs(so[0], sn[0], _a(feats[lvl]), _a(hid))
            _cbs(so[1], sn[1], _a(hid), _a(hid))
            _conv(so[2], sn[2], _a(hid), _a(so[2].out_channels))
    return new


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="trained checkpoint (its EMA weights are widened)")
    ap.add_argument("--width", type=float, required=True)
    ap.add_argument("--head-ch", type=int, required=True)
    ap.add_argument("--stem-ch", type=int, default=None,
                    help="channels of the first conv (default: as the checkpoint; the width rule gives 8 at 0.125)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    ck: dict[str, Any] = torch.load(args.ckpt, map_location="cpu", weights_only=False)
    model = OBBModel(ModelSpec(**ck["spec"]))
    model.load_state_dict(ck["ema"] if ck.get("ema") is not None else ck["model"])
    wide = widen(model.eval(), args.width, args.head_ch, args.stem_ch)
    info = {**ck.get("info", {}), "widened_from": str(args.ckpt), "widened_spec": ck["spec"]}
    save_init_checkpoint(wide, args.out, info)
    print(
        f"{args.ckpt} ({ck['spec']['width']}/{ck['spec']['head_ch']}/{ck['spec'].get('stem_ch')}) -> "
        f"{args.out} ({args.width}/{args.head_ch}/{args.stem_ch})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
