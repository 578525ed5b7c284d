"""Local-clustering refinement of a coarse oriented box (paper section 3.1.2, eq. 6-10, algorithm 1).

``refine_box(depth_m, coarse, cfg)`` returns a ``Refinement``: the fine box, or the coarse box flagged
``refined=False`` with the reason, never anything else. The steps:

1. Region of interest (eq. 6-7): the coarse box's axis-aligned bounds grown by
   ``delta = roi_margin_px + roi_margin_frac * length_px`` (the fraction is of the box's long side, the
   paper's w, because the detector's errors are proportional to it) and clipped to the image.
2. k-means (eq. 9, ``kmeans_k`` clusters; ``kmeans.kmeans_1d``, optimal 1-D k-means on a histogram) on the
   valid depth values in it (``min_depth_m < d < max_depth_m``; at most ~2k of them, evenly subsampled).
3. The sleeve cluster: going from the nearest cluster outwards, the first one with at least
   ``min_cluster_px`` pixels that also covers at least a fifth of the valid pixels of the coarse box's core
   (the central 60 % of its length and width); the paper takes the nearest cluster (algorithm 1) or the one
   under the box centre (text), this asks for both. Neighbouring clusters whose centres are closer than
   3x the sum of their spreads, or than 1 cm + 0.5 % of the depth (one surface split by k-means: a sleeve
   seen obliquely, or its curved face in smooth depth with nothing else in range), are merged in.
4. Depth band: the sleeve's depth changes linearly along its axis when it is seen obliquely, so
   ``d = a + b * s`` (s along the coarse axis) is fitted to the cluster's pixels over the whole region
   (sleeve and conductor share the line; least squares with one robust re-fit) and only the cluster pixels
   within ``max(4 scaled MADs, 8 cm + 4 % of the depth)`` of that line are kept (drops flying pixels and
   objects k-means lumped in).
5. Connected components (8-connected, after a 5x5 closing that bridges dropout stripes) of that mask; those
   with at least a tenth of the best component's pixels inside the coarse box are kept: other objects at
   the sleeve's depth that merely enter the margin are dropped.
6. Conductor trimming: the conductor runs through the sleeve at the same depth, so the cluster is a thin
   line with a thick segment. The kept pixels are projected onto their principal axis (PCA) and cut into
   1-px slices; the *width profile* is each slice's extent across the axis (max - min + 1, with each side's
   edge taken over 5 neighbouring slices so that dropped edge pixels do not dent it, then a 5-slice running
   median). This is robust to holes inside the sleeve (specular dropouts), unlike a pixel count. The
   sleeve's width ``w_s`` is the median profile over the coarse box's central half; the conductor's width
   ``w_c`` is measured at each end separately: the median of the outermost (up to 10) slices past 1.1x
   the coarse half-length (the outermost because, when the coarse box is much too short, sleeve slices lie
   past it too), leaving out the slices cut by the region's border (a conductor leaving the region
   obliquely looks thinner there). The sleeve runs
   from the centre outwards while the profile stays above ``w_c + 0.25 (w_s - w_c)`` at that end (dips
   shorter than 6 % of the coarse length are bridged); the end is placed at the sub-slice crossing. Not
   the midpoint ``(w_s + w_c) / 2``: an obliquely seen end cap tapers, and the truth keeps the taper. An end
   with no thinner conductor beyond it (``w_c`` not below min(0.85 ``w_s``, ``w_s`` - 0.75 px)) borrows the
   other end's threshold; with none, nothing is trimmed (threshold ``w_s / 2``). The pixels beyond the ends
   are dropped.
7. ``cv2.minAreaRect`` on the kept pixels (eq. 10; fed only each row's first and last pixel, which have the
   same hull), shifted back to image coordinates and normalised by ``OrientedBox.from_min_area_rect``.
   Because the renderer's (and an annotator's) box covers whole pixels, the pixel-centre rectangle is grown
   by one pixel in length and width (a run of n pixels spans n - 1 between centres but n on the image).
8. If the kept pixels touch a side of the region that is not the image border (the coarse box was much too
   short), the refinement runs once more with the margin grown by half the coarse length.
9. Plausibility: the fine box must keep 0.4-1.8x the coarse length, 0.3-3x its width, its centre within
   half a coarse length of the coarse centre, and lie inside the image; otherwise it falls back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import LocalizationConfig
from companion.domain import OrientedBox
from companion.localize.kmeans import kmeans_1d

__all__ = ["Refinement", "refine_box", "roi_bounds"]

F64 = npt.NDArray[np.float64]

_CORE_FRAC = 0.3  # half-extent of the core as a fraction of the coarse length / width
_CORE_SUPPORT = 0.2  # fraction of the core's valid pixels the sleeve cluster must cover
_SMOOTH = 5  # width-profile smoothing, slices
_MERGE_M, _MERGE_FRAC = 0.01, 0.005  # depth clusters closer than this (1 cm + 0.5 % of depth) are one surface
_BAND_M, _BAND_FRAC = 0.08, 0.04  # least half-width of the depth band around the sleeve's depth line
_EDGE_WIN = 2  # r: edges taken over 2r+1 slices
_GAP_FRAC = 0.06  # dips shorter than this fraction of the coarse length do not end the sleeve
_GROW_PX = 1.0  # added to the pixel-centre rectangle (see step 6); the renderer's truth does the same
_END_FRAC = 0.25  # the sleeve ends where the width profile falls to w_c + this * (w_s - w_c)
_CLOSE_KERNEL = np.ones((5, 5), np.uint8)  # closing of the sleeve mask before connected components


@dataclass(frozen=True)
class Refinement:
    """``refine_box``'s result: ``box`` is the fine box, or the (sanitised) coarse box when not refined."""

    box: OrientedBox
    refined: bool
    reason: str  # "ok", or why the coarse box was kept
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 (x1, y1 exclusive)
    sleeve_depth_m: float = math.nan  # median depth of the kept pixels
    n_pixels: int = 0  # pixels the fine box was fitted to
    trimmed: bool = False  # whether conductor slices were cut off the ends


