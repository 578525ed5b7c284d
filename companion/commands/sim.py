"""``companion sim``: the closed loop (kinematic vehicle, synthetic D455, the real pipeline) over a scenario."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.errors import CompanionError
from companion.outputs import check_distinct_outputs, check_output_file, json_text, replace_atomic, write_text_atomic

if TYPE_CHECKING:
    from companion.sim.scenario import Scenario

log = logging.getLogger("companion.sim")


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="closed-loop simulation: vehicle, synthetic camera, detector, guidance")
    p.add_argument("--scenario", default="paper-table5", help="built-in scenario name or a scenario YAML file")
    p.add_argument("--run", action="append", default=None, metavar="NAME", help="only this run (repeatable)")
    p.add_argument("--config", default=None, help="configuration file (default: built-in defaults)")
    p.add_argument("--json", default=None, metavar="OUT", help="write the result JSON here")
    p.add_argument("--record", default=None, metavar="OUT.mcap",
                   help="record each run (OUT-<run>.mcap when there are several)")
    p.add_argument("--force", action="store_true", help="overwrite existing --record files")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="trajectory in plan and elevation")
    p.add_argument("--detector", choices=("model", "oracle"), default="model",
                   help="model: the ONNX detector (default); oracle: project the true sleeve (diagnosis only)")
    p.set_defaults(func=_sim)


def _table(result: Any) -> str:
    lines = [f"scenario {result.scenario}: sleeve approach errors (final docking point - ideal, NED)",
             f"{'run':<14} {'ok':<4} {'state':<16} {'x m':>8} {'y m':>8} {'z m':>8} {'yaw deg':>8} "
             f"{'clear m':>8} {'hold s':>7}"]
    for r in result.runs:
        e = r.error_m
        th = f"{r.time_to_hold_s:7.1f}" if r.time_to_hold_s is not None else "      -"
        lines.append(f"{r.name:<14} {'yes' if r.success else 'NO':<4} {r.final_state:<16} {e['x']:+8.3f} "
                     f"{e['y']:+8.3f} {e['z']:+8.3f} {r.yaw_error_deg:+8.2f} {r.min_clearance_m:8.3f} {th}")
    m = result.mae
    if m:
        lines.append(f"{'MAE':<14} {'':<4} {'':<16} {m['x']:8.3f} {m['y']:8.3f} {m['z']:8.3f} "
                     f"{m['yaw_deg']:8.2f}")
    for r in result.runs:
        p50 = f"{r.frame_to_setpoint_ms_p50:.0f}" if r.frame_to_setpoint_ms_p50 is not None else "-"
        p99 = f"{r.frame_to_setpoint_ms_p99:.0f}" if r.frame_to_setpoint_ms_p99 is not None else "-"
        c99 = f"{r.capture_to_setpoint_ms_p99:.0f}" if r.capture_to_setpoint_ms_p99 is not None else "-"
        lines.append(f"{r.name}: detector {r.detector_fps:.1f} fps (mean inference {r.mean_infer_ms:.1f} ms), "
                     f"setpoints {r.setpoint_rate_hz:.1f} Hz, frame-to-setpoint p50 {p50} ms p99 {p99} ms "
                     f"(from the render instant p99 {c99} ms), {r.frames_processed}/{r.frames} frames processed")
        if r.hold_max_error_m is not None:
            lines.append(f"{r.name}: held {r.hold_s:.1f} s after docking, the true docking point at most "
                         f"{r.hold_max_error_m:.3f} m from the ideal")
    return "\n".join(lines)


def _plot(result: Any, out: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise CompanionError("--plot needs matplotlib: pip install 'companion[plot]'") from err
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5.5))
    for r in result.runs:
        t = r.trajectory
        if not t:
            continue
        n = [p[1] for p in t]
        e = [p[2] for p in t]
        h = [-p[3] for p in t]
        ax1.plot(e, n, label=r.name)
        ax1.plot(e[0], n[0], "o", color="grey")
        ax2.plot([p[0] for p in t], h, label=r.name)
    if result.runs:
        s = result.runs[0].sleeve_ned_m
        yaw = math.radians(result.runs[0].sleeve_yaw_deg)
        ax1.plot([s[1] - 0.3 * math.sin(yaw), s[1] + 0.3 * math.sin(yaw)],
                 [s[0] - 0.3 * math.cos(yaw), s[0] + 0.3 * math.cos(yaw)], "k-", lw=4, label="sleeve")
        ax2.axhline(-s[2], color="k", lw=2, label="sleeve height")
        ax2.axhline(-s[2] + 1.0, color="g", ls="--", label="dock height")
        ax2.axhline(-s[2] + 1.5, color="b", ls=":", label="mid waypoint")
    ax1.set_xlabel("east m")
    ax1.set_ylabel("north m")
    ax1.set_aspect("equal")
    ax1.set_title("plan (docking point)")
    ax1.legend(fontsize=8)
    ax2.set_xlabel("time since arm s")
    ax2.set_ylabel("height m")
    ax2.set_title("elevation")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    try:
        replace_atomic(out, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


def _check_outputs(args: argparse.Namespace, scenario: Scenario) -> None:
    """Every output may be written, before any run starts: --json, --plot, and the recording of each run
    (an existing one only with --force); no two outputs are the same file."""
    from companion.sim.closed_loop import record_paths

    inputs = [args.config, args.scenario if Path(args.scenario).is_file() else None]
    outs: list[tuple[str, Path]] = []
    if args.json:
        outs.append(("--json", check_output_file(args.json, inputs=inputs, atomic=True)))
    if args.plot:
        try:
            import matplotlib  # noqa: F401 - only whether it is there
        except ImportError as err:
            raise CompanionError("--plot needs matplotlib: pip install 'companion[plot]'") from err
        outs.append(("--plot", check_output_file(args.plot, inputs=inputs, atomic=True)))
    if args.record:
        if Path(args.record).is_dir():
            raise CompanionError(f"{args.record}: is a directory (give --record a file name)")
        for rec in record_paths(scenario, args.record, args.run).values():
            outs.append(("--record", check_output_file(rec, force=args.force, inputs=inputs, atomic=True)))
    check_distinct_outputs(outs)


def _sim(args: argparse.Namespace) -> int:
    from companion.config import Config, load_config
    from companion.infer.detector import Detector
    from companion.sim.closed_loop import run_scenario
    from companion.sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    cfg = load_config(args.config) if args.config else Config()
    if args.run:
        names = {r.name for r in scenario.runs}
        missing = [n for n in args.run if n not in names]
        if missing:
            raise CompanionError(f"scenario {scenario.name} has no run {missing[0]!r} "
                                 f"(runs: {', '.join(sorted(names))})")
    _check_outputs(args, scenario)
    if args.detector == "oracle":
        print("NOTE: --detector oracle: boxes are the projected TRUE sleeve (+noise), not the learned detector")
        detector: Any = "oracle"
    else:
        detector = Detector(cfg.detector.model, cfg.detector)
    result = asyncio.run(run_scenario(scenario, cfg, detector, args.record, args.run))
    print(_table(result))
    if args.json:
        write_text_atomic(args.json, json_text(result.to_json(), indent=2))
    if args.plot:
        _plot(result, args.plot)
    return 0 if all(r.success for r in result.runs) else 1
