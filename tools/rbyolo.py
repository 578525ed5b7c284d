"""RB-YOLOv8n-OBB in PyTorch (paper section 3.1.1, equations 1-5) and the YOLOv8n-OBB (C2f) baseline.

One class ``OBBModel`` builds either layout from the YOLOv8 OBB configuration (backbone P1..P5 + SPPF,
PAN-FPN neck, decoupled OBB head at strides 8/16/32) with width and depth multipliers:

- ``block="c2f"``: the standard YOLOv8-OBB layout (C2f blocks), the paper's baseline;
- ``block="rep"``: RB-YOLOv8n-OBB, every C2f replaced by a ``RepBlock`` of ``RepConv`` units
  (3x3 conv+BN, 1x1 conv+BN and, where shapes allow, an identity BN branch, summed, then SiLU).

``model.fuse()`` re-parameterises every RepConv into one 3x3 convolution exactly as in the paper:
eq. 2 folds each branch's BN into its convolution (W' = W * gamma / std, b' = beta - mu * gamma / std),
eq. 3 pads the 1x1 kernel to 3x3, eq. 4 builds the identity as a centred unit 3x3 kernel, eq. 5 sums the three
equivalent convolutions. It also folds the BN of every plain CBS conv, so the exported graph has no
BatchNormalization node at all.

The head regresses box side distances with DFL (``reg_max`` bins, as ultralytics) plus an angle and the class
scores. ``forward`` in eval mode returns the ultralytics YOLOv8-OBB export layout ``(B, 4 + nc + 1, N)``:
cx, cy, w, h in input pixels, sigmoid class scores, angle in radians. One deliberate difference from
ultralytics: the side distances are ``DFL - dfl_offset`` strides (default 0.5), so an anchor up to half a
stride outside a box can still predict it exactly: thin far-away sleeves (2-3 px wide) often have no anchor
centre inside them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "CBS",
    "DFL",
    "SPPF",
    "C2f",
    "ContrastStretch",
    "ModelSpec",
    "OBBHead",
    "OBBModel",
    "RepBlock",
    "RepConv",
    "build_model",
    "count_parameters",
    "fuse_conv_bn",
]


def make_divisible(x: float, divisor: int = 8) -> int:
    return int(math.ceil(x / divisor) * divisor)


def fuse_conv_bn(
    weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm2d
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper eq. 2: the weight and bias of one conv followed by BN (eval statistics)."""
    assert bn.running_var is not None and bn.running_mean is not None
    std = torch.sqrt(bn.running_var + bn.eps)
    t = bn.weight / std
    w = weight * t.reshape(-1, 1, 1, 1)
    b0 = bias if bias is not None else torch.zeros_like(bn.running_mean)
    b = bn.bias + (b0 - bn.running_mean) * t
    return w, b


class CBS(nn.Module):
    """Conv2d (no bias) + BatchNorm2d + SiLU; after ``fuse()`` a biased Conv2d + SiLU."""

    def __init__(
        self, c1: int, c2: int, k: int = 1, s: int = 1, p: int | None = None, g: int = 1, act: bool = True
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2 if p is None else p, groups=g, bias=False)
        self.bn: nn.BatchNorm2d | None = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act: nn.Module = nn.SiLU() if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bn is None:
            return self.act(self.conv(x))
        return self.act(self.bn(self.conv(x)))

    def fuse(self) -> None:
        if self.bn is None:
            return
        w, b = fuse_conv_bn(self.conv.weight, None, self.bn)
        conv = nn.Conv2d(
            self.conv.in_channels,
            self.conv.out_channels,
            cast(tuple[int, int], self.conv.kernel_size),
            cast(tuple[int, int], self.conv.stride),
            cast(tuple[int, int], self.conv.padding),
            groups=self.conv.groups,
            bias=True,
        )
        conv.weight.data.copy_(w)
        assert conv.bias is not None
        conv.bias.data.copy_(b)
        self.conv = conv
        self.bn = None


