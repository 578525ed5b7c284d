"""Daemon benchmarks (issue 7): frame-to-setpoint latency, setpoint jitter with inference running, resident
memory of ``companion run`` over time on the synthetic camera, and replay speed.

    python bench/bench_daemon.py [--minutes 10] [--detector model|oracle]

1. In-process closed loop (paper-table5 run 1, the same code as ``companion sim``): frame-to-setpoint latency
   p50/p99 (frame capture -> the first setpoint streamed after its perception result), setpoint jitter p99
   (|interval - 50 ms|), detector frame rate; the run is recorded.
2. ``companion replay`` of that recording: frames per second.
3. ``companion vehicle-sim`` + ``companion run`` as processes for ``--minutes``: the approach is armed, docks
   and holds; RSS of the daemon sampled every 10 s (first sample after 30 s of warm-up, last, and the slope).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from companion.config import Config
from companion.mavlink.gcs import GcsClient
from companion.replay import replay, summary
from companion.sim.closed_loop import run_scenario
from companion.sim.scenario import load_scenario


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(threads: int | None, rate_hz: float | None = None) -> Config:
    cfg = Config()
    if threads is not None:
        cfg = replace(cfg, detector=replace(cfg.detector, threads=threads))
    if rate_hz is not None:
        cfg = replace(cfg, guidance=replace(cfg.guidance, rate_hz=rate_hz))
    return cfg


def closed_loop(detector: str, record: Path, threads: int | None, rate_hz: float | None) -> None:
    cfg = _config(threads, rate_hz)
    det: object = detector
    if detector == "model":
        from companion.infer.detector import Detector

        det = Detector(None, cfg.detector)
    res = asyncio.run(run_scenario(load_scenario("paper-table5"), cfg, det, str(record), only=["table5-1"]))
    r = res.runs[0]
    print(f"closed loop ({detector}, {cfg.detector.threads} onnxruntime thread(s), "
          f"{cfg.guidance.rate_hz:g} Hz tick): success {r.success}, detector {r.detector_fps:.1f} fps "
          f"(mean inference {r.mean_infer_ms:.1f} ms), setpoints {r.setpoint_rate_hz:.2f} Hz, "
          f"setpoint jitter p99 {r.setpoint_jitter_p99_ms:.1f} ms, "
          f"frame-to-setpoint p50 {r.frame_to_setpoint_ms_p50:.0f} ms p99 {r.frame_to_setpoint_ms_p99:.0f} ms "
          f"(from the render instant: p50 {r.capture_to_setpoint_ms_p50:.0f} ms p99 "
          f"{r.capture_to_setpoint_ms_p99:.0f} ms)")


def replay_speed(record: Path, detector: str, threads: int | None) -> None:
    cfg = _config(threads)
    if detector == "model":
        from companion.infer.detector import Detector

        det: object = Detector(None, cfg.detector)
        result = replay(record, cfg, det)  # type: ignore[arg-type]
    else:
        result = replay(record, cfg, None, detections="recorded")
    s = summary(result)
    print(f"replay ({'model' if detector == 'model' else 'recorded detections'}): {s['frames']} frames at "
          f"{s['replay_fps']:.1f} frames/s")


async def _arm(url: str) -> int | None:
    async with GcsClient(url) as gcs:
        await gcs.wait_companion(30.0)
        out = await gcs.send_approach(True, retries=5)
        return out.result


def memory(minutes: float, tmp: Path, model: str | None) -> None:
    p1, p2 = _free_port(), _free_port()
    env = dict(os.environ)
    vs = subprocess.Popen([sys.executable, "-m", "companion", "vehicle-sim", "--mavlink", f"udpin:127.0.0.1:{p1}",
                           "--mavlink", f"udpin:127.0.0.1:{p2}"], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    cfg = tmp / "bench.yaml"
    doc: dict[str, object] = {"camera": {"source": "synthetic", "scenario": "paper-table5"},
                              "mavlink": {"url": f"udpout:127.0.0.1:{p1}"}}
    if model:
        doc["detector"] = {"model": model}
    cfg.write_text(yaml.safe_dump(doc))
    log = (tmp / "daemon.log").open("wb")
    d = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)], env=env, stdout=log,
                         stderr=subprocess.STDOUT)
    try:
        time.sleep(8.0)
        print(f"arm: result {asyncio.run(_arm(f'udpout:127.0.0.1:{p2}'))}")
        t0 = time.monotonic()
        samples: list[tuple[float, float]] = []
        while time.monotonic() - t0 < minutes * 60.0:
            time.sleep(10.0)
            if d.poll() is not None:
                raise SystemExit(f"daemon exited with {d.returncode}; see {tmp / 'daemon.log'}")
            samples.append((time.monotonic() - t0, _rss_mb(d.pid)))
        warm = [s for s in samples if s[0] >= 30.0] or samples
        t = np.array([s[0] for s in warm])
        m = np.array([s[1] for s in warm])
        slope = float(np.polyfit(t / 60.0, m, 1)[0]) if len(warm) > 2 else float("nan")
        print(f"companion run RSS over {minutes:g} min: {m[0]:.1f} MB after 30 s, {m[-1]:.1f} MB at the end, "
              f"max {m.max():.1f} MB, trend {slope:+.2f} MB/min")
    finally:
        for p in (d, vs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        stats = [ln for ln in (tmp / "daemon.log").read_text().splitlines() if "stats:" in ln]
        if stats:
            print("last daemon stats line:", stats[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--detector", choices=("model", "oracle"), default="model")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--memory-only", action="store_true")
    ap.add_argument("--threads", type=int, default=None,
                    help="onnxruntime threads of the detector (default: the configuration's)")
    ap.add_argument("--rate-hz", type=float, default=None,
                    help="guidance tick / setpoint rate (default: the configuration's)")
    ap.add_argument("--model", default=None, help="ONNX model for the memory run (default: the shipped one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rec = tmp / "run.mcap"
        if not args.memory_only:
            closed_loop(args.detector, rec, args.threads, args.rate_hz)
            replay_speed(rec, args.detector, args.threads)
        if not args.skip_memory:
            memory(args.minutes, tmp, args.model)


if __name__ == "__main__":
    main()
