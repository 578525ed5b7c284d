"""Render time per 848x480 synthetic D455 frame (median over many frames and poses).

Run: python bench/bench_render.py [--frames 100]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.sim.render import Renderer, SceneSpec
from companion.sim.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    run = load_scenario("paper-table5").runs[0]
    r = Renderer(SceneSpec.from_run(run), seed=1)
    start = np.asarray(run.start.position_ned_m)
    dock = np.asarray(run.sleeve.position_ned_m) + np.array([0.0, 0.0, -1.0])
    times = []
    for i in range(args.frames):
        s = i / max(1, args.frames - 1)
        p = start * (1 - s) + dock * s  # fly from the start pose down to the docked pose
        yaw = math.radians(30 + 60 * s)
        R, pc = camera_pose_ned(tuple(p), quat_from_euler(0.02, -0.02, yaw), R_BODY_CAM_DOWN, (0, 0, 0))
        t0 = time.perf_counter()
        r.render(R, pc, seq=i)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    print(f"render 848x480: median {np.median(ms):.1f} ms, p90 {np.percentile(ms, 90):.1f} ms, "
          f"max {ms.max():.1f} ms over {len(ms)} frames")


if __name__ == "__main__":
    main()
