"""``companion replay FILE``: re-run perception, tracking and guidance over a recording and report.

The report: frame count, resolution, duration, mean rate, median frame period, gaps (frame intervals over
1.5 median periods), colour/depth images that found no partner; then what perception found (detection rate,
NED observations, mean inference time, the final estimate), where the vehicle states came from, and, for our
own recordings, whether the recorded estimates and setpoints were reproduced; the replay speed.

``--out`` writes an annotated MCAP for Foxglove, ``--report DIR`` PNG plots + summary.json, ``--json`` the
summary. Detections: ``model`` (default; the shipped ONNX model, ``--model`` or ``detector.model``; without
any model file the command says so and reports the frames only), ``recorded`` (the boxes our recording holds:
re-runs localization, tracking and guidance on the recorded detections) or ``none``.

A truncated MCAP file is replayed up to the damage, its outputs are written, one line says where it stopped
and the command exits 1. Other bad input (not a recording, no camera topics, ...) exits 2 with one line (cli).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from companion.camera import ros_msgs
from companion.camera.base import open_recording
from companion.camera.mcap_source import McapSource, _scan_topics, check_mcap_file
from companion.config import Config, load_config
from companion.errors import CompanionError, ModelError, RecordingError
from companion.outputs import check_distinct_outputs, check_output_dir, check_output_file, json_text, write_text_atomic
from companion.pipeline import BoxDetector
from companion.replay import (  # FrameStats, Gap, frame_stats: kept importable from here
    GAP_FACTOR,
    REPORT_FILES,
    Agreement,
    FrameStats,  # noqa: F401
    Gap,  # noqa: F401
    RecordedBoxes,
    ReplayResult,
    SideChannels,
    frame_count_hint,
    frame_stats,  # noqa: F401
    read_side_channels,
    recorded_config,
    replay,
    summary,
    write_report,
)

DETECTIONS = ("model", "recorded", "none")


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run perception and guidance over a recording (MCAP, RealSense "
                                      ".bag/.db3): report, annotated MCAP, plots")
    p.add_argument("file", help="MCAP file or RealSense recording")
    p.add_argument("--config", default=None,
                   help="configuration file (default: the one stored in the recording, else the defaults)")
    p.add_argument("--json", default=None, metavar="OUT", help="write the summary JSON to OUT")
    p.add_argument("--out", default=None, metavar="ANNOTATED.mcap",
                   help="write the frames with the detections, estimates and setpoints for Foxglove")
    p.add_argument("--report", default=None, metavar="DIR", help="PNG plots and summary.json in DIR")
    p.add_argument("--force", action="store_true", help="overwrite the --out file if it exists")
    p.add_argument("--model", default=None, metavar="M.onnx",
                   help="detector model (default: the shipped one)")
    p.add_argument("--detections", choices=DETECTIONS, default="model",
                   help="model: run the detector (default); recorded: the detections stored in our recording "
                        "(re-runs localization, tracking and guidance on them); none: frames only")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="replay only the first N frames")
    p.set_defaults(func=run)


class _Progress:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, total: int | None) -> None:
        self.total = total
        self.enabled = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._drawn = False

    def __call__(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and done != self.total:
            return
        self._last = now
        fps = done / max(now - self.t0, 1e-9)
        if self.total:
            frac = min(1.0, done / self.total)
            bar = "#" * round(30 * frac)
            text = f"\rreplay [{bar:<30}] {done}/{self.total} frames {fps:6.1f} frames/s"
        else:
            text = f"\rreplay {done} frames {fps:6.1f} frames/s"
        sys.stderr.write(text)
        sys.stderr.flush()
        self._drawn = True

    def done(self) -> None:
        if self._drawn:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _check_images(path: Path) -> None:
    """A foreign MCAP (no camera images at all): one line naming the topics that are there. (A file cut off
    before its camera topics appear is left to ``McapSource``, which says where it is truncated.)"""
    topics, cut = _scan_topics(check_mcap_file(path))
    if cut is None and not any(s in (ros_msgs.IMAGE, ros_msgs.COMPRESSED_IMAGE) for s in topics.values()):
        listing = ", ".join(f"{t} ({s})" for t, s in sorted(topics.items())) or "none"
        raise RecordingError(f"{path}: no camera images to replay (no {ros_msgs.IMAGE} or "
                             f"{ros_msgs.COMPRESSED_IMAGE} topic); topics in the file: {listing}")


def _detector(args: argparse.Namespace, cfg: Config, side: SideChannels,
              notes: list[str]) -> tuple[BoxDetector | None, str]:
    if args.detections == "none":
        return None, "none"
    if args.detections == "recorded":
        if not side.own_recording:
            raise CompanionError(f"{args.file}: no recorded detections (/companion/perception) to replay; "
                                 "use --detections model")
        return RecordedBoxes(side.perception), "recorded"
    from companion.infer.detector import Detector, shipped_model_path

    explicit = args.model or cfg.detector.model
    if not explicit and not shipped_model_path().is_file():
        notes.append(f"no detector model ({shipped_model_path()} not found; give --model M.onnx, or "
                     "--detections recorded for our own recordings): frames report only")
        return None, "none"
    try:
        det = Detector(args.model, cfg.detector)
    except ModelError as err:
        if args.model or not cfg.detector.model or args.config is not None:
            raise
        raise ModelError(f"{err} (detector.model of the configuration stored in the recording; give --model "
                         "M.onnx, or --config FILE)") from err
    return det, f"model {det.model_path.name}"


def _agreement(name: str, a: Agreement | None, unit: str) -> str | None:
    if a is None:
        return None
    verdict = ("exact" if a.exact else f"NOT exact: {a.mismatches} differ, first at {a.first}" if a.mismatches
               else "NOT exact")
    return f"{name} {a.n} {unit} max |diff| {a.max_abs_diff:.3g} ({verdict})"


def _print_report(r: ReplayResult, s: dict[str, Any], notes: list[str]) -> None:
    st = r.stats
    print(f"{r.path}: {r.kind}, {st.frames} frames {r.resolution}, {st.duration_s:.2f} s, "
          f"{st.rate_hz:.2f} Hz (median period {st.median_period_s * 1e3:.1f} ms)")
    if st.n_gaps and st.longest_gap is not None:
        longest = st.longest_gap  # of all the gaps: only the first MAX_GAPS_LISTED are listed
        print(f"  gaps over {GAP_FACTOR:g}x the median period: {st.n_gaps} (longest {longest.gap_s:.3f} s "
              f"at {longest.at_s:.2f} s)")
    else:
        print("  no gaps")
    if r.unpaired is not None and any(r.unpaired):
        print(f"  unpaired images dropped: colour {r.unpaired[0]}, depth {r.unpaired[1]}")
    for note in notes:
        print(f"  {note}")
    if r.results:
        n = len(r.results)
        print(f"  detections ({r.detections}): {s['frames_with_detections']}/{n} frames "
              f"({100.0 * s['detection_rate']:.1f} %), NED observations {s['frames_with_observation']}, "
              f"mean inference {s['mean_infer_ms']:.1f} ms")
        print(f"  vehicle states: {r.vehicle_source['kind']} ({r.vehicle_source['n']})")
        e = s["final_estimate"]
        if e is not None:
            n_, e_, d_ = e["p_ned_m"]
            conf = "confident" if e["confident"] else "not confident"
            print(f"  final estimate: N {n_:.3f} E {e_:.3f} D {d_:.3f} m, yaw {e['yaw_deg']:.1f} deg "
                  f"({conf}, {e['n_observations']} observations)")
        else:
            print("  final estimate: none")
        if r.ticks:
            print(f"  guidance replayed: {len(r.ticks)} ticks, final state {r.ticks[-1].state}")
        parts = [p for p in (_agreement("estimates", r.reproduced["estimates"], "frames"),
                             _agreement("setpoints", r.reproduced["setpoints"], "ticks")) if p]
        if parts:
            print("  reproduced: " + "; ".join(parts))
    for note in r.notes:
        print(f"  {note}")
    print(f"  replay: {r.replay_fps:.1f} frames/s ({st.frames} frames in {r.wall_s:.2f} s)")
    if r.annotated is not None:
        print(f"  annotated: {r.annotated}")


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    cfg = load_config(args.config)
    if args.frames is not None and args.frames < 1:
        raise CompanionError(f"--frames: expected a positive count, got {args.frames}")
    # every output checked before any work: nothing is written when one of them cannot be
    outs: list[tuple[str, Path]] = []
    if args.out:
        outs.append(("--out", check_output_file(args.out, force=args.force, inputs=(path,), atomic=True)))
    if args.json:
        outs.append(("--json", check_output_file(args.json, inputs=(path,), atomic=True)))
    dirs: list[tuple[str, Path]] = []
    if args.report:
        check_output_dir(args.report)
        outs.extend(("--report", Path(args.report) / name) for name in REPORT_FILES)
        dirs.append(("--report", Path(args.report)))
    check_distinct_outputs(outs, dirs)
    if args.report:
        try:
            import matplotlib  # noqa: F401
        except ImportError as err:
            raise CompanionError("--report needs matplotlib: pip install 'companion[plot]'") from err
    src = open_recording(path, cfg.camera)  # says what is wrong with a file that is no recording
    notes: list[str] = []
    side = SideChannels()
    if isinstance(src, McapSource):
        _check_images(path)
        side = read_side_channels(path, cfg)
        if args.config is None:
            stored = recorded_config(side)
            if stored is not None:
                cfg = stored
                notes.append("configuration: the one stored in the recording")
    detector, what = _detector(args, cfg, side, notes)
    total = frame_count_hint(path, cfg) if isinstance(src, McapSource) else None
    if args.frames is not None:
        total = min(total, args.frames) if total is not None else args.frames
    progress = _Progress(total)
    try:
        result = replay(path, cfg, detector, side=side, detections=what, out=args.out, progress=progress,
                        max_frames=args.frames)
    finally:
        progress.done()
    s = summary(result)
    s["notes"] = notes + s["notes"]
    _print_report(result, s, notes)
    if args.json:  # atomic: a full disk is one error line, and an older summary stays as it was
        write_text_atomic(args.json, json_text(s, indent=2) + "\n")
    if args.report:
        files = write_report(result, args.report, s)
        print(f"  report: {len(files)} files in {args.report}")
    t = result.truncated
    if t is not None:
        print(f"companion: warning: {path}: truncated at byte {t.valid_bytes} of {t.size_bytes} "
              f"({t.reason}); {result.stats.frames} frames read", file=sys.stderr)
        return 1
    return 0
