"""``companion dataset synth --out DIR --n N --seed S``: the synthetic detector data set (ultralytics OBB)."""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

from companion.errors import CompanionError


def register(sub: Any) -> None:
    p = sub.add_parser("dataset", help="build detector data sets")
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    s = dsub.add_parser("synth", help="render a synthetic OBB data set (images, labels, 16-bit depth, meta)")
    s.add_argument("--out", required=True, help="output directory (images/, labels/, depth/, meta/)")
    s.add_argument("--n", type=int, required=True, help="number of frames")
    s.add_argument(
        "--seed",
        type=int,
        required=True,
        help="set seed; frame i is drawn from (seed, i). The shipped model trained on seed 1; "
        "the held-out evaluation set is seed 900001",
    )
    s.add_argument("--start", type=int, default=0, help="first frame index (for parallel shards)")
    s.add_argument("--no-depth", action="store_true", help="skip the depth images")
    s.add_argument("--min-distance", type=float, default=1.0, help="closest sleeve depth, m")
    s.add_argument("--max-distance", type=float, default=8.0, help="farthest sleeve depth, m")
    s.set_defaults(func=_synth)


def _synth(args: argparse.Namespace) -> int:
    from companion.dataset import DatasetOptions, generate_dataset
    from companion.outputs import check_output_dir

    if args.n <= 0:
        raise CompanionError(f"--n must be positive, got {args.n}")
    if args.seed < 0:
        raise CompanionError(f"--seed must be non-negative, got {args.seed}")
    if args.start < 0:
        raise CompanionError(f"--start must be non-negative, got {args.start}")
    if not (math.isfinite(args.max_distance) and 0.3 <= args.min_distance < args.max_distance <= 100.0):
        raise CompanionError(
            f"need 0.3 <= --min-distance < --max-distance <= 100, got {args.min_distance}, {args.max_distance}"
        )
    check_output_dir(args.out)
    opts = DatasetOptions(distance_m=(args.min_distance, args.max_distance))
    t0 = time.perf_counter()
    out = generate_dataset(
        args.out, args.n, args.seed, start=args.start, opts=opts, write_depth=not args.no_depth
    )
    print(
        f"{out}: wrote {args.n} frames (seed {args.seed}, frames {args.start}..{args.start + args.n - 1}) "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0
