"""``companion record OUT.mcap``: record RGB-D frames from any source (synthetic, MCAP, RealSense) to MCAP.

Stops after ``--frames`` N written frames, ``--duration`` S seconds of recording time (frame stamps), at
the end of a recording, or on Ctrl-C (or SIGTERM, SIGHUP); the file is complete in every case (written to
OUT.partial, renamed on close). The synthetic camera standalone hovers at the start pose of the scenario's
first run; it renders as fast as it can when a limit is given, in real time otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import signal
import time
from contextlib import aclosing
from pathlib import Path
from typing import Any

from companion.camera.base import SOURCE_KINDS, open_source
from companion.camera.mcap_writer import FrameTopics, McapWriter
from companion.config import load_config
from companion.errors import CompanionError, ConfigError, RecordingError
from companion.outputs import check_output_file


def register(sub: Any) -> None:
    p = sub.add_parser("record", help="record RGB-D frames from a camera source to an MCAP file")
    p.add_argument("out", metavar="OUT.mcap", help="the MCAP file to write")
    p.add_argument("--config", default=None, help="configuration file (camera and record sections)")
    p.add_argument("--source", choices=SOURCE_KINDS, default=None,
                   help="frame source (default: camera.source)")
    p.add_argument("--path", default=None, help="recording to read for --source mcap / bag")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames written")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds of recording time")
    p.add_argument("--compress", choices=("png", "jpeg"), default=None,
                   help="colour as CompressedImage (default: png if record.compress_color, else raw rgb8)")
    p.add_argument("--depth-encoding", choices=("auto", "32FC1", "16UC1"), default="auto",
                   help="depth encoding (auto: 16UC1 mm for RealSense sources, 32FC1 metres otherwise)")
    p.add_argument("--sway", type=float, default=0.0, metavar="M",
                   help="synthetic source: slow horizontal circle of this radius, m")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    cam = cfg.camera
    if args.source is not None:
        cam = dataclasses.replace(cam, source=args.source)
    if args.path is not None:
        cam = dataclasses.replace(cam, path=args.path)
    if cam.source in ("mcap", "bag") and not cam.path:
        raise ConfigError(f"--path is required for --source {cam.source} (or set camera.path)")
    if args.frames is not None and args.frames <= 0:
        raise ConfigError(f"--frames: expected a positive number, got {args.frames}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: expected a positive number of seconds, got {args.duration}")
    if not (math.isfinite(args.sway) and args.sway >= 0):
        raise ConfigError(f"--sway: expected a finite radius >= 0 m, got {args.sway}")
    out = Path(args.out)
    check_output_file(out, force=args.force, atomic=True, inputs=(cam.path,))
    compress = args.compress or ("png" if cfg.record.compress_color else None)
    depth_enc = args.depth_encoding
    if depth_enc == "auto":
        depth_enc = "16UC1" if cam.source in ("realsense", "bag") else "32FC1"
    limited = args.frames is not None or args.duration is not None
    if cam.source == "synthetic":
        from companion.camera.synthetic import SyntheticSource

        src: Any = SyntheticSource.from_config(cam, paced=not limited, sway_m=args.sway)
    else:
        src = open_source(cam, paced=not limited)
    t_wall = time.monotonic()
    n, first_t, last_t, shape = asyncio.run(_record(
        src, out, FrameTopics.from_config(cam), frames=args.frames, duration_s=args.duration,
        decimation=cfg.record.frame_decimation, compress=compress, depth_encoding=depth_enc,
        meta={"source": cam.source, "path": cam.path or "", "scenario": cam.scenario}))
    span = (last_t - first_t) * 1e-9 if n else 0.0
    size = out.stat().st_size if out.exists() else 0
    print(f"{out}: {n} frames {shape}, {span:.2f} s of recording, {size / 1e6:.2f} MB, "
          f"written in {time.monotonic() - t_wall:.1f} s")
    return 0


async def _record(src: Any, out: Path, topics: FrameTopics, *, frames: int | None, duration_s: float | None,
                  decimation: int, compress: str | None, depth_encoding: str,
                  meta: dict[str, str]) -> tuple[int, int, int, str]:
    n = 0
    first_t = last_t = 0
    shape = "-"
    writer: McapWriter | None = None
    # a kill (SIGTERM) or a dropped SSH session (SIGHUP) ends the recording as Ctrl-C does: complete file
    loop, task = asyncio.get_running_loop(), asyncio.current_task()
    # (a SIGHUP that nohup ignores stays ignored)
    stop_signals = tuple(s for s in (signal.SIGTERM, signal.SIGHUP) if signal.getsignal(s) is not signal.SIG_IGN)
    signalled: list[str] = []

    def stop(sig: signal.Signals) -> None:
        signalled.append(sig.name)
        if task is not None:
            task.cancel()

    for sig in stop_signals:
        loop.add_signal_handler(sig, stop, sig)
    try:
        async with src:
            shape = f"{src.intrinsics.width_px}x{src.intrinsics.height_px}"
            with McapWriter(out) as writer:
                writer.add_metadata("companion.record", meta)
                k = 0
                async with aclosing(src.__aiter__()) as frames_it:
                    async for frame in frames_it:
                        if k == 0:
                            first_t = frame.t_ns
                        if duration_s is not None and frame.t_ns - first_t >= duration_s * 1e9:
                            break
                        if k % decimation == 0:
                            writer.write_frame(frame, topics, compress_color=compress,
                                               depth_encoding=depth_encoding)
                            n += 1
                            last_t = frame.t_ns
                        k += 1
                        if frames is not None and n >= frames:
                            break
    except asyncio.CancelledError:
        # Ctrl-C (asyncio.run cancels this task): the normal end of an open-ended recording. The writer
        # has finished the file on the way out; report it like any other end.
        if n == 0:
            if signalled:  # not Ctrl-C (that one asyncio.run turns into KeyboardInterrupt): say so, exit non-zero
                raise CompanionError(f"{signalled[0]} before the first frame: {out} not written") from None
            raise
    except CompanionError as err:
        # the source failed part way: the writer finished a shorter recording; the one error line says so
        if n > 0 and writer is not None and not writer.failed:
            cls = RecordingError if isinstance(err, RecordingError) else CompanionError
            raise cls(f"{err} ({out} keeps the {n} frames before it)") from err
        raise
    finally:
        for sig in stop_signals:
            loop.remove_signal_handler(sig)
    return n, first_t, last_t, shape
