"""Paper table 4 on the synthetic D455: coarse vs fine boxes against the renderer's ground truth, and eq. 11.

Frames: random scenes (``companion.sim.render.random_scene``: ground style, sleeve size, extra conductors,
sun, fog) seen from 1-5 m (uniform in the camera Z of the sleeve centre), vehicle roll and pitch up to
+/-15 deg (the camera is tilted with them), any heading, the sleeve centre anywhere in the middle 60 % of the
image, and the renderer's D455 depth noise and dropouts. Frames whose sleeve is not fully visible
(visible fraction < 0.98, or the true box within 2 px of the border) are drawn again.

Coarse boxes: the shipped detector (``companion.infer.detector.Detector``) when
``companion/data/sleeve_obb.onnx`` exists, the detection of highest rotated IoU with the truth (>= 0.1) being
taken; otherwise the true box perturbed like a detector (``perturb_like_detector``; errors of the order of the
paper's BC_RGB), and the result says so.

Metrics per parameter p in x, y, w (length), h (width), angle (degrees; errors modulo 180):
- ``mae``: mean |e|; ``rmse``: sqrt(mean e^2);
- ``mre``: mean relative error, mean(|e_i| / |g_i|) for x, y, w, h; for the angle, which has no scale of its
  own (|g| can be 0), mean |e| / 90 deg, 90 deg being the largest error an undirected angle can have;
- ``mre_paper``: mean |e| / mean |g|, the ratio the paper's table 4 appears to use (its MAE / MRE is the same
  for coarse and fine boxes for every parameter); for the angle |g| is the box-convention angle in [-90, 90);
- ``rho``: Spearman's rank correlation of estimate and truth (ranks with ties averaged, numpy only); for the
  angle the estimate is first unwrapped to within 90 deg of the truth.
Distance: error of eq. 11 (``sleeve_distance`` on the fine box) against the true camera Z of the sleeve axis
centre, as a percentage of that Z: median, mean, 90th percentile, bias; per 1-m band too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companion.config import Config
from companion.domain import OrientedBox, RGBDFrame
from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.localize.distance import sleeve_distance
from companion.localize.refine import refine_box

__all__ = [
    "PARAMS",
    "LocalizationEvalResult",
    "evaluate_localization",
    "metrics",
    "model_path",
    "perturb_like_detector",
    "spearman_rho",
]

F64 = npt.NDArray[np.float64]
PARAMS = ("x", "y", "w", "h", "angle")


def _ranks(a: F64) -> F64:
    """Ranks 1..n with ties given their average rank."""
    order = np.argsort(a, kind="mergesort")
    sorted_a = a[order]
    ranks = np.empty(a.size, dtype=np.float64)
    # group equal values
    starts = np.flatnonzero(np.concatenate([[True], sorted_a[1:] != sorted_a[:-1]]))
    ends = np.concatenate([starts[1:], [a.size]])
    avg = (starts + ends + 1) / 2.0  # mean of ranks start+1 .. end
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def spearman_rho(x: npt.ArrayLike, y: npt.ArrayLike) -> float:
    """Spearman's rank correlation (Pearson correlation of the tie-averaged ranks); nan if undefined."""
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.size != b.size:
        raise ValueError(f"spearman_rho needs equal lengths, got {a.size} and {b.size}")
    if a.size < 2:
        return math.nan
    ra, rb = _ranks(a), _ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    den = math.sqrt(float((ra * ra).sum()) * float((rb * rb).sum()))
    return float((ra * rb).sum() / den) if den > 0 else math.nan


def _params(b: OrientedBox) -> F64:
    return np.array([b.cx_px, b.cy_px, b.length_px, b.width_px, math.degrees(b.angle_rad)])


def metrics(est: F64, gt: F64) -> dict[str, dict[str, float]]:
    """Table-4 metrics for (n, 5) arrays of x, y, w, h, angle_deg."""
    out: dict[str, dict[str, float]] = {}
    for j, name in enumerate(PARAMS):
        g = gt[:, j]
        e = est[:, j] - g
        if name == "angle":
            e = (e + 90.0) % 180.0 - 90.0
            unwrapped = g + e
            mre = float(np.mean(np.abs(e)) / 90.0)
            rho = spearman_rho(unwrapped, g)
        else:
            mre = float(np.mean(np.abs(e) / np.maximum(np.abs(g), 1e-9)))
            rho = spearman_rho(est[:, j], g)
        out[name] = {
            "mae": float(np.mean(np.abs(e))),
            "mre": mre,
            "rmse": float(np.sqrt(np.mean(e * e))),
            "rho": rho,
            "mre_paper": float(np.mean(np.abs(e)) / max(float(np.mean(np.abs(g))), 1e-9)),
        }
    return out


