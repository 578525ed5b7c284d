"""Refinement + distance time per detection, next to scikit-learn KMeans on the same region.

Frames are the evaluation's (``companion eval localization``): random scenes seen from 1-5 m with tilts, the
coarse box the truth perturbed like a detector. Per detection we time ``refine_box`` + ``sleeve_distance``
(the best of ``--repeat`` runs, to keep other processes' load out), and the reference
``sklearn.cluster.KMeans(n_clusters=3, n_init=10)`` on the same valid depth values of the same region.
scikit-learn is a benchmark/test dependency only.

Run: python bench/bench_localize.py [--detections 100] [--repeat 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np

from companion.config import LocalizationConfig
from companion.evaluation.localization_eval import _draw_sample, perturb_like_detector
from companion.localize.distance import sleeve_distance
from companion.localize.refine import refine_box, roi_bounds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--detections", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--sklearn-threads", type=int, default=1,
                    help="OpenMP/BLAS threads for scikit-learn (default 1: our code is single-threaded; on a "
                         "loaded 2-core machine more threads only oversubscribe it); 0 = library default")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    limit = threadpool_limits(limits=args.sklearn_threads) if args.sklearn_threads > 0 else None

    cfg = LocalizationConfig()
    rng = np.random.default_rng(args.seed)
    ours, ref, roi_px = [], [], []
    for _ in range(args.detections):
        s = _draw_sample(rng)
        if s is None:
            continue
        coarse = perturb_like_detector(s.gt, rng)
        depth = s.frame.depth_m
        K = s.frame.intrinsics
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            r = refine_box(depth, coarse, cfg)
            sleeve_distance(depth, r.box, K, cfg)
            best = min(best, time.perf_counter() - t0)
        ours.append(best)
        x0, y0, x1, y1 = roi_bounds(coarse, K.width_px, K.height_px, cfg)
        sub = depth[y0:y1, x0:x1]
        vals = sub[(sub > cfg.min_depth_m) & (sub < cfg.max_depth_m)].astype(np.float64)[:, None]
        roi_px.append(sub.size)
        if vals.shape[0] < 3:
            continue
        best = float("inf")
        for _ in range(max(1, args.repeat // 2)):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                KMeans(n_clusters=3, n_init=10, random_state=0).fit(vals)
            best = min(best, time.perf_counter() - t0)
        ref.append(best)
    if limit is not None:
        limit.unregister()
    o = np.array(ours) * 1e3
    k = np.array(ref) * 1e3
    res = {
        "detections": int(o.size),
        "refine_plus_distance_ms": {"median": float(np.median(o)), "p90": float(np.percentile(o, 90)),
                                    "max": float(o.max())},
        "sklearn_kmeans_ms": {"median": float(np.median(k)), "p90": float(np.percentile(k, 90))},
        "ratio_sklearn_over_ours": float(np.median(k) / np.median(o)),
        "sklearn_threads": args.sklearn_threads,
        "roi_px_median": float(np.median(roi_px)),
    }
    print(f"refinement + distance: median {res['refine_plus_distance_ms']['median']:.3f} ms, "
          f"p90 {res['refine_plus_distance_ms']['p90']:.3f} ms per detection ({o.size} detections, "
          f"ROI median {res['roi_px_median']:.0f} px)")
    print(f"sklearn KMeans(n_clusters=3, n_init=10) on the same ROI ({args.sklearn_threads or 'default'} "
          f"thread(s)): median {res['sklearn_kmeans_ms']['median']:.2f} ms")
    print(f"ratio (sklearn / ours): {res['ratio_sklearn_over_ours']:.1f}x")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
