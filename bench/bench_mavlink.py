"""MAVLink link benchmark: setpoint jitter under frame-processing load, and receive decode rate.

    /work/venv/bin/python bench/bench_mavlink.py [--seconds 10] [--work-ms 50]

1. Jitter. A ``MavLink`` streams setpoints at ``guidance.rate_hz`` (default 50 Hz; ``--rate-hz``), in an
   absolute-deadline loop as the guidance task does,
   to a ``VehicleEndpoint`` running in a second thread with its own event loop (standing in for PX4; its 50 Hz
   telemetry is decoded by the link meanwhile). In the link's loop a frame task runs ~``work_ms`` of
   numpy/cv2 work per frame through ``asyncio.to_thread``, back to back. Reported: p50/p99/max of
   |interval - period| between consecutive sends (sender clock) and between arrivals at the vehicle.
2. Decode rate. Pre-encoded LOCAL_POSITION_NED / ATTITUDE_QUATERNION / HEARTBEAT datagrams go through the
   link's receive path (decode + handling, no socket), then the same over real loopback UDP from a sender
   thread. Reported: messages per second.

Targets: p99 jitter <= 10 ms; >= 1000 messages/s decoded.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import statistics
import sys
import threading
import time

import cv2
import numpy as np

from companion.config import Config
from companion.domain import Setpoint
from companion.mavlink import MavLink
from companion.mavlink.codec import Codec
from companion.sim.vehicle import KinematicVehicle, VehicleEndpoint

RATE_HZ = Config().guidance.rate_hz


def frame_work(work_ms: float, img: np.ndarray) -> float:
    """Roughly ``work_ms`` of the kind of work a frame costs (filters, arithmetic, reductions)."""
    t_end = time.perf_counter() + work_ms / 1000.0
    acc = 0.0
    while time.perf_counter() < t_end:
        blur = cv2.GaussianBlur(img, (7, 7), 1.5)
        d = blur.astype(np.float32) * 0.001
        acc += float(np.median(d[::4, ::4])) + float(np.linalg.norm(d[:64, :64]))
    return acc


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))]


class VehicleThread(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.port = 0
        self.arrivals_ns: list[int] = []
        self.ep: VehicleEndpoint | None = None

    def run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        ep = VehicleEndpoint(KinematicVehicle((0.0, 0.0, -10.0), 0.0), "udpin:127.0.0.1:0")
        self.ep = ep
        orig = ep._on_setpoint

        def record(msg: object) -> None:
            self.arrivals_ns.append(time.monotonic_ns())
            orig(msg)

        ep._on_setpoint = record  # type: ignore[method-assign]
        async with ep:
            self.port = ep.local_port()
            self.ready.set()
            while not self.stop.is_set():
                await asyncio.sleep(0.05)


async def jitter(seconds: float, work_ms: float, rate_hz: float = RATE_HZ) -> dict[str, float]:
    veh = VehicleThread()
    veh.start()
    veh.ready.wait(5.0)
    img = (np.random.default_rng(0).random((480, 848)) * 255).astype(np.uint8)
    frames = 0
    sends_ns: list[int] = []
    async with MavLink.from_url(f"udpout:127.0.0.1:{veh.port}") as link:
        stop = asyncio.Event()

        async def frame_task() -> None:
            nonlocal frames
            while not stop.is_set():
                await asyncio.to_thread(frame_work, work_ms, img)
                frames += 1

        async def setpoint_task() -> None:
            loop = asyncio.get_running_loop()
            period = 1.0 / rate_hz
            nxt = loop.time()
            end = nxt + seconds
            while nxt < end:
                await link.send_setpoint(Setpoint(0, (0.0, 0.0, -10.0), 0.0))
                sends_ns.append(time.monotonic_ns())
                nxt += period
                await asyncio.sleep(max(0.0, nxt - loop.time()))
            stop.set()

        async with asyncio.TaskGroup() as tg:
            tg.create_task(frame_task())
            tg.create_task(setpoint_task())
        telemetry = len(link._history)
        decoded = link.decode_stats["frames"]
    veh.stop.set()
    veh.join(2.0)
    period_ms = 1000.0 / rate_hz

    def errs(ts: list[int]) -> list[float]:
        return [abs((b - a) / 1e6 - period_ms) for a, b in itertools.pairwise(ts)]

    e_send, e_recv = errs(sends_ns), errs(veh.arrivals_ns[1:])
    return {"setpoints": len(sends_ns), "frames": frames, "frame_work_ms": work_ms,
            "telemetry_states": telemetry, "telemetry_frames_decoded": decoded,
            "send_p50_ms": pct(e_send, 50), "send_p99_ms": pct(e_send, 99), "send_max_ms": max(e_send),
            "recv_p50_ms": pct(e_recv, 50), "recv_p99_ms": pct(e_recv, 99), "recv_max_ms": max(e_recv),
            "recv_mean_interval_ms": statistics.mean((b - a) / 1e6
                                                     for a, b in itertools.pairwise(veh.arrivals_ns[1:]))}


def telemetry_datagrams(n: int) -> list[bytes]:
    c = Codec(1, 1)
    out = []
    for i in range(n):
        k = i % 5
        if k in (0, 2):
            out.append(c.local_position_ned(i, (0.01 * i, 1.0, -10.0), (0.1, 0.0, 0.0)))
        elif k in (1, 3):
            out.append(c.attitude_quaternion(i, (1.0, 0.0, 0.0, 0.0)))
        else:
            out.append(c.heartbeat(2, 12, 129, 3 << 16, 4))
    return out


async def decode_rate(n: int) -> dict[str, float]:
    data = telemetry_datagrams(n)
    async with MavLink.from_url("udpin:127.0.0.1:0") as link:
        port = link._ports[0]
        t0 = time.perf_counter()
        for d in data:
            port._datagram(d, ("127.0.0.1", 1))
        in_process = n / (time.perf_counter() - t0)

        before = link.decode_stats["frames"]
        done = threading.Event()

        def sender() -> None:
            import socket
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.connect(("127.0.0.1", link.local_port()))
                for i, d in enumerate(data):
                    s.send(d)
                    if i % 50 == 49:
                        time.sleep(0.002)  # stay inside the receive buffer
            done.set()

        t0 = time.perf_counter()
        th = threading.Thread(target=sender)
        th.start()
        while not done.is_set():
            await asyncio.sleep(0.001)
        await asyncio.sleep(0.05)
        got = link.decode_stats["frames"] - before
        udp_rate = got / (time.perf_counter() - t0 - 0.05)
        th.join()
    return {"in_process_msgs_per_s": in_process, "udp_msgs_received": got, "udp_msgs_sent": n,
            "udp_msgs_per_s": udp_rate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--work-ms", type=float, default=50.0)
    ap.add_argument("--rate-hz", type=float, default=RATE_HZ, help="setpoint rate (default guidance.rate_hz)")
    ap.add_argument("--messages", type=int, default=20000)
    ap.add_argument("--switch-interval-ms", type=float, default=None,
                    help="sys.setswitchinterval for this run (Python default 5 ms): how long a worker thread "
                         "running Python code may keep the event loop waiting for the GIL")
    args = ap.parse_args()
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1000.0)
    print(f"GIL switch interval {sys.getswitchinterval() * 1000:g} ms")
    j = asyncio.run(jitter(args.seconds, args.work_ms, args.rate_hz))
    print(f"setpoint jitter at {args.rate_hz:g} Hz over {j['setpoints']} sends, {j['frames']} frames of "
          f"~{args.work_ms:g} ms work in a worker thread, "
          f"{j['telemetry_frames_decoded']} telemetry frames decoded:")
    print(f"  send interval error    p50 {j['send_p50_ms']:.2f} ms  p99 {j['send_p99_ms']:.2f} ms  "
          f"max {j['send_max_ms']:.2f} ms")
    print(f"  arrival interval error p50 {j['recv_p50_ms']:.2f} ms  p99 {j['recv_p99_ms']:.2f} ms  "
          f"max {j['recv_max_ms']:.2f} ms  (mean interval {j['recv_mean_interval_ms']:.2f} ms)")
    d = asyncio.run(decode_rate(args.messages))
    print(f"decode rate: {d['in_process_msgs_per_s']:.0f} msgs/s through the receive path "
          f"(decode + handling); {d['udp_msgs_per_s']:.0f} msgs/s over loopback UDP "
          f"({d['udp_msgs_received']}/{d['udp_msgs_sent']} received)")


if __name__ == "__main__":
    main()