def perturb_like_detector(box: OrientedBox, rng: np.random.Generator) -> OrientedBox:
    """A true box with detector-like errors, of the order of the paper's BC_RGB (table 4): centre off by
    N(0, 6 % of the length) along the axis and N(0, 30 % of the width) across, length and width scaled by
    1 + N(0, 12 %), angle off by N(0, 8 deg)."""
    c, s = math.cos(box.angle_rad), math.sin(box.angle_rad)
    da = rng.normal(0.0, 0.06 * box.length_px)
    dc = rng.normal(0.0, 0.30 * box.width_px)
    cx = box.cx_px + da * c - dc * s
    cy = box.cy_px + da * s + dc * c
    length = box.length_px * max(0.5, 1.0 + rng.normal(0.0, 0.12))
    width = box.width_px * max(0.5, 1.0 + rng.normal(0.0, 0.12))
    ang = box.angle_rad + math.radians(rng.normal(0.0, 8.0))
    return OrientedBox.from_sides(cx, cy, length, width, ang, 0.9)


@dataclass(frozen=True)
class _Sample:
    gt: OrientedBox
    frame: RGBDFrame
    z_true_m: float


def _draw_sample(rng: np.random.Generator, max_tries: int = 20) -> _Sample | None:
    from companion.sim.render import Renderer, random_scene

    for _ in range(max_tries):
        scene = random_scene(rng)
        renderer = Renderer(scene, seed=int(rng.integers(0, 2**31 - 1)))
        K = renderer.K
        sl = scene.sleeves[0]
        roll = math.radians(rng.uniform(-15.0, 15.0))
        pitch = math.radians(rng.uniform(-15.0, 15.0))
        yaw = rng.uniform(-math.pi, math.pi)
        q = quat_from_euler(roll, pitch, yaw)
        R_ned_cam, _ = camera_pose_ned((0.0, 0.0, 0.0), q, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
        z = rng.uniform(1.0, 5.0)
        u = rng.uniform(0.2, 0.8) * K.width_px
        v = rng.uniform(0.2, 0.8) * K.height_px
        ray = np.array([(u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px, 1.0])
        o = np.asarray(sl.p_ned_m) - R_ned_cam @ (z * ray)
        res = renderer.render(R_ned_cam, o, t_ns=0, seq=int(rng.integers(0, 1000)))
        if not res.truth:
            continue
        t = res.truth[0]
        if t.box is None or t.visible_fraction < 0.98:
            continue
        cr = t.box.corners_px()
        if (
            cr[:, 0].min() < 2
            or cr[:, 1].min() < 2
            or cr[:, 0].max() > K.width_px - 3
            or cr[:, 1].max() > K.height_px - 3
        ):
            continue
        z_true = float((R_ned_cam.T @ (np.asarray(sl.p_ned_m) - o))[2])
        return _Sample(t.box, res.frame, z_true)
    return None


@dataclass(frozen=True)
class LocalizationEvalResult:
    n: int
    coarse_source: str  # "detector" or "perturbed-truth"
    coarse: dict[str, dict[str, float]]
    fine: dict[str, dict[str, float]]
    distance: dict[str, Any]
    refined_fraction: float
    n_missed: int  # frames where the detector found nothing matching
    refine_ms_median: float
    fallback_reasons: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "coarse_source": self.coarse_source,
            "coarse": self.coarse,
            "fine": self.fine,
            "distance": self.distance,
            "refined_fraction": self.refined_fraction,
            "n_missed": self.n_missed,
            "refine_ms_median": self.refine_ms_median,
            "fallback_reasons": self.fallback_reasons,
        }


def model_path() -> Path:
    """The shipped detector model (it may not exist yet)."""
    from companion.infer.detector import shipped_model_path

    return shipped_model_path()


def _detector_fn(cfg: Config) -> Callable[[RGBDFrame, OrientedBox], OrientedBox | None] | None:
    path = model_path()
    if not path.is_file():
        return None
    from companion.infer.detector import Detector
    from companion.infer.rotated_iou import rotated_iou_matrix

    det = Detector(path, cfg.detector)

    def run(frame: RGBDFrame, gt: OrientedBox) -> OrientedBox | None:
        boxes = list(det.detect(frame))
        if not boxes:
            return None
        g = np.array([[gt.cx_px, gt.cy_px, gt.length_px, gt.width_px, gt.angle_rad]])
        d = np.array([[b.cx_px, b.cy_px, b.length_px, b.width_px, b.angle_rad] for b in boxes])
        iou = rotated_iou_matrix(d, g)[:, 0]
        i = int(np.argmax(iou))
        return boxes[i] if iou[i] >= 0.1 else None

    return run


def _distance_stats(err_pct: F64, z: F64, err_m: F64) -> dict[str, Any]:
    if err_pct.size == 0:
        return {"n": 0}
    a = np.abs(err_pct)
    out: dict[str, Any] = {
        "n": int(err_pct.size),
        "median_abs_pct": float(np.median(a)),
        "mean_abs_pct": float(np.mean(a)),
        "p90_abs_pct": float(np.percentile(a, 90)),
        "bias_pct": float(np.mean(err_pct)),
        "rmse_m": float(np.sqrt(np.mean(err_m * err_m))),
        "median_abs_m": float(np.median(np.abs(err_m))),
    }
    bands = {}
    for lo in range(1, 5):
        sel = (z >= lo) & (z < lo + 1)
        if sel.any():
            bands[f"{lo}-{lo + 1}m"] = {
                "n": int(sel.sum()),
                "median_abs_pct": float(np.median(a[sel])),
                "median_abs_m": float(np.median(np.abs(err_m[sel]))),
            }
    out["bands"] = bands
    return out


def evaluate_localization(
    n: int = 500,
    seed: int = 0,
    cfg: Config | None = None,
    use_detector: bool | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LocalizationEvalResult:
    """Render ``n`` frames and compare coarse and fine boxes, and the distance, with the truth."""
    cfg = cfg or Config()
    rng = np.random.default_rng(seed)
    detect = _detector_fn(cfg) if use_detector in (None, True) else None
    if use_detector is True and detect is None:
        from companion.errors import ModelError

        raise ModelError(f"{model_path()}: no shipped detector model to evaluate with")
    source = "detector" if detect is not None else "perturbed-truth"
    gts, coarse, fine = [], [], []
    z_true, z_est = [], []
    n_refined = 0
    n_missed = 0
    times = []
    reasons: dict[str, int] = {}
    n_dist_none = 0
    done = 0
    while done < n:
        s = _draw_sample(rng)
        if s is None:
            continue
        if detect is not None:
            cb = detect(s.frame, s.gt)
            if cb is None:
                n_missed += 1
                done += 1
                continue
        else:
            cb = perturb_like_detector(s.gt, rng)
        t0 = time.perf_counter()
        ref = refine_box(s.frame.depth_m, cb, cfg.localization)
        dist = sleeve_distance(s.frame.depth_m, ref.box, s.frame.intrinsics, cfg.localization)
        times.append(time.perf_counter() - t0)
        gts.append(_params(s.gt))
        coarse.append(_params(cb))
        fine.append(_params(ref.box))
        if ref.refined:
            n_refined += 1
        else:
            key = ref.reason.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
        if dist is None:
            n_dist_none += 1
        else:
            z_true.append(s.z_true_m)
            z_est.append(dist.distance_m)
        done += 1
        if progress is not None:
            progress(done, n)
    G = np.array(gts).reshape(-1, 5)
    zt = np.array(z_true)
    ze = np.array(z_est)
    dstats = _distance_stats(100.0 * (ze - zt) / np.maximum(zt, 1e-9), zt, ze - zt)
    dstats["n_none"] = n_dist_none
    m = len(gts)
    return LocalizationEvalResult(
        n=m,
        coarse_source=source,
        coarse=metrics(np.array(coarse).reshape(-1, 5), G) if m else {},
        fine=metrics(np.array(fine).reshape(-1, 5), G) if m else {},
        distance=dstats,
        refined_fraction=n_refined / max(m, 1),
        n_missed=n_missed,
        refine_ms_median=float(np.median(times) * 1e3) if times else math.nan,
        fallback_reasons=reasons,
    )