def roi_bounds(box: OrientedBox, width_px: int, height_px: int, cfg: LocalizationConfig,
               extra_margin_px: float = 0.0) -> tuple[int, int, int, int]:
    """The region of interest (paper eq. 7) as x0, y0, x1, y1 (exclusive), clipped to the image."""
    corners = box.corners_px()
    delta = cfg.roi_margin_px + cfg.roi_margin_frac * box.length_px + extra_margin_px
    x0 = math.floor(float(corners[:, 0].min()) - delta)
    y0 = math.floor(float(corners[:, 1].min()) - delta)
    x1 = math.ceil(float(corners[:, 0].max()) + delta) + 1
    y1 = math.ceil(float(corners[:, 1].max()) + delta) + 1
    return (min(max(x0, 0), width_px), min(max(y0, 0), height_px),
            min(max(x1, 0), width_px), min(max(y1, 0), height_px))


def _finite_box(b: OrientedBox) -> bool:
    return all(math.isfinite(v) for v in (b.cx_px, b.cy_px, b.length_px, b.width_px, b.angle_rad))


def _sanitise(b: OrientedBox, width_px: int, height_px: int) -> OrientedBox:
    """The coarse box made safe to hand on: finite, centre inside the image, sizes non-negative."""
    if not _finite_box(b):
        return OrientedBox((width_px - 1) / 2.0, (height_px - 1) / 2.0, 0.0, 0.0, 0.0, b.score)
    cx = min(max(b.cx_px, 0.0), width_px - 1.0)
    cy = min(max(b.cy_px, 0.0), height_px - 1.0)
    if cx == b.cx_px and cy == b.cy_px and b.length_px >= b.width_px >= 0.0:
        return b
    return OrientedBox.from_sides(cx, cy, abs(b.length_px), abs(b.width_px), b.angle_rad, b.score)