class RepConv(nn.Module):
    """RepVGG-style unit (paper fig. 5b, eq. 1): SiLU(BN(conv3x3 X) + BN(conv1x1 X) + BN(X)).

    The identity branch exists only when the input and output channels match and the stride is 1.
    """

    def __init__(self, c1: int, c2: int, s: int = 1) -> None:
        super().__init__()
        self.c1, self.c2, self.s = c1, c2, s
        self.conv3 = nn.Conv2d(c1, c2, 3, s, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.conv1 = nn.Conv2d(c1, c2, 1, s, 0, bias=False)
        self.bn1 = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.bn0: nn.BatchNorm2d | None = (
            nn.BatchNorm2d(c1, eps=1e-3, momentum=0.03) if c1 == c2 and s == 1 else None
        )
        self.fused: nn.Conv2d | None = None
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused is not None:
            return self.act(self.fused(x))
        y = self.bn3(self.conv3(x)) + self.bn1(self.conv1(x))
        if self.bn0 is not None:
            y = y + self.bn0(x)
        return self.act(y)

    def equivalent_kernel_bias(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Paper eq. 2-5: the single 3x3 kernel and bias equal to the three branches."""
        w3, b3 = fuse_conv_bn(self.conv3.weight, None, self.bn3)  # eq. 2, n = 3
        w1_3x3 = F.pad(self.conv1.weight, [1, 1, 1, 1])  # eq. 3: 1x1 padded to 3x3
        w1, b1 = fuse_conv_bn(w1_3x3, None, self.bn1)  # eq. 2, n = 1
        w, b = w3 + w1, b3 + b1
        if self.bn0 is not None:
            w0_id = torch.zeros(self.c1, self.c1, 3, 3, dtype=w3.dtype)  # eq. 4: centred unit kernel
            for i in range(self.c1):
                w0_id[i, i, 1, 1] = 1.0
            w0, b0 = fuse_conv_bn(w0_id, None, self.bn0)  # eq. 2, n = 0
            w, b = w + w0, b + b0
        return w, b  # eq. 5: W = W3 + W1 + W0, b = b3 + b1 + b0

    def fuse(self) -> None:
        if self.fused is not None:
            return
        w, b = self.equivalent_kernel_bias()
        conv = nn.Conv2d(self.c1, self.c2, 3, self.s, 1, bias=True)
        conv.weight.data.copy_(w)
        assert conv.bias is not None
        conv.bias.data.copy_(b)
        self.fused = conv
        for name in ("conv3", "bn3", "conv1", "bn1", "bn0"):
            if hasattr(self, name):
                delattr(self, name)
        self.bn0 = None


class RepBlock(nn.Module):
    """RepBlock (YOLOv6 style): RepConv(c1, c2) followed by n - 1 RepConv(c2, c2) (identity branches)."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = False) -> None:
        super().__init__()
        del shortcut  # same signature as C2f
        self.m = nn.Sequential(RepConv(c1, c2), *(RepConv(c2, c2) for _ in range(n - 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.m(x)
        return out


class Bottleneck(nn.Module):
    def __init__(self, c1: int, c2: int, shortcut: bool = True, e: float = 1.0) -> None:
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = CBS(c1, c_, 3, 1)
        self.cv2 = CBS(c_, c2, 3, 1)
        self.add = shortcut and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    """YOLOv8's C2f: CBS 1x1 -> split -> n Bottlenecks (each output kept) -> concat -> CBS 1x1."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = False, e: float = 0.5) -> None:
        super().__init__()
        self.c = int(c2 * e)
        self.cv1 = CBS(c1, 2 * self.c, 1, 1)
        self.cv2 = CBS((2 + n) * self.c, c2, 1)
        self.m = nn.ModuleList(Bottleneck(self.c, self.c, shortcut) for _ in range(n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = list(self.cv1(x).chunk(2, 1))
        for m in self.m:
            y.append(m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SPPF(nn.Module):
    def __init__(self, c1: int, c2: int, k: int = 5) -> None:
        super().__init__()
        c_ = c1 // 2
        self.cv1 = CBS(c1, c_, 1, 1)
        self.cv2 = CBS(c_ * 4, c2, 1, 1)
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.cv1(x)
        y1 = self.m(x)
        y2 = self.m(y1)
        return self.cv2(torch.cat((x, y1, y2, self.m(y2)), 1))


class DFL(nn.Module):
    """Distribution focal loss integral: softmax over ``reg_max`` bins, expectation of the bin index."""

    def __init__(self, reg_max: int = 16) -> None:
        super().__init__()
        self.reg_max = reg_max
        self.conv = nn.Conv2d(reg_max, 1, 1, bias=False).requires_grad_(False)
        self.conv.weight.data[:] = torch.arange(reg_max, dtype=torch.float32).view(1, reg_max, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 4 * reg_max, A) logits -> (B, 4, A) expected bin index per side.

        The same values as ultralytics' ``conv(x.view(b, 4, R, a).transpose(2, 1).softmax(1))``, written as
        a max-subtracted exp, two sums over the bin axis and a division: onnxruntime's Softmax over a
        non-innermost axis cost 3.3 of the fused model's 20.6 ms (profiled, 1 thread); these elementwise ops
        and reductions take 0.3 ms (a DFL-only graph: 2.9 ms -> 0.33 ms). The bin weights stay those of the
        1x1 conv, so checkpoints are unchanged."""
        b, _, a = x.shape
        x = x.view(b, 4, self.reg_max, a)
        e = (x - x.amax(2, keepdim=True)).exp()
        w = self.conv.weight.view(1, 1, self.reg_max, 1)
        out: torch.Tensor = (e * w).sum(2) / e.sum(2)
        return out

    def forward_reference(self, x: torch.Tensor) -> torch.Tensor:
        """The ultralytics formulation, kept to test ``forward`` against."""
        b, _, a = x.shape
        out: torch.Tensor = self.conv(x.view(b, 4, self.reg_max, a).transpose(2, 1).softmax(1)).view(b, 4, a)
        return out


def make_anchors(
    shapes: list[tuple[int, int]],
    strides: tuple[int, ...],
    offset: float = 0.5,
    device: torch.device | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres (N, 2) in grid units of each level and the stride of each (N, 1)."""
    pts, strs = [], []
    for (h, w), s in zip(shapes, strides, strict=True):
        sx = torch.arange(w, dtype=torch.float32, device=device) + offset
        sy = torch.arange(h, dtype=torch.float32, device=device) + offset
        yy, xx = torch.meshgrid(sy, sx, indexing="ij")
        pts.append(torch.stack((xx, yy), -1).view(-1, 2))
        strs.append(torch.full((h * w, 1), float(s), dtype=torch.float32, device=device))
    return torch.cat(pts), torch.cat(strs)


def dist2rbox(dist: torch.Tensor, angle: torch.Tensor, anchors: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Side distances (l, t, r, b) in the box frame + angle -> (cx, cy, w, h) relative to the anchors."""
    lt, rb = dist.split(2, dim=dim)
    cos, sin = torch.cos(angle), torch.sin(angle)
    xf, yf = ((rb - lt) / 2).split(1, dim=dim)
    x, y = xf * cos - yf * sin, xf * sin + yf * cos
    xy = torch.cat([x, y], dim=dim) + anchors
    return torch.cat([xy, lt + rb], dim=dim)


class OBBHead(nn.Module):
    """Decoupled OBB head: per level a box (4 * reg_max), a class (nc) and an angle (1) branch."""

    strides: tuple[int, ...] = (8, 16, 32)

    def __init__(
        self,
        nc: int,
        ch: tuple[int, ...],
        reg_max: int = 16,
        head_ch: int | None = None,
        dfl_offset: float = 0.5,
    ) -> None:
        super().__init__()
        self.nc, self.reg_max, self.nl, self.dfl_offset = nc, reg_max, len(ch), dfl_offset
        self.no = nc + reg_max * 4
        c2 = head_ch or max(16, ch[0] // 4, reg_max * 4)
        c3 = head_ch or max(ch[0], min(nc, 100))
        c4 = max(ch[0] // 4, 1) if head_ch is None else max(head_ch // 4, 1)
        self.cv2 = nn.ModuleList(
            nn.Sequential(CBS(x, c2, 3), CBS(c2, c2, 3), nn.Conv2d(c2, 4 * reg_max, 1)) for x in ch
        )
        self.cv3 = nn.ModuleList(
            nn.Sequential(CBS(x, c3, 3), CBS(c3, c3, 3), nn.Conv2d(c3, nc, 1)) for x in ch
        )
        self.cv4 = nn.ModuleList(
            nn.Sequential(CBS(x, c4, 3), CBS(c4, c4, 3), nn.Conv2d(c4, 1, 1)) for x in ch
        )
        self.dfl = DFL(reg_max)
        self.export_layout = True  # eval output: (B, 4 + nc + 1, N)

    def bias_init(self) -> None:
        for a, b, s in zip(self.cv2, self.cv3, self.strides, strict=True):
            box_out = cast(nn.Conv2d, cast(nn.Sequential, a)[-1])
            cls_out = cast(nn.Conv2d, cast(nn.Sequential, b)[-1])
            box_out.bias.data[:] = 1.0  # type: ignore[union-attr]
            cls_out.bias.data[: self.nc] = math.log(5 / self.nc / (640 / s) ** 2)  # type: ignore[union-attr]

    def raw(self, feats: list[torch.Tensor]) -> dict[str, Any]:
        """Training outputs: DFL logits (B, N, 4*reg_max), class logits (B, N, nc), angle (B, N, 1)."""
        b = feats[0].shape[0]
        box = torch.cat([self.cv2[i](f).view(b, 4 * self.reg_max, -1) for i, f in enumerate(feats)], 2)
        cls = torch.cat([self.cv3[i](f).view(b, self.nc, -1) for i, f in enumerate(feats)], 2)
        ang = torch.cat([self.cv4[i](f).view(b, 1, -1) for i, f in enumerate(feats)], 2)
        ang = (ang.sigmoid() - 0.25) * math.pi  # [-pi/4, 3pi/4)
        shapes = [(int(f.shape[2]), int(f.shape[3])) for f in feats]
        return {
            "box": box.permute(0, 2, 1),
            "cls": cls.permute(0, 2, 1),
            "angle": ang.permute(0, 2, 1),
            "shapes": shapes,
        }

    def decode(
        self, box_logits: torch.Tensor, angle: torch.Tensor, anchors: torch.Tensor, strides: torch.Tensor
    ) -> torch.Tensor:
        """(B, 4*reg_max, N), (B, 1, N) -> (B, 4, N) cx, cy, w, h in input pixels."""
        dist = self.dfl(box_logits) - self.dfl_offset
        return dist2rbox(dist, angle, anchors.t().unsqueeze(0), dim=1) * strides.t().unsqueeze(0)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor | dict[str, Any]:
        if self.training:
            return self.raw(feats)
        b = feats[0].shape[0]
        box = torch.cat([self.cv2[i](f).view(b, 4 * self.reg_max, -1) for i, f in enumerate(feats)], 2)
        cls = torch.cat([self.cv3[i](f).view(b, self.nc, -1) for i, f in enumerate(feats)], 2)
        ang = torch.cat([self.cv4[i](f).view(b, 1, -1) for i, f in enumerate(feats)], 2)
        ang = (ang.sigmoid() - 0.25) * math.pi
        shapes = [(int(f.shape[2]), int(f.shape[3])) for f in feats]
        anchors, strides = make_anchors(shapes, self.strides, device=feats[0].device)
        dbox = self.decode(box, ang, anchors, strides)
        return torch.cat([dbox, cls.sigmoid(), ang], 1)


class ContrastStretch(nn.Module):
    """Per-image contrast stretch at the input: ``x' = mu + (x - mu) * g``.

    ``mu`` is the per-channel mean and ``sigma`` the standard deviation (over all channels, about ``mu``) of
    the central region of the input (the middle 3/4 of rows and columns, which no letterbox padding of an
    image between 4:3 and 2.2:1 reaches); ``g = clamp(ref / sigma, 1, max_gain)``. An image with at least
    ``ref`` contrast passes unchanged (g = 1), so a model trained without the stretch computes exactly what it
    did on those; a low-contrast one (fog: the scene behind the line fades to one grey; over-exposure) is
    stretched to ``ref`` around its own mean, colours kept (one gain for all channels). In the graph: a few
    reductions and elementwise ops, no parameters.

    Training feeds crops, whose statistics are not those of the whole input, so the training loop computes
    ``stats`` on the whole (augmented) image, applies ``stretch_with`` to the crop and calls
    ``OBBModel.forward_stretched``; ``forward`` (eval, export) does both on its own input."""

    def __init__(self, ref: float, max_gain: float) -> None:
        super().__init__()
        self.ref, self.max_gain = float(ref), float(max_gain)

    @staticmethod
    def region(h: int, w: int) -> tuple[slice, slice]:
        """The rows and columns of an h x w input the statistics are taken over."""
        return slice(h // 8, h - h // 8), slice(w // 8, w - w // 8)

    def stats(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C, H, W) -> per-channel mean (B, C, 1, 1) and gain (B, 1, 1, 1)."""
        rows, cols = self.region(int(x.shape[2]), int(x.shape[3]))
        return self.region_stats(x[:, :, rows, cols])

    def region_stats(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``stats`` of an input already cut to ``region``."""
        mu = c.mean((2, 3), keepdim=True)
        sigma = (c - mu).pow(2).mean((1, 2, 3), keepdim=True).sqrt()
        gain = (self.ref / sigma.clamp(min=1e-6)).clamp(1.0, self.max_gain)
        return mu, gain

    @staticmethod
    def stretch_with(x: torch.Tensor, mu: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        return mu + (x - mu) * gain

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu, gain = self.stats(x)
        return self.stretch_with(x, mu, gain)


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild a model (stored in checkpoints)."""

    block: str = "rep"  # "rep" (RB-YOLOv8-OBB) or "c2f" (YOLOv8-OBB)
    width: float = 0.25
    depth: float = 0.33
    max_channels: int = 1024
    nc: int = 1
    reg_max: int = 16
    head_ch: int | None = None  # None: the ultralytics rule
    # channels of the first (stride-2) conv; None: the width rule (8 at width 0.125). It is the one layer
    # that can be widened at almost no cost in latency (its input has 3 channels), and it sees the sleeve
    # at the finest scale the graph has
    stem_ch: int | None = None
    dfl_offset: float = 0.5
    # input contrast stretch (``ContrastStretch``): None = off (the input goes straight to the backbone)
    stretch_ref: float | None = None
    stretch_max: float = 6.0

    def __post_init__(self) -> None:
        if self.stem_ch is not None and not (isinstance(self.stem_ch, int) and self.stem_ch >= 1):
            raise ValueError(f"stem_ch must be a positive int or None, got {self.stem_ch!r}")
        if self.stretch_ref is not None and not (self.stretch_ref > 0 and self.stretch_max >= 1):
            raise ValueError(
                f"stretch_ref must be > 0 and stretch_max >= 1, got {self.stretch_ref!r}, {self.stretch_max!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class OBBModel(nn.Module):
    """The YOLOv8-OBB graph (backbone, PAN-FPN neck, OBB head) with C2f or RepBlock units."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        if spec.block not in ("rep", "c2f"):
            raise ValueError(f"block must be 'rep' or 'c2f', got {spec.block!r}")

        def ch(c: int) -> int:
            return make_divisible(min(c, spec.max_channels) * spec.width, 8)

        def nrep(n: int) -> int:
            return max(round(n * spec.depth), 1)

        def blk(c1: int, c2: int, n: int, shortcut: bool) -> nn.Module:
            if spec.block == "c2f":
                return C2f(c1, c2, nrep(n), shortcut)
            return RepBlock(c1, c2, nrep(n))

        c64, c128, c256, c512, c1024 = ch(64), ch(128), ch(256), ch(512), ch(1024)
        if spec.stem_ch is not None:
            c64 = spec.stem_ch
        # backbone (layers 0-9)
        self.b0 = CBS(3, c64, 3, 2)  # P1/2
        self.b1 = CBS(c64, c128, 3, 2)  # P2/4
        self.b2 = blk(c128, c128, 3, True)
        self.b3 = CBS(c128, c256, 3, 2)  # P3/8
        self.b4 = blk(c256, c256, 6, True)
        self.b5 = CBS(c256, c512, 3, 2)  # P4/16
        self.b6 = blk(c512, c512, 6, True)
        self.b7 = CBS(c512, c1024, 3, 2)  # P5/32
        self.b8 = blk(c1024, c1024, 3, True)
        self.b9 = SPPF(c1024, c1024, 5)
        # neck (layers 10-21): FPN top-down, PAN bottom-up
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")
        self.n12 = blk(c1024 + c512, c512, 3, False)
        self.n15 = blk(c512 + c256, c256, 3, False)  # P3 out
        self.n16 = CBS(c256, c256, 3, 2)
        self.n18 = blk(c256 + c512, c512, 3, False)  # P4 out
        self.n19 = CBS(c512, c512, 3, 2)
        self.n21 = blk(c512 + c1024, c1024, 3, False)  # P5 out
        self.head = OBBHead(spec.nc, (c256, c512, c1024), spec.reg_max, spec.head_ch, spec.dfl_offset)
        self.head.bias_init()
        self.stretch = (
            ContrastStretch(spec.stretch_ref, spec.stretch_max) if spec.stretch_ref is not None else None
        )
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eps, m.momentum = 1e-3, 0.03

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.b2(self.b1(self.b0(x)))
        p3 = self.b4(self.b3(x))
        p4 = self.b6(self.b5(p3))
        p5 = self.b9(self.b8(self.b7(p4)))
        h12 = self.n12(torch.cat([self.up(p5), p4], 1))
        o15 = self.n15(torch.cat([self.up(h12), p3], 1))
        o18 = self.n18(torch.cat([self.n16(o15), h12], 1))
        o21 = self.n21(torch.cat([self.n19(o18), p5], 1))
        return [o15, o18, o21]

    def forward(self, x: torch.Tensor) -> Any:
        if self.stretch is not None:
            x = self.stretch(x)
        return self.head(self.features(x))

    def forward_stretched(self, x: torch.Tensor) -> Any:
        """``forward`` for an input already stretched with the statistics of its whole image (training
        crops; see ``ContrastStretch``). Without a stretch the same as ``forward``."""
        return self.head(self.features(x))

    @torch.no_grad()
    def fuse(self) -> OBBModel:
        """Re-parameterise every RepConv (eq. 2-5) and fold every CBS BN; in place, returns self."""
        for m in self.modules():
            if isinstance(m, (RepConv, CBS)):
                m.fuse()
        return self

    @property
    def is_fused(self) -> bool:
        return not any(isinstance(m, nn.BatchNorm2d) for m in self.modules())


def build_model(block: str = "rep", width: float = 0.25, depth: float = 0.33, **kw: Any) -> OBBModel:
    return OBBModel(ModelSpec(block=block, width=width, depth=depth, **kw))


def count_parameters(model: nn.Module) -> int:
    return sum(int(p.numel()) for p in model.parameters())
