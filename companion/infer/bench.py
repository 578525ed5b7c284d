"""Latency measurement of detector models with onnxruntime, interleaved so all see the same load."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import DetectorConfig
from companion.infer.decode import preprocess
from companion.infer.detector import Detector

__all__ = ["SPIN_CHOICES", "bench_models", "spin_settings"]

SPIN_CHOICES = ("off", "on", "both")


def spin_settings(choice: str) -> list[bool]:
    """The ``detector.spin_wait`` values a ``--spin-wait off|on|both`` option stands for."""
    return {"off": [False], "on": [True], "both": [False, True]}[choice]


def bench_models(
    models: Sequence[Path],
    runs: int = 100,
    warmup: int = 10,
    threads: int = 2,
    full: bool = False,
    frame_wh: tuple[int, int] = (848, 480),
    seed: int = 0,
    spin_wait: bool | Sequence[bool] = False,
    block: int = 10,
    block_warmup: int = 2,
) -> list[dict[str, Any]]:
    """Median latency of each model; ``spin_wait`` (one value, or one per model) is the onnxruntime
    intra-op spinning setting (``detector.spin_wait``), so both settings can be timed in one run.

    Models take turns in blocks of ``block`` runs (the first ``block_warmup`` of each block not counted),
    round-robin until each has ``runs``, so a drifting machine load falls on all of them alike. Blocks, and
    separate phases per spinning setting, because a session that spins keeps its pool threads busy for a
    while after its own run: interleaved run by run, it would slow whichever model runs next."""
    spins = [bool(spin_wait)] * len(models) if isinstance(spin_wait, bool) else [bool(v) for v in spin_wait]
    if len(spins) != len(models):
        raise ValueError(f"spin_wait: {len(spins)} values for {len(models)} models")
    if block < 1 or not 0 <= block_warmup < block:
        raise ValueError(f"block {block}, block_warmup {block_warmup}: need block > block_warmup >= 0")
    dets = []
    for m, spin in zip(models, spins, strict=True):
        nc = _num_classes(m)
        dets.append(Detector(m, DetectorConfig(threads=threads, num_classes=nc, spin_wait=spin)))
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (frame_wh[1], frame_wh[0], 3), dtype=np.uint8)
    inputs = [preprocess(img, d.input_size[0], d.input_size[1])[0] for d in dets]
    times: list[list[float]] = [[] for _ in dets]

    def once(i: int) -> float:
        t0 = time.perf_counter()
        if full:
            dets[i].detect_image(img)
        else:
            dets[i].raw(inputs[i])
        return time.perf_counter() - t0

    for phase in sorted(set(spins)):
        idx = [i for i, s in enumerate(spins) if s == phase]
        for i in idx:
            for _ in range(warmup):
                once(i)
        while any(len(times[i]) < runs for i in idx):
            for i in idx:
                for k in range(block):
                    dt = once(i)
                    if k >= block_warmup and len(times[i]) < runs:
                        times[i].append(dt)
    out = []
    for m, d, ts, spin in zip(models, dets, times, spins, strict=True):
        a = np.asarray(ts) * 1e3
        out.append(
            {
                "model": str(m),
                "median_ms": float(np.median(a)),
                "p90_ms": float(np.percentile(a, 90)),
                "mean_ms": float(a.mean()),
                "runs": len(a),
                "threads": threads,
                "spin_wait": spin,
                "input_w": d.input_size[0],
                "input_h": d.input_size[1],
                "size_mb": Path(m).stat().st_size / 1e6,
                "provider": d.provider,
                "what": "detect_image" if full else "network",
            }
        )
    return out


def _num_classes(path: Path) -> int:
    """Class count from the output shape (rows - 5), so any YOLOv8-OBB model can be timed."""
    import onnxruntime as ort

    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rows = s.get_outputs()[0].shape[1]
    return int(rows) - 5 if isinstance(rows, int) and rows > 5 else 1