def _box_mask(shape: tuple[int, int], x0: int, y0: int, box: OrientedBox, frac_l: float, frac_w: float,
              pad_px: float) -> npt.NDArray[np.bool_]:
    """Pixels of the ROI whose centres lie in ``box`` scaled by (frac_l, frac_w) and grown by ``pad_px``."""
    b = OrientedBox(box.cx_px - x0, box.cy_px - y0, max(box.length_px * frac_l + 2 * pad_px, 1.0),
                    max(box.width_px * frac_w + 2 * pad_px, 1.0), box.angle_rad)
    img = np.zeros(shape, np.uint8)
    # fillConvexPoly with 4 fractional bits: pixel (i, j) is filled when its centre is inside
    cv2.fillConvexPoly(img, np.round(b.corners_px() * 16.0).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return img.view(np.bool_)


def _median(a: npt.NDArray[np.floating]) -> float:
    """Median (upper median for even sizes) without np.median's overhead."""
    n = a.shape[0]
    return float(np.partition(a, n // 2)[n // 2])


def _line_fit(x: F64, y: npt.NDArray[np.floating]) -> tuple[float, float]:
    """Least-squares y = a + b x."""
    mx = float(x.mean())
    my = float(y.mean())
    dx = x - mx
    sxx = float(np.dot(dx, dx))
    b = float(np.dot(dx, y - my)) / sxx if sxx > 0 else 0.0
    return my - b * mx, b


def _crossing(prof: F64, thr: float, start: int, step: int, max_gap: int) -> tuple[float, bool]:
    """Walk from ``start`` in direction ``step`` while the profile is >= thr (gaps up to ``max_gap``
    slices allowed); the sub-slice position where it falls below for good, and whether the walk ran off
    the end of the profile instead (the sleeve may continue beyond the region)."""
    n = prof.shape[0]
    last = start
    j = start
    gap = 0
    while 0 <= j < n:
        if prof[j] >= thr:
            last = j
            gap = 0
        else:
            gap += 1
            if gap > max_gap:
                break
        j += step
    ran_off = not 0 <= last + step < n
    nxt = last + step
    if not ran_off and prof[last] > prof[nxt]:
        frac = (prof[last] - thr) / (prof[last] - prof[nxt])
        return last + step * min(max(frac, 0.0), 1.0), False
    return last + 0.5 * step, ran_off


def _shifted(a: F64, r: int, fill: float) -> F64:
    """(2r+1, n): ``a`` shifted by -r..r slices, ``fill`` beyond its ends."""
    n = a.shape[0]
    out = np.full((2 * r + 1, n), fill)
    for k in range(-r, r + 1):
        if k >= 0:
            out[k + r, k:] = a[:n - k]
        else:
            out[k + r, :k] = a[-k:]
    return out


def _rolling_median(a: F64, r: int) -> F64:
    """Median over 2r+1 neighbouring slices (the ends use the end value)."""
    sh = _shifted(a, r, 0.0)
    for k in range(1, r + 1):
        sh[r + k, :k] = a[0]
        sh[r - k, a.shape[0] - k:] = a[-1]
    return np.partition(sh, r, axis=0)[r]


def refine_box(depth_m: npt.NDArray[np.floating], coarse: OrientedBox, cfg: LocalizationConfig) -> Refinement:
    """Refine ``coarse`` on the aligned depth image (metres, 0 = no data). Never raises on bad data.

    When the sleeve runs into the edge of the region of interest (the coarse box was too short), the
    refinement is run once more with the margin grown by half the coarse length; a sleeve that still runs
    into it (or a second run that fails) is not refined: the fit's centre and length would be the region's,
    not the sleeve's (and a bare conductor, which runs past any region, is no sleeve).
    """
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {depth_m.shape}")
    res, truncated = _refine_once(depth_m, coarse, cfg, 0.0)
    if not truncated:
        return res
    again, still = _refine_once(depth_m, coarse, cfg, 0.5 * coarse.length_px)
    if again.refined and not still:
        return again
    H, W = depth_m.shape
    why = "the sleeve runs past its grown region of interest" if again.refined or still else again.reason
    return Refinement(_sanitise(coarse, W, H), False, f"cut by the region of interest ({why})", again.roi)


def _refine_once(depth_m: npt.NDArray[np.floating], coarse: OrientedBox, cfg: LocalizationConfig,
                 extra_margin_px: float) -> tuple[Refinement, bool]:
    H, W = depth_m.shape
    safe = _sanitise(coarse, W, H)

    def fallback(reason: str, roi: tuple[int, int, int, int] = (0, 0, 0, 0)) -> tuple[Refinement, bool]:
        return Refinement(safe, False, reason, roi), False

    if not _finite_box(coarse) or coarse.length_px <= 0.0 or coarse.width_px < 0.0:
        return fallback("invalid coarse box")
    if not (0.0 <= coarse.cx_px <= W - 1 and 0.0 <= coarse.cy_px <= H - 1):
        return fallback("coarse box centre outside the image")
    roi = roi_bounds(coarse, W, H, cfg, extra_margin_px)
    x0, y0, x1, y1 = roi
    if x1 - x0 < 3 or y1 - y0 < 3:
        return fallback("region of interest too small", roi)

    sub = np.asarray(depth_m[y0:y1, x0:x1], dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = (sub > cfg.min_depth_m) & (sub < cfg.max_depth_m)
    n_valid = int(np.count_nonzero(valid))
    if n_valid < max(cfg.min_cluster_px, cfg.kmeans_k):
        return fallback(f"too few valid depth pixels ({n_valid})", roi)

    half_l = 0.5 * coarse.length_px
    core = _box_mask(sub.shape, x0, y0, coarse, 2 * _CORE_FRAC, 2 * _CORE_FRAC, 0.5) & valid
    n_core = int(np.count_nonzero(core))
    if n_core < 3:  # a thin, far sleeve with dropouts: the whole coarse box (grown by a pixel) as the core
        core = _box_mask(sub.shape, x0, y0, coarse, 1.0, 1.0, 1.0) & valid
        n_core = int(np.count_nonzero(core))
    if n_core < 3:
        return fallback("no valid depth under the coarse box", roi)

    vals = sub[valid]
    # k-means on at most ~2k values: the centres need a sample, not every pixel
    stride = max(1, vals.size // 2048)
    clusters = kmeans_1d(vals[::stride], cfg.kmeans_k)
    core_vals = sub[core]
    core_lab = clusters.labels(core_vals)
    core_count = np.bincount(core_lab, minlength=clusters.k)
    all_count = clusters.counts * stride
    chosen = -1
    for i in range(clusters.k):  # nearest first
        if all_count[i] >= cfg.min_cluster_px and core_count[i] >= _CORE_SUPPORT * n_core:
            chosen = i
            break
    if chosen < 0:
        return fallback("no near depth cluster under the coarse box", roi)
    # merge neighbours that are the same surface split by k-means: closer than three spreads, or than a few
    # centimetres (a sleeve's own curvature): with only sleeve and conductor in range and smooth or quantised
    # depth, k-means splits the curved surface into clusters of almost no spread that would never merge
    def same_surface(i: int, j: int) -> bool:
        gap = clusters.centres[j] - clusters.centres[i]
        floor = _MERGE_M + _MERGE_FRAC * clusters.centres[i]
        return bool(gap < max(3.0 * (clusters.stds[i] + clusters.stds[j]), floor))

    lo_i = hi_i = chosen
    while hi_i + 1 < clusters.k and same_surface(hi_i, hi_i + 1):
        hi_i += 1
    while lo_i - 1 >= 0 and same_surface(lo_i - 1, lo_i):
        lo_i -= 1
    # the sleeve cluster (merged), then a band around the sleeve's depth line: its depth changes along its
    # axis when it is seen obliquely, so d = a + b * s is fitted (least squares, one robust re-fit) on the
    # cluster's pixels of the whole region (sleeve and conductor share the line) and the pixels far from it
    # (flying pixels at depth edges, objects that k-means lumped in) are dropped
    cand = valid.copy()
    if lo_i > 0:
        cand &= sub > np.float32(clusters.upper[lo_i - 1])
    if hi_i < clusters.k - 1:
        cand &= sub <= np.float32(clusters.upper[hi_i])
    cy_i, cx_i = np.nonzero(cand)
    step = max(1, cy_i.size // 2048)
    ca0, sa0 = math.cos(coarse.angle_rad), math.sin(coarse.angle_rad)
    cy_s, cx_s = cy_i[::step], cx_i[::step]
    s_c = (cx_s + (x0 - coarse.cx_px)) * ca0 + (cy_s + (y0 - coarse.cy_px)) * sa0
    d_c = sub[cy_s, cx_s].astype(np.float64)
    med = _median(d_c)
    a_fit, b_fit = med, 0.0
    inl = np.ones(d_c.shape[0], dtype=bool)
    for _ in range(2):
        if np.count_nonzero(inl) < 3 or float(np.ptp(s_c[inl])) < 2.0:
            break
        a_fit, b_fit = _line_fit(s_c[inl], d_c[inl])
        resid = d_c - (a_fit + b_fit * s_c)
        mad = _median(np.abs(resid))
        inl = np.abs(resid) <= max(3.0 * 1.4826 * mad, 0.01 + 0.005 * med)
    resid = d_c - (a_fit + b_fit * s_c)
    mad = _median(np.abs(resid - _median(resid)))
    tol = max(4.0 * 1.4826 * mad, _BAND_M + _BAND_FRAC * med)
    # the depth line over the ROI, separable in x and y
    gx = (np.arange(x0, x1, dtype=np.float32) - np.float32(coarse.cx_px)) * np.float32(b_fit * ca0)
    gy = (np.arange(y0, y1, dtype=np.float32) - np.float32(coarse.cy_px)) * np.float32(b_fit * sa0)
    line = gy[:, None] + (gx + np.float32(a_fit))[None, :]
    mask = cand & (np.abs(sub - line) <= np.float32(tol))

    # components of the mask with small gaps (dropout stripes across the sleeve) closed
    closed = cv2.morphologyEx(mask.view(np.uint8), cv2.MORPH_CLOSE, _CLOSE_KERNEL)
    n_cc, cc = cv2.connectedComponents(closed, connectivity=8)
    cc[~mask] = 0
    inside = _box_mask(sub.shape, x0, y0, coarse, 1.0, 1.0, 1.0) & mask
    hits = np.bincount(cc[inside], minlength=n_cc)
    hits[0] = 0
    best = int(hits.max()) if hits.size else 0
    if best < 3:
        return fallback("sleeve cluster does not overlap the coarse box", roi)
    keep_ids = np.flatnonzero(hits >= max(3, 0.1 * best))
    keep = np.isin(cc, keep_ids) if keep_ids.size > 1 else (cc == keep_ids[0])
    ys, xs = np.nonzero(keep)
    if ys.size < cfg.min_cluster_px:
        return fallback(f"sleeve cluster too small ({ys.size} px)", roi)

    # principal axis of the kept pixels (sleeve and conductor share it); the coarse angle for blobs
    px = xs.astype(np.float64) + x0
    py = ys.astype(np.float64) + y0
    mx, my = float(px.mean()), float(py.mean())
    sxx = float(np.mean((px - mx) ** 2))
    syy = float(np.mean((py - my) ** 2))
    sxy = float(np.mean((px - mx) * (py - my)))
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
    l1, l2 = tr / 2.0 + disc, tr / 2.0 - disc
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy) if l1 > 4.0 * max(l2, 1e-9) else coarse.angle_rad
    ca, sa = math.cos(theta), math.sin(theta)
    s_pix = (px - coarse.cx_px) * ca + (py - coarse.cy_px) * sa
    t_pix = (py - coarse.cy_px) * ca - (px - coarse.cx_px) * sa
    # slices of 1 px along the axis, with r empty slices padded at both ends so that the windowed
    # edges below behave the same at the ends of the cluster as inside it
    r = _EDGE_WIN
    s_min = float(s_pix.min()) - r  # the along-axis coordinate of slice 0
    slice_idx = np.floor(s_pix - s_min + 0.5).astype(np.intp)
    n_sl = int(slice_idx.max()) + 1 + r
    # width profile: extent across the axis per slice (robust to holes inside the sleeve, e.g. the
    # dropouts of specular highlights), median-smoothed over _SMOOTH slices
    t_hi = np.full(n_sl, -np.inf)
    t_lo = np.full(n_sl, np.inf)
    np.maximum.at(t_hi, slice_idx, t_pix)
    np.minimum.at(t_lo, slice_idx, t_pix)
    occupied = np.isfinite(t_hi)
    # each side's edge over a window of 2r+1 slices, so that a few dropped edge pixels do not dent the
    # profile; the ends found on it are moved r slices back in below
    t_hi = _shifted(t_hi, r, -np.inf).max(0)
    t_lo = _shifted(t_lo, r, np.inf).min(0)
    prof_raw = np.where(np.isfinite(t_hi) & np.isfinite(t_lo), t_hi - t_lo + 1.0, 0.0)
    prof = _rolling_median(prof_raw, _SMOOTH // 2)
    centre_sl = round(-s_min)
    s_of = np.arange(n_sl) + s_min  # along-axis coordinate of each slice centre
    core_sl = np.abs(s_of) <= 0.5 * half_l
    if not core_sl.any() or not 0 <= centre_sl < n_sl:
        return fallback("sleeve cluster misses the coarse centre", roi)
    w_s = _median(prof[core_sl])
    if w_s <= 0.0:
        return fallback("empty width profile", roi)
    # the conductor's width beyond each end of the coarse box, and a threshold per end
    thr_side = []
    # slices cut by the region's border (where the conductor leaves it) have a false width: excluded from
    # the conductor's width, with their neighbours (the windows above reach r + _SMOOTH // 2 slices)
    rw_, rh_ = x1 - x0, y1 - y0
    on_border = (xs == 0) | (ys == 0) | (xs == rw_ - 1) | (ys == rh_ - 1)
    clipped = np.zeros(n_sl, dtype=bool)
    clipped[slice_idx[on_border]] = True
    if clipped.any():
        clipped = _shifted(clipped.astype(np.float64), r + _SMOOTH // 2, 0.0).max(0) > 0
    usable = occupied & ~clipped
    # the outermost usable slices at each end: when the coarse box is much too short, sleeve slices lie
    # beyond it too, and a sleeve seen in perspective narrows towards its far end
    use_idx = np.flatnonzero(usable)
    n_end = max(3, min(10, use_idx.size // 10))
    ends_lo = np.zeros(n_sl, dtype=bool)
    ends_lo[use_idx[:n_end]] = True
    ends_hi = np.zeros(n_sl, dtype=bool)
    ends_hi[use_idx[-n_end:]] = True
    for outer in ((s_of <= -1.1 * half_l) & ends_lo, (s_of >= 1.1 * half_l) & ends_hi):
        w_c = _median(prof[outer]) if np.count_nonzero(outer) >= 3 else math.nan
        thinner = w_c < min(0.85 * w_s, w_s - 0.75)  # else no conductor (or one as thick) at this end
        thr_side.append(w_c + _END_FRAC * (w_s - w_c) if thinner else math.nan)
    known = [t for t in thr_side if math.isfinite(t)]
    trimmed = bool(known)
    # an end with no conductor measured borrows the other end's threshold; none measured: no trimming
    thr_lo, thr_hi = (t if math.isfinite(t) else (max(known) if known else 0.5 * w_s) for t in thr_side)
    thr = max(thr_lo, thr_hi)
    # start the walk from the core slice with the largest profile nearest the centre
    start = centre_sl if prof[centre_sl] >= thr else int(np.flatnonzero(core_sl)[np.argmax(prof[core_sl])])
    if prof[start] < min(thr_lo, thr_hi):
        return fallback("sleeve cluster misses the coarse centre", roi)
    gap = max(2, round(_GAP_FRAC * coarse.length_px))
    c_lo, _ = _crossing(prof, thr_lo, start, -1, gap)
    c_hi, _ = _crossing(prof, thr_hi, start, +1, gap)
    e_lo, e_hi = c_lo + s_min + r, c_hi + s_min - r
    sel = (s_pix >= e_lo) & (s_pix <= e_hi)
    n_sel = int(np.count_nonzero(sel))
    if n_sel < max(5, cfg.min_cluster_px // 2):
        return fallback(f"trimmed sleeve too small ({n_sel} px)", roi)
    trimmed = trimmed and n_sel < ys.size
    sx, sy = xs[sel], ys[sel]
    # the hull, hence the min-area rectangle, only depends on each row's first and last pixel
    # (np.nonzero returns the pixels row by row)
    b = np.flatnonzero(sy[1:] != sy[:-1])
    ends = np.concatenate([[0], b + 1, b, [sy.size - 1]])
    pts = np.stack([sx[ends], sy[ends]], axis=1).astype(np.float32)
    (rcx, rcy), (rw, rh), rang = cv2.minAreaRect(pts)
    rect = ((float(rcx) + x0, float(rcy) + y0), (float(rw) + _GROW_PX, float(rh) + _GROW_PX), float(rang))
    fine = OrientedBox.from_min_area_rect(rect, coarse.score)
    # did the sleeve run into a side of the region that is not the image border?
    truncated = bool((x0 > 0 and sx.min() <= 1) or (y0 > 0 and sy.min() <= 1)
                     or (x1 < W and sx.max() >= x1 - x0 - 2) or (y1 < H and sy.max() >= y1 - y0 - 2))

    why = _implausible(fine, coarse, W, H)
    if why:
        return Refinement(safe, False, why, roi), truncated
    return Refinement(fine, True, "ok", roi, med, n_sel, trimmed), truncated


def _implausible(fine: OrientedBox, coarse: OrientedBox, W: int, H: int) -> str:
    if not _finite_box(fine):
        return "fitted box is not finite"
    if not 0.4 * coarse.length_px <= fine.length_px <= 1.8 * coarse.length_px:
        return f"fitted length {fine.length_px:.1f} px implausible for coarse {coarse.length_px:.1f} px"
    if not 0.3 * coarse.width_px <= fine.width_px <= 3.0 * max(coarse.width_px, 1.0):
        return f"fitted width {fine.width_px:.1f} px implausible for coarse {coarse.width_px:.1f} px"
    if math.hypot(fine.cx_px - coarse.cx_px, fine.cy_px - coarse.cy_px) > 0.5 * coarse.length_px:
        return "fitted centre too far from the coarse centre"
    c = fine.corners_px()
    if c[:, 0].min() < -1.0 or c[:, 0].max() > W or c[:, 1].min() < -1.0 or c[:, 1].max() > H:
        return "fitted box leaves the image"
    return ""
