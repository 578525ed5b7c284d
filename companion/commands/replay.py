"""``companion replay FILE``: read a recording (MCAP, RealSense .bag/.db3) and report its frames.

The report: frame count, resolution, duration, mean rate, median frame period, gaps (frame intervals over
1.5 median periods), colour/depth images that found no partner. A truncated MCAP file is read up to the
damage; the report then says where it stopped and the command exits 1. Other bad input exits 2 (cli).
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import statistics
import sys
from collections.abc import Sequence
from contextlib import aclosing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from companion.camera.base import open_recording
from companion.camera.mcap_source import McapSource, RecordingTruncatedError
from companion.config import load_config
from companion.errors import RecordingError

GAP_FACTOR = 1.5
MAX_GAPS_LISTED = 20


@dataclass(frozen=True)
class Gap:
    at_s: float  # time of the frame before the gap, from the first frame
    gap_s: float


@dataclass(frozen=True)
class FrameStats:
    frames: int
    duration_s: float
    rate_hz: float
    median_period_s: float
    max_period_s: float
    n_gaps: int
    gaps: tuple[Gap, ...] = field(default=())


def frame_stats(t_ns: Sequence[int]) -> FrameStats:
    """Timing statistics of frame stamps (in recording order)."""
    n = len(t_ns)
    if n < 2:
        return FrameStats(n, 0.0, 0.0, 0.0, 0.0, 0)
    dts = [(b - a) * 1e-9 for a, b in itertools.pairwise(t_ns)]
    duration = (t_ns[-1] - t_ns[0]) * 1e-9
    med = statistics.median(dts)
    limit = GAP_FACTOR * med
    gaps = [Gap((t_ns[i] - t_ns[0]) * 1e-9, dt) for i, dt in enumerate(dts) if med > 0 and dt > limit]
    rate = (n - 1) / duration if duration > 0 else 0.0
    return FrameStats(n, duration, rate, med, max(dts), len(gaps), tuple(gaps[:MAX_GAPS_LISTED]))


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="read a recording (MCAP, RealSense .bag/.db3) and report its frames")
    p.add_argument("file", help="MCAP file or RealSense recording")
    p.add_argument("--config", default=None, help="configuration file (camera topics, frame timeout)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the report as JSON to OUT")
    p.set_defaults(func=run)


async def _read(src: Any) -> tuple[list[int], str, RecordingTruncatedError | None, dict[str, Any]]:
    stamps: list[int] = []
    truncated: RecordingTruncatedError | None = None
    async with src:
        k = src.intrinsics
        size = f"{k.width_px}x{k.height_px}"
        intr = {"width_px": k.width_px, "height_px": k.height_px, "fx_px": k.fx_px, "fy_px": k.fy_px,
                "cx_px": k.cx_px, "cy_px": k.cy_px, "distortion": list(k.distortion)}
        try:
            async with aclosing(src.__aiter__()) as it:
                async for frame in it:
                    stamps.append(frame.t_ns)
        except RecordingTruncatedError as err:
            truncated = err
    return stamps, size, truncated, intr


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    path = Path(args.file)
    src = open_recording(path, cfg.camera)
    try:
        stamps, size, truncated, intr = asyncio.run(_read(src))
    except RecordingTruncatedError as err:  # damaged before the first frame: nothing to report
        raise RecordingError(str(err)) from err
    st = frame_stats(stamps)
    kind = "mcap" if isinstance(src, McapSource) else "realsense"
    report: dict[str, Any] = {"file": str(path), "kind": kind, "resolution": size, "intrinsics": intr,
                              **asdict(st)}
    if isinstance(src, McapSource):
        assert src.resolved is not None
        r = src.resolved
        report["topics"] = {"color": r.color, "depth": r.depth, "info": r.info}
        report["unpaired_color"] = src.dropped_color
        report["unpaired_depth"] = src.dropped_depth
    report["truncated"] = None if truncated is None else {
        "at_byte": truncated.valid_bytes, "size_bytes": truncated.size_bytes, "reason": truncated.reason}
    print(f"{path}: {kind}, {st.frames} frames {size}, {st.duration_s:.2f} s, {st.rate_hz:.2f} Hz "
          f"(median period {st.median_period_s * 1e3:.1f} ms)")
    if st.n_gaps:
        longest = max(st.gaps, key=lambda g: g.gap_s)
        print(f"  gaps over {GAP_FACTOR:g}x the median period: {st.n_gaps} (longest {longest.gap_s:.3f} s "
              f"at {longest.at_s:.2f} s)")
    else:
        print("  no gaps")
    if isinstance(src, McapSource) and (src.dropped_color or src.dropped_depth):
        print(f"  unpaired images dropped: colour {src.dropped_color}, depth {src.dropped_depth}")
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        except OSError as err:
            raise RecordingError(f"{args.json}: cannot write: {err.strerror or err}") from err
    if truncated is not None:
        print(f"companion: warning: {path}: truncated at byte {truncated.valid_bytes} of "
              f"{truncated.size_bytes} ({truncated.reason}); {st.frames} frames read", file=sys.stderr)
        return 1
    return 0
