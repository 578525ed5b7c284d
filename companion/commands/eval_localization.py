"""``companion eval localization [--n 500] [--seed S] [--json OUT]``: paper table 4 on the synthetic D455."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from companion.commands.eval_cmd import get_eval_subparsers


def register(sub: Any) -> None:
    esub = get_eval_subparsers(sub)
    p = esub.add_parser("localization",
                        help="coarse vs fine boxes (paper table 4) and the eq. 11 distance, rendered frames")
    p.add_argument("--n", type=int, default=500, help="frames to render (default 500)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the frames (default 0)")
    p.add_argument("--config", default=None, help="configuration file (localization, detector sections)")
    p.add_argument("--coarse", choices=("auto", "detector", "perturbed"), default="auto",
                   help="coarse boxes: the shipped detector, ground truth perturbed like a detector, or "
                        "auto (the detector when the shipped model exists; default)")
    p.add_argument("--json", default=None, help="write the results as JSON here")
    p.set_defaults(func=_run)


def _table(name: str, res: dict[str, dict[str, float]]) -> list[str]:
    lines = [f"{name:<8}{'MAE':>10}{'MRE':>9}{'RMSE':>10}{'rho':>8}{'MRE*':>9}"]
    for p, m in res.items():
        lines.append(f"  {p:<6}{m['mae']:>10.3f}{100 * m['mre']:>8.2f}%{m['rmse']:>10.3f}{m['rho']:>8.4f}"
                     f"{100 * m['mre_paper']:>8.2f}%")
    return lines


def _run(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.errors import ConfigError
    from companion.evaluation.localization_eval import evaluate_localization
    from companion.outputs import check_output_file, json_text, write_text_atomic

    if args.n < 2:
        raise ConfigError(f"--n: expected at least 2 frames, got {args.n}")
    if args.seed < 0:
        raise ConfigError(f"--seed: expected an integer >= 0, got {args.seed}")
    if args.json:
        check_output_file(args.json, inputs=(args.config,), atomic=True)
    cfg = load_config(args.config)
    use = {"auto": None, "detector": True, "perturbed": False}[args.coarse]
    res = evaluate_localization(n=args.n, seed=args.seed, cfg=cfg, use_detector=use)
    d = res.to_dict()
    out = sys.stdout
    if res.coarse_source != "detector":
        print("!" * 100, file=out)
        print("!! NO DETECTOR USED: coarse boxes are the ground truth perturbed like a detector "
              "(perturb_like_detector), not real detections", file=out)
        print("!" * 100, file=out)
    print(f"localization on {res.n} rendered frames (seed {args.seed}), coarse boxes: {res.coarse_source}"
          + (f", {res.n_missed} frames without a matching detection" if res.n_missed else ""), file=out)
    print("units: x, y, w (length), h (width) in px, angle in deg; MRE = mean |e|/|truth| "
          "(angle: mean |e| / 90 deg); MRE* = mean |e| / mean |truth| (the paper's ratio)", file=out)
    for line in _table("coarse", res.coarse) + _table("fine", res.fine):
        print(line, file=out)
    dist = res.distance
    if dist.get("n"):
        print(f"distance (eq. 11, n={dist['n']}, none={dist['n_none']}): "
              f"median |e| {dist['median_abs_pct']:.2f} % of range, mean {dist['mean_abs_pct']:.2f} %, "
              f"p90 {dist['p90_abs_pct']:.2f} %, "
              f"bias {dist['bias_pct']:+.2f} %, rmse {100 * dist['rmse_m']:.1f} cm", file=out)
        for band, b in dist["bands"].items():
            print(f"  {band}: n={b['n']:<4} median |e| {b['median_abs_pct']:.2f} % "
                  f"({100 * b['median_abs_m']:.1f} cm)", file=out)
    else:
        print("distance: no valid measurement", file=out)
    print(f"refined {100 * res.refined_fraction:.1f} % of boxes; refinement+distance median "
          f"{res.refine_ms_median:.2f} ms per detection" +
          (f"; fallbacks: {res.fallback_reasons}" if res.fallback_reasons else ""), file=out)
    if args.json:
        write_text_atomic(args.json, json_text(d, indent=2) + "\n")
    return 0
