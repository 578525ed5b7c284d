"""Render time per 848x480 synthetic D455 frame (median over many frames and poses).

Run: python bench/bench_render.py [--frames 100]

Both renderings are timed over the same poses, interleaved: the anti-aliased default
(``ImageEffects.psf_sigma_px`` 0.5) and the pixel-centre cast (``psf_sigma_px`` 0), and their ratio printed.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.sim.render import ImageEffects, Renderer, SceneSpec
from companion.sim.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    run = load_scenario("paper-table5").runs[0]
    scene = SceneSpec.from_run(run)
    renderers = {psf: Renderer(scene, seed=1, effects=ImageEffects(psf_sigma_px=psf)) for psf in (0.5, 0.0)}
    start = np.asarray(run.start.position_ned_m)
    dock = np.asarray(run.sleeve.position_ned_m) + np.array([0.0, 0.0, -1.0])
    times: dict[float, list[float]] = {psf: [] for psf in renderers}
    for i in range(args.frames):
        s = i / max(1, args.frames - 1)
        p = start * (1 - s) + dock * s  # fly from the start pose down to the docked pose
        yaw = math.radians(30 + 60 * s)
        R, pc = camera_pose_ned(tuple(p), quat_from_euler(0.02, -0.02, yaw), R_BODY_CAM_DOWN, (0, 0, 0))
        for psf, r in renderers.items():
            t0 = time.perf_counter()
            r.render(R, pc, seq=i)
            times[psf].append(time.perf_counter() - t0)
    med = {}
    for psf, t in times.items():
        ms = np.array(t) * 1e3
        med[psf] = float(np.median(ms))
        print(f"render 848x480, psf {psf:.1f} px: median {med[psf]:.1f} ms, p90 {np.percentile(ms, 90):.1f} ms, "
              f"max {ms.max():.1f} ms over {len(ms)} frames")
    print(f"anti-aliased / pixel-centre: {med[0.5] / med[0.0]:.2f}x")


if __name__ == "__main__":
    main()
