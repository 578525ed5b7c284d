"""Training loss of the OBB head: ProbIoU box loss + DFL + BCE classification, task-aligned assignment.

- ``probiou``: Gaussian Bhattacharyya IoU of rotated boxes (Llerena et al.), as ultralytics' OBB loss and the
  paper's L_reg: a box (cx, cy, w, h, theta) is the Gaussian N(c, R diag(w^2/12, h^2/12) R^T).
- Assignment (simplified task-aligned assigner): for each ground-truth box, the candidates are the anchors
  whose centre can represent it (inside the box grown by ``dfl_offset`` strides); among them the top ``topk``
  by ``score^alpha * probiou^beta`` are positives (an anchor claimed twice goes to the box it overlaps most);
  each positive's class target is its alignment normalised to the box's best overlap.
- DFL: side distances (l, t, r, b) of the target box measured *in the rotated box frame* (ultralytics uses the
  axis-aligned ones), with the target expressed in whichever of its equivalent (w, h, theta + k pi/2) forms is
  closest to the predicted angle, so the distances agree with the frame the head decodes in.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

__all__ = ["OBBLoss", "probiou"]


def _cov(boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    a = boxes[..., 2].pow(2) / 12
    b = boxes[..., 3].pow(2) / 12
    c, s = torch.cos(boxes[..., 4]), torch.sin(boxes[..., 4])
    return a * c * c + b * s * s, a * s * s + b * c * c, (a - b) * c * s


def probiou(b1: torch.Tensor, b2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """ProbIoU of broadcastable (..., 5) boxes (cx, cy, w, h, theta) -> (...)."""
    x1, y1 = b1[..., 0], b1[..., 1]
    x2, y2 = b2[..., 0], b2[..., 1]
    a1, bb1, c1 = _cov(b1)
    a2, bb2, c2 = _cov(b2)
    A, B, C = a1 + a2, bb1 + bb2, c1 + c2
    den = A * B - C.pow(2) + eps
    t1 = (A * (y1 - y2).pow(2) + B * (x1 - x2).pow(2)) / den * 0.25
    t2 = (C * (x2 - x1) * (y1 - y2)) / den * 0.5
    t3 = (
        den / (4 * ((a1 * bb1 - c1.pow(2)).clamp(0) * (a2 * bb2 - c2.pow(2)).clamp(0)).sqrt() + eps) + eps
    ).log() * 0.5
    bd = (t1 + t2 + t3).clamp(eps, 100.0)
    hd = (1.0 - (-bd).exp() + eps).sqrt()
    return 1 - hd


class OBBLoss:
    """Loss for ``OBBModel`` raw outputs; ``targets`` is a list (per image) of (M, 5) pixel boxes."""

    def __init__(
        self,
        model: Any,
        topk: int = 10,
        alpha: float = 0.5,
        beta: float = 6.0,
        box_gain: float = 7.5,
        cls_gain: float = 0.5,
        dfl_gain: float = 1.5,
    ) -> None:
        head = model.head
        self.reg_max = int(head.reg_max)
        self.dfl_offset = float(head.dfl_offset)
        self.strides = tuple(head.strides)
        self.topk, self.alpha, self.beta = topk, alpha, beta
        self.box_gain, self.cls_gain, self.dfl_gain = box_gain, cls_gain, dfl_gain
        self.proj = torch.arange(self.reg_max, dtype=torch.float32)

    def decode(
        self, box_logits: torch.Tensor, angle: torch.Tensor, anchors: torch.Tensor, strides: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 4*R), (B, N, 1) -> boxes (B, N, 5) in pixels and distances (B, N, 4) in strides."""
        b, n, _ = box_logits.shape
        dist = box_logits.view(b, n, 4, self.reg_max).softmax(3).matmul(self.proj) - self.dfl_offset
        lt, rb = dist[..., :2], dist[..., 2:]
        cos, sin = torch.cos(angle), torch.sin(angle)
        xf, yf = ((rb - lt) / 2).split(1, dim=-1)
        xy = torch.cat([xf * cos - yf * sin, xf * sin + yf * cos], -1) + anchors
        boxes = torch.cat([xy * strides, (lt + rb) * strides, angle], -1)
        return boxes, dist

    @torch.no_grad()
    def assign(
        self,
        pred: torch.Tensor,
        scores: torch.Tensor,
        gt: torch.Tensor,
        anchors_px: torch.Tensor,
        strides: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One image: pred (N, 5), scores (N,), gt (M, 5) -> fg mask, gt index, target score (N,)."""
        n = pred.shape[0]
        m = gt.shape[0]
        fg = torch.zeros(n, dtype=torch.bool)
        idx = torch.zeros(n, dtype=torch.long)
        tscore = torch.zeros(n)
        if m == 0:
            return fg, idx, tscore
        # candidates: anchors able to represent the box (in the box frame, within w/2 + off, h/2 + off)
        d = anchors_px[None, :, :] - gt[:, None, :2]  # (M, N, 2)
        c, s = torch.cos(gt[:, 4])[:, None], torch.sin(gt[:, 4])[:, None]
        u = d[..., 0] * c + d[..., 1] * s
        v = -d[..., 0] * s + d[..., 1] * c
        st = strides[None, :, 0]
        off = self.dfl_offset * st
        lim = (self.reg_max - 1 - self.dfl_offset) * st
        half_w, half_h = gt[:, 2:3] / 2, gt[:, 3:4] / 2
        cand = (
            (u.abs() <= half_w + off)
            & (v.abs() <= half_h + off)
            & (half_w + u.abs() <= lim)
            & (half_h + v.abs() <= lim)
        )
        iou = probiou(pred[None, :, :], gt[:, None, :]).clamp(0)  # (M, N)
        iou = torch.where(cand, iou, torch.zeros_like(iou))
        align = scores[None, :].clamp(0).pow(self.alpha) * iou.pow(self.beta)
        align = torch.where(cand, align, torch.full_like(align, -1.0))
        k = min(self.topk, n)
        top_v, top_i = align.topk(k, dim=1)
        pos = torch.zeros(m, n, dtype=torch.bool)
        pos.scatter_(1, top_i, top_v >= 0)
        pos &= cand
        # an anchor claimed by several boxes keeps the one it overlaps most
        multi = pos.sum(0) > 1
        if multi.any():
            best = iou.argmax(0)
            pos[:, multi] = False
            pos[best[multi], multi.nonzero().squeeze(1)] = True
        fg = pos.any(0)
        idx = pos.float().argmax(0)
        align = align.clamp(0) * pos
        max_align = align.amax(1, keepdim=True)
        max_iou = (iou * pos).amax(1, keepdim=True)
        norm = (align * max_iou / (max_align + 1e-9)).amax(0)
        tscore = torch.where(fg, norm, torch.zeros_like(norm))
        return fg, idx, tscore

    def __call__(
        self, out: dict[str, Any], targets: list[torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        from rbyolo import make_anchors

        box_logits, cls_logits, angle = out["box"], out["cls"], out["angle"]
        bsz, n, _ = box_logits.shape
        anchors, strides = make_anchors(out["shapes"], self.strides)
        pred, dist = self.decode(box_logits, angle, anchors[None], strides[None])
        scores = cls_logits.detach().sigmoid()[..., 0]
        anchors_px = anchors * strides
        cls_t = torch.zeros(bsz, n)
        box_l = torch.zeros(())
        dfl_l = torch.zeros(())
        for b in range(bsz):
            gt = targets[b]
            if gt.shape[0] == 0:
                continue
            fg, gi, ts = self.assign(pred[b].detach(), scores[b], gt, anchors_px, strides)
            cls_t[b] = ts
            if not fg.any():
                continue
            w = ts[fg]
            g = gt[gi[fg]].clone()
            p = pred[b][fg]
            # target in the equivalent form nearest the predicted angle
            k = torch.round((g[:, 4] - p[:, 4].detach()) / (math.pi / 2))
            g[:, 4] = g[:, 4] - k * (math.pi / 2)
            odd = (k.abs() % 2) == 1
            gw, gh = g[:, 2].clone(), g[:, 3].clone()
            g[:, 2] = torch.where(odd, gh, gw)
            g[:, 3] = torch.where(odd, gw, gh)
            box_l = box_l + ((1.0 - probiou(p, g)) * w).sum()
            # DFL targets: side distances in the target's frame, in strides
            st = strides[fg, 0]
            d = anchors_px[fg] - g[:, :2]
            c, s = torch.cos(g[:, 4]), torch.sin(g[:, 4])
            u = (d[:, 0] * c + d[:, 1] * s) / st  # anchor relative to centre, box frame
            v = (-d[:, 0] * s + d[:, 1] * c) / st
            hw, hh = g[:, 2] / 2 / st, g[:, 3] / 2 / st
            tgt = torch.stack([hw + u, hh + v, hw - u, hh - v], -1) + self.dfl_offset
            tgt = tgt.clamp(0, self.reg_max - 1 - 0.01)
            logits = box_logits[b][fg].view(-1, 4, self.reg_max)
            tl = tgt.floor().long()
            wl = (tl + 1).float() - tgt
            ce_l = F.cross_entropy(logits.reshape(-1, self.reg_max), tl.reshape(-1), reduction="none").view(
                -1, 4
            )
            ce_r = F.cross_entropy(
                logits.reshape(-1, self.reg_max), (tl + 1).reshape(-1), reduction="none"
            ).view(-1, 4)
            dfl = (ce_l * wl + ce_r * (1 - wl)).mean(-1)
            dfl_l = dfl_l + (dfl * w).sum()
        tsum = max(float(cls_t.sum()), 1.0)
        cls_l = F.binary_cross_entropy_with_logits(cls_logits[..., 0], cls_t, reduction="sum") / tsum
        box_l = box_l / tsum
        dfl_l = dfl_l / tsum
        loss = (self.box_gain * box_l + self.cls_gain * cls_l + self.dfl_gain * dfl_l) * bsz
        del dist
        return loss, {"box": float(box_l.detach()), "cls": float(cls_l.detach()), "dfl": float(dfl_l.detach())}
