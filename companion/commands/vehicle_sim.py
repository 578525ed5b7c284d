"""``companion vehicle-sim``: the kinematic PX4-like vehicle on MAVLink, in real time.

It starts armed, in air, hovering in POSCTL at the start pose of a scenario run, and prints its mode changes.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from typing import Any

from companion.errors import CompanionError, ScenarioError
from companion.mavlink.px4 import mode_name
from companion.sim.scenario import Run, load_scenario
from companion.sim.vehicle import VehicleEndpoint, vehicle_for_run


def register(sub: Any) -> None:
    p = sub.add_parser("vehicle-sim", help="run the kinematic PX4-like vehicle on MAVLink (real time)")
    p.add_argument("--scenario", default="paper-table5",
                   help="scenario name or YAML file (default paper-table5)")
    p.add_argument("--run", default="0", metavar="NAME_OR_INDEX",
                   help="run name or 0-based index (default 0)")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="link URL, repeatable; frames are forwarded between links (default "
                        "udpout:127.0.0.1:14540, where the companion listens)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.set_defaults(func=_run)


def pick_run(scenario_name: str, which: str) -> Run:
    sc = load_scenario(scenario_name)
    for r in sc.runs:
        if r.name == which:
            return r
    try:
        i = int(which)
    except ValueError:
        i = -1
    if 0 <= i < len(sc.runs):
        return sc.runs[i]
    names = ", ".join(r.name for r in sc.runs)
    raise ScenarioError(f"scenario {sc.name}: no run {which!r} "
                        f"(runs: {names}; or an index 0..{len(sc.runs) - 1})")


def _run(args: argparse.Namespace) -> int:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CompanionError(f"--duration: expected a positive number of seconds, got {args.duration}")
    run = pick_run(args.scenario, args.run)
    urls = args.mavlink or ["udpout:127.0.0.1:14540"]
    return asyncio.run(_main(run, urls, args.duration))


async def _main(run: Run, urls: list[str], duration_s: float | None) -> int:
    vehicle = vehicle_for_run(run)
    async with VehicleEndpoint(vehicle, urls) as ep:
        p = run.start.position_ned_m
        print(f"vehicle-sim: run {run.name}: armed, in air at NED ({p[0]:g}, {p[1]:g}, {p[2]:g}) m, "
              f"yaw {run.start.yaw_deg:g} deg, {ep.mode_name}; links: {', '.join(urls)}", flush=True)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        seen = len(ep.mode_log)
        while t_end is None or time.monotonic() < t_end:
            await asyncio.sleep(0.1)
            for ch in ep.mode_log[seen:]:
                pos = vehicle.truth().p_ned_m
                print(f"vehicle-sim: mode {mode_name(ch.main_mode, ch.sub_mode)} ({ch.reason}) at "
                      f"({pos[0]:.2f}, {pos[1]:.2f}, {pos[2]:.2f})", flush=True)
            seen = len(ep.mode_log)
    return 0
