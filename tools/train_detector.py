"""Train RB-YOLOv8-OBB (or the C2f baseline) on CPU from an ultralytics-OBB-format data set.

Images are letterboxed once, at load, to the deployment input (848x480 -> 640x384, the runtime's rule), so
objects have exactly the size the deployed model sees; training then uses random ``--crop`` squares of those
(biased toward containing a sleeve, the rest anywhere, which gives negatives), flips and colour jitter. The
schedule is time-based: the learning rate follows a cosine over ``--minutes`` of wall time (or ``--iters``
iterations when given), with warm-up; weights are averaged (EMA) and the EMA model is what is saved,
validated and exported. ``last.pt`` is written every ``--save-every-min`` minutes and ``best.pt`` whenever the
quick validation mAP@0.5 improves; progress lines go to stdout.

    python tools/train_detector.py --data /work/det/train --val /work/det/val --out runs/rep \\
        --block rep --width 0.125 --depth 0.33 --head-ch 32 --minutes 60
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from copy import deepcopy
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from loss import OBBLoss
from rbyolo import ContrastStretch, ModelSpec, OBBModel, count_parameters

from companion.dataset import read_labels
from companion.domain import OrientedBox
from companion.evaluation.detector_eval import evaluate
from companion.infer.decode import decode_obb, letterbox, rotated_nms, to_oriented_boxes

__all__ = ["load_split", "main", "train"]

PAD = 114


def load_split(
    root: str | Path, in_w: int = 640, in_h: int = 384, limit: int | None = None
) -> tuple[list[np.ndarray], list[np.ndarray], list[str], list[list[OrientedBox]]]:
    """Letterboxed images (in_h, in_w, 3) BGR, their boxes (M, 5) in input pixels, names, original boxes."""
    root = Path(root)
    paths = sorted((root / "images").glob("*.png"))
    if limit:
        paths = paths[:limit]
    imgs, boxes, names, orig = [], [], [], []
    for p in paths:
        im = cast("np.ndarray[Any, np.dtype[np.uint8]] | None", cv2.imread(str(p), cv2.IMREAD_COLOR))
        if im is None:
            raise SystemExit(f"{p}: cannot read image")
        h, w = im.shape[:2]
        lab = read_labels(root / "labels" / f"{p.stem}.txt", w, h)
        lbim, lb = letterbox(im, in_w, in_h)
        bx = np.array(
            [
                [
                    *lb.to_input(b.cx_px, b.cy_px),  # continuous coordinates: the flips below are exact there
                    b.length_px * lb.scale,
                    b.width_px * lb.scale,
                    b.angle_rad,
                ]
                for _, b in lab
            ],
            dtype=np.float32,
        ).reshape(-1, 5)
        imgs.append(lbim)
        boxes.append(bx)
        names.append(p.stem)
        orig.append([b for _, b in lab])
    return imgs, boxes, names, orig


def _corners(b: np.ndarray) -> np.ndarray:
    c, s = math.cos(float(b[4])), math.sin(float(b[4]))
    ux = np.array([c, s]) * b[2] / 2
    uy = np.array([-s, c]) * b[3] / 2
    ctr = b[:2].astype(np.float64)
    return np.stack([ctr - ux - uy, ctr + ux - uy, ctr + ux + uy, ctr - ux + uy]).astype(np.float32)


def _clip_boxes(bx: np.ndarray, x0: float, y0: float, size: int, min_frac: float = 0.25) -> np.ndarray:
    """Boxes shifted into a crop; boxes cut by the crop edge become the rectangle of their visible part, or
    go (no label) with under ``min_frac`` of their box area inside."""
    out = []
    rect = np.array([[0, 0], [size, 0], [size, size], [0, size]], np.float32)
    for b in bx:
        bb = b.copy()
        bb[0] -= x0
        bb[1] -= y0
        cs = _corners(bb)
        if cs.min() >= 0 and cs.max() <= size:
            out.append(bb)
            continue
        area, poly = cv2.intersectConvexConvex(cs, rect)
        full = float(bb[2] * bb[3])
        if poly is None or area <= 0 or full <= 0 or area / full < min_frac:
            continue
        (cx, cy), (w, h), a = cv2.minAreaRect(poly.reshape(-1, 2))
        ob = OrientedBox.from_sides(cx, cy, w, h, math.radians(a))
        if ob.length_px < 6:
            continue
        out.append(
            np.array([ob.cx_px, ob.cy_px, ob.length_px, max(ob.width_px, 1.0), ob.angle_rad], np.float32)
        )
    return np.array(out, np.float32).reshape(-1, 5)


def sample_batch(
    rng: np.random.Generator,
    imgs: list[np.ndarray],
    boxes: list[np.ndarray],
    batch: int,
    crop: int,
    pos_frac: float = 0.8,
    cut_frac: float = 0.0,
    stretch: ContrastStretch | None = None,
    frame_p: np.ndarray | None = None,
    inside: bool = False,
    cut_min_frac: float = 0.25,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``pos_frac`` of the crops are placed on a sleeve: normally holding it whole; ``cut_frac`` of those
    anywhere overlapping its bounding box instead, so the crop edge cuts it the way the left and right input
    edges cut a sleeve at the image border (the label becomes its visible part, or none under
    ``cut_min_frac`` of its box).

    ``inside``: crops stay inside the (letterboxed) input, so a sleeve cut by the left or right image edge
    lies at the crop edge, as it lies at the input edge at inference; otherwise a crop may reach up to a
    tenth of its size past an edge into grey padding, and a sleeve at the left or right image edge is
    always seen beside a grey strip (4 to 38 px wide for a 384 px crop) that the deployed model never sees.

    With ``stretch`` (the model's input contrast stretch) each crop is stretched with the statistics of its
    whole colour-jittered image, which is what the deployed model computes on its input; the colour jitter
    then works around the whole image's mean (without ``stretch``: around the crop's).

    ``frame_p``: each image's probability of being drawn (``frame_probabilities``); without it, uniform."""
    xs, ts, src = [], [], []
    for _ in range(batch):
        i = int(rng.integers(len(imgs))) if frame_p is None else int(rng.choice(len(imgs), p=frame_p))
        src.append(i)
        im, bx = imgs[i], boxes[i]
        H, W = im.shape[:2]
        if len(bx) and rng.random() < pos_frac:
            b = bx[int(rng.integers(len(bx)))]
            cs = _corners(b)
            lo, hi = cs.min(0), cs.max(0)
            ext = hi - lo
            x0s: list[float] = []
            y0s: list[float] = []
            cut = rng.random() < cut_frac
            for k, lim in ((0, W), (1, H)):
                if cut:
                    a_, b_ = max(lo[k] - crop + 8, -crop * 0.1), min(hi[k] - 8, lim - crop * 0.9)
                    v = float(rng.uniform(a_, b_)) if b_ > a_ else float((a_ + b_) / 2)
                    (x0s if k == 0 else y0s).append(v)
                    continue
                if ext[k] < crop - 8:
                    a_, b_ = hi[k] - crop + 4, lo[k] - 4
                else:
                    a_, b_ = (lo[k] + hi[k]) / 2 - crop * 0.75, (lo[k] + hi[k]) / 2 - crop * 0.25
                a_, b_ = max(a_, -crop * 0.1), min(b_, lim - crop * 0.9)
                v = float(rng.uniform(a_, b_)) if b_ > a_ else float((a_ + b_) / 2)
                (x0s if k == 0 else y0s).append(v)
            x0, y0 = round(x0s[0]), round(y0s[0])
        else:
            x0 = int(rng.integers(-crop // 10, max(W - crop + crop // 10, 1)))
            y0 = int(rng.integers(-crop // 10, max(H - crop + crop // 10, 1)))
        if inside:
            x0, y0 = min(max(x0, 0), max(W - crop, 0)), min(max(y0, 0), max(H - crop, 0))
        canvas = np.full((crop, crop, 3), PAD, np.uint8)
        sx0, sy0 = max(x0, 0), max(y0, 0)
        sx1, sy1 = min(x0 + crop, W), min(y0 + crop, H)
        if sx1 > sx0 and sy1 > sy0:
            canvas[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = im[sy0:sy1, sx0:sx1]
        t = _clip_boxes(bx, x0, y0, crop, cut_min_frac) if len(bx) else np.zeros((0, 5), np.float32)
        if rng.random() < 0.5:  # horizontal flip
            canvas = canvas[:, ::-1]
            t[:, 0] = crop - t[:, 0]
            t[:, 4] = -t[:, 4]
        if rng.random() < 0.5:  # vertical flip
            canvas = canvas[::-1]
            t[:, 1] = crop - t[:, 1]
            t[:, 4] = -t[:, 4]
        xs.append(np.ascontiguousarray(canvas[:, :, ::-1]))  # BGR -> RGB
        ts.append(torch.from_numpy(t.copy()))
    x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).float().div_(255.0)
    # colour jitter: per-image gain and per-channel tint, contrast around the mean
    g = torch.from_numpy(rng.uniform(0.7, 1.3, (batch, 1, 1, 1)).astype(np.float32))
    tint = torch.from_numpy(rng.uniform(0.92, 1.08, (batch, 3, 1, 1)).astype(np.float32))
    con = torch.from_numpy(rng.uniform(0.75, 1.25, (batch, 1, 1, 1)).astype(np.float32))
    if stretch is None:
        return jitter(x, x.mean((1, 2, 3), keepdim=True), con, g, tint), ts
    out = [stretched_crop(x[k : k + 1], imgs[i], con[k], g[k], tint[k], stretch) for k, i in enumerate(src)]
    return torch.cat(out), ts


def read_frame_weights(path: str | Path) -> dict[str, float]:
    """``tools/frame_weights.py``'s JSON: image stem -> sampling weight (positive, finite)."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f"--frame-weights {path}: cannot read a JSON object ({err})") from None
    if not isinstance(raw, dict):
        raise SystemExit(f"--frame-weights {path}: expected a JSON object of image name -> weight")
    out: dict[str, float] = {}
    for k, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < math.inf):
            raise SystemExit(f"--frame-weights {path}: {k!r}: expected a positive finite weight, got {v!r}")
        out[str(k)] = float(v)
    return out


def frame_probabilities(names: list[str], weights: dict[str, float], path: str = "--frame-weights") -> np.ndarray:
    """Draw probabilities of the training images (weight 1 where not listed); a weights file naming none of
    them is for another set: an error."""
    if weights and not any(n in weights for n in names):
        raise SystemExit(f"{path}: none of its {len(weights)} image names is in the training set")
    w = np.array([weights.get(n, 1.0) for n in names], np.float64)
    return w / w.sum()


def jitter(
    x: torch.Tensor, mean: float | torch.Tensor, con: torch.Tensor, gain: torch.Tensor, tint: torch.Tensor
) -> torch.Tensor:
    """The colour jitter: contrast ``con`` around ``mean``, then ``gain`` and the per-channel ``tint``,
    clipped to [0, 1] as a camera would."""
    return (((x - mean) * con + mean) * gain * tint).clamp(0, 1)


def stretched_crop(
    crop: torch.Tensor,
    image_bgr: np.ndarray,
    con: torch.Tensor,
    gain: torch.Tensor,
    tint: torch.Tensor,
    stretch: ContrastStretch,
) -> torch.Tensor:
    """One (1, 3, h, w) RGB crop of the letterboxed ``image_bgr``, colour-jittered around the whole image's
    mean and contrast-stretched with the statistics of the whole jittered image: the deployed model, given
    the whole jittered image, stretches every pixel of it exactly so (``ContrastStretch.forward``)."""
    mean = float(image_bgr.mean()) / 255.0
    rows, cols = stretch.region(image_bgr.shape[0], image_bgr.shape[1])
    region = np.ascontiguousarray(image_bgr[rows, cols, ::-1])
    r = torch.from_numpy(region).permute(2, 0, 1)[None].float() / 255.0
    mu, g = stretch.region_stats(jitter(r, mean, con, gain, tint))  # flips do not change them: symmetric
    return stretch.stretch_with(jitter(crop, mean, con, gain, tint), mu, g)


class EMA:
    def __init__(self, model: OBBModel, decay: float = 0.9999, tau: float = 2000.0) -> None:
        self.ema = deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, 0

    @torch.no_grad()
    def update(self, model: OBBModel) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


@torch.no_grad()
def predict(
    model: OBBModel, imgs: list[np.ndarray], conf: float = 0.01, iou: float = 0.5, max_det: int = 50
) -> list[np.ndarray]:
    """Letterboxed BGR images -> per image (K, 6) detections in input pixels (after NMS)."""
    model.eval()
    out = []
    for i in range(0, len(imgs), 8):
        x = torch.from_numpy(np.stack([im[:, :, ::-1] for im in imgs[i : i + 8]]).copy())
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        y = model(x).numpy()
        for r in y:
            d = decode_obb(r[None], model.spec.nc, 0, conf, max_candidates=200)
            out.append(rotated_nms(d, iou, max_det))
    return out


def quick_val(model: OBBModel, val: tuple[Any, ...], score_threshold: float = 0.35) -> dict[str, float]:
    imgs, _, _, orig = val
    from companion.infer.decode import letterbox_params

    lb = letterbox_params(848, 480, imgs[0].shape[1], imgs[0].shape[0])
    dets = [to_oriented_boxes(d, lb) for d in predict(model, imgs)]
    ev = evaluate(dets, orig, score_threshold)
    return {"map50": ev.map50, "precision": ev.precision, "recall": ev.recall}


MAX_BAD_STEPS_IN_A_ROW = 20


def training_step(loss: torch.Tensor, model: OBBModel, opt: torch.optim.Optimizer, ema: EMA) -> bool:
    """One optimiser step and EMA update, or none when the loss or the gradient is not finite (False).

    A single non-finite batch used to reach the weights through the step and then the EMA, which is what is
    saved: a run diverged to NaN at 104 of 112 minutes and its last checkpoint was lost (session 13)."""
    opt.zero_grad(set_to_none=True)
    if not torch.isfinite(loss):
        return False
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    if not torch.isfinite(grad_norm):
        opt.zero_grad(set_to_none=True)
        return False
    opt.step()
    ema.update(model)
    return True


def save(path: Path, model: OBBModel, ema: EMA, info: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "spec": model.spec.to_dict(),
            "model": model.state_dict(),
            "ema": ema.ema.state_dict(),
            "info": info,
        },
        str(tmp),
    )
    tmp.replace(path)


def train(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    # before the (minutes long) data loading, before anything is written: a bad option fails at once, in one line
    if args.stem_ch is not None and args.stem_ch < 1:
        raise SystemExit(f"--stem-ch: expected a positive number of channels, got {args.stem_ch}")
    try:
        spec = ModelSpec(
            block=args.block,
            width=args.width,
            depth=args.depth,
            head_ch=args.head_ch,
            stem_ch=args.stem_ch,
            stretch_ref=args.stretch_ref,
            stretch_max=args.stretch_max,
        )
    except ValueError as err:
        raise SystemExit(f"--stretch-ref / --stretch-max: {err}") from None
    if not 0.0 < args.cut_min_frac <= 1.0:
        raise SystemExit(f"--cut-min-frac: expected a share in (0, 1], got {args.cut_min_frac}")
    fw = read_frame_weights(args.frame_weights) if args.frame_weights else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    imgs, boxes, names = [], [], []
    for root in args.data.split(","):  # several sets: comma-separated
        im_, bx_, nm_, _ = load_split(root, limit=args.limit)
        imgs += im_
        boxes += bx_
        names += nm_
    frame_p = frame_probabilities(names, fw, args.frame_weights) if fw is not None else None
    val = load_split(args.val, limit=args.val_limit) if args.val else None
    print(
        f"loaded {len(imgs)} train images ({sum(len(b) for b in boxes)} boxes)"
        f"{f', {len(val[0])} val images' if val else ''} in {time.time() - t0:.0f} s",
        flush=True,
    )
    model = OBBModel(spec).train()
    if args.init:  # continue from a checkpoint's EMA weights (same spec required, the input stretch aside)
        ck = torch.load(str(args.init), map_location="cpu", weights_only=False)
        ck_spec = ModelSpec(**ck["spec"])
        if replace(ck_spec, stretch_ref=spec.stretch_ref, stretch_max=spec.stretch_max) != spec:
            raise SystemExit(f"{args.init}: checkpoint spec {ck['spec']} differs from {spec}")
        model.load_state_dict(ck["ema"] if ck.get("ema") is not None else ck["model"])
        print(f"initialised from {args.init} ({ck.get('info', {}).get('iterations', '?')} iterations)", flush=True)
    print(f"model {spec} params {count_parameters(model)}", flush=True)
    ema = EMA(model)
    crit = OBBLoss(model)
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        (decay if p.ndim == 4 and "bn" not in name else no_decay).append(p)
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": args.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=args.lr,
        betas=(0.9, 0.999),
    )
    budget_s = args.minutes * 60.0
    t_start = time.time()
    last_save = last_val = t_start
    best = -1.0
    it = 0
    skipped = bad_in_a_row = 0
    hist: dict[str, float] = {}
    info: dict[str, Any] = {"args": vars(args), "iterations": 0}
    while True:
        elapsed = time.time() - t_start
        frac = it / args.iters if args.iters else elapsed / budget_s
        if frac >= 1.0:
            break
        lr = args.lr * (args.lrf + (1 - args.lrf) * 0.5 * (1 + math.cos(math.pi * frac)))
        if it < args.warmup:
            lr *= (it + 1) / args.warmup
        for g in opt.param_groups:
            g["lr"] = lr
        x, tg = sample_batch(
            rng, imgs, boxes, args.batch, args.crop, cut_frac=args.cut_frac, stretch=model.stretch,
            frame_p=frame_p, inside=args.crop_inside, cut_min_frac=args.cut_min_frac,
        )
        model.train()
        loss, parts = crit(model.forward_stretched(x), tg)
        if not training_step(loss, model, opt, ema):
            skipped += 1
            bad_in_a_row += 1
            print(f"it {it}: non-finite loss or gradient, step skipped ({skipped} so far)", flush=True)
            if bad_in_a_row >= MAX_BAD_STEPS_IN_A_ROW:
                raise SystemExit(f"{bad_in_a_row} non-finite steps in a row: stopping; {out / 'last.pt'} holds "
                                 "the last weights saved before them")
            continue
        bad_in_a_row = 0
        it += 1
        for k, v in {"loss": float(loss.detach()) / args.batch, **parts}.items():
            hist[k] = 0.98 * hist.get(k, v) + 0.02 * v
        now = time.time()
        if it % args.log_every == 0:
            print(
                f"it {it} t {(now - t_start) / 60:.1f} min lr {lr:.5f} "
                + " ".join(f"{k} {v:.4f}" for k, v in hist.items()),
                flush=True,
            )
        info = {
            "args": vars(args),
            "iterations": it,
            "elapsed_s": now - t_start,
            "loss": dict(hist),
            "best_map50": best,
        }
        if val is not None and (now - last_val >= args.val_every_min * 60):
            m = quick_val(ema.ema, val)
            last_val = time.time()
            print(
                f"val it {it} t {(now - t_start) / 60:.1f} min map50 {m['map50']:.4f} "
                f"P {m['precision']:.3f} R {m['recall']:.3f}",
                flush=True,
            )
            if m["map50"] > best:
                best = m["map50"]
                info["best_map50"] = best
                save(out / "best.pt", model, ema, {**info, "val": m})
        if now - last_save >= args.save_every_min * 60:
            save(out / "last.pt", model, ema, info)
            last_save = now
    save(out / "last.pt", model, ema, info)
    if val is not None:
        m = quick_val(ema.ema, val)
        print(
            f"val final it {it} map50 {m['map50']:.4f} P {m['precision']:.3f} R {m['recall']:.3f}", flush=True
        )
        if m["map50"] >= best:
            best = m["map50"]
            save(out / "best.pt", model, ema, {**info, "val": m, "best_map50": best})
    elif not (out / "best.pt").exists():
        save(out / "best.pt", model, ema, info)
    print(
        f"done {it} iterations in {(time.time() - t_start) / 60:.1f} min, best val map50 {best:.4f}",
        flush=True,
    )
    (out / "train_info.json").write_text(json.dumps({**info, "best_map50": best}, indent=1, default=str))
    return info


def build_argparser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="training set (images/, labels/); several: comma-separated")
    ap.add_argument("--val", default=None, help="validation set for the quick mAP (optional)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--block", default="rep", choices=("rep", "c2f"))
    ap.add_argument("--width", type=float, default=0.125)
    ap.add_argument("--depth", type=float, default=0.33)
    ap.add_argument("--head-ch", type=int, default=32)
    ap.add_argument("--stem-ch", type=int, default=None,
                    help="channels of the first conv (default: the width rule, 8 at width 0.125)")
    ap.add_argument("--stretch-ref", type=float, default=None,
                    help="input contrast stretch: images with less contrast (std) than this are stretched to it "
                    "(rbyolo.ContrastStretch; default off)")
    ap.add_argument("--stretch-max", type=float, default=6.0, help="largest gain of the input contrast stretch")
    ap.add_argument("--minutes", type=float, default=60.0, help="wall-time budget (cosine schedule over it)")
    ap.add_argument("--iters", type=int, default=0, help="iteration budget instead of --minutes")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--crop", type=int, default=320)
    ap.add_argument("--cut-frac", type=float, default=0.0,
                    help="share of sleeve crops placed to cut the sleeve at the crop edge (see sample_batch)")
    ap.add_argument("--cut-min-frac", type=float, default=0.25,
                    help="a sleeve cut by the crop edge keeps its label with at least this share of its box inside")
    ap.add_argument("--crop-inside", action="store_true",
                    help="crops never reach past the input's edges (see sample_batch); default: up to a tenth "
                    "of the crop past them")
    ap.add_argument("--lr", type=float, default=0.002)
    ap.add_argument("--lrf", type=float, default=0.02, help="final lr as a fraction of --lr")
    ap.add_argument("--weight-decay", type=float, default=0.0005)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", default=None, help="start from this checkpoint's (EMA) weights")
    ap.add_argument("--limit", type=int, default=None, help="use only the first N training images")
    ap.add_argument("--frame-weights", default=None,
                    help="JSON of image name -> sampling weight (tools/frame_weights.py); default: uniform")
    ap.add_argument("--val-limit", type=int, default=150)
    ap.add_argument("--val-every-min", type=float, default=6.0)
    ap.add_argument("--save-every-min", type=float, default=3.0)
    ap.add_argument("--log-every", type=int, default=25)
    return ap


def main(argv: list[str] | None = None) -> int:
    train(build_argparser().parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
