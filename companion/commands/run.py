"""``companion run [--config FILE] [--record OUT.mcap]``: the onboard daemon (systemd Type=notify)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
from pathlib import Path
from typing import Any

from companion.config import DEFAULT_CONFIG_PATH, Config, load_config
from companion.errors import CameraError, RecordingError

log = logging.getLogger("companion.run")


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="run the onboard daemon")
    p.add_argument("--config", default=None,
                   help=f"configuration file (default: {DEFAULT_CONFIG_PATH} if it exists, else built-in)")
    p.add_argument("--record", default=None, metavar="OUT.mcap", help="record the flight to an MCAP file")
    p.add_argument("--force", action="store_true", help="overwrite the --record file if it exists")
    p.set_defaults(func=_run)


def resolve_config(path: str | None) -> Config:
    if path is not None:
        return load_config(path)
    if DEFAULT_CONFIG_PATH.exists():
        return load_config(DEFAULT_CONFIG_PATH)
    log.info("no %s: using the built-in defaults", DEFAULT_CONFIG_PATH)
    return Config()


def _run(args: argparse.Namespace) -> int:
    import faulthandler

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID`: every thread's stack to stderr
    cfg = resolve_config(args.config)
    if args.record is not None:
        from companion.outputs import check_output_file

        check_output_file(args.record, force=args.force, inputs=(cfg.camera.path,), atomic=True)
    if args.log_level is None:
        logging.getLogger().setLevel(getattr(logging, cfg.log_level.upper()))
    return _run_to_the_end(run_daemon(cfg, args.record))


# After the daemon has shut down (hand-back sent, recording closed), worker threads get this long to finish;
# a thread stuck in a driver or the runtime must not keep the process past systemd's TimeoutStopSec.
EXECUTOR_GRACE_S = 2.0


def _run_to_the_end(main_coro: Any) -> int:
    """``asyncio.run``, except that a worker thread stuck in a blocking call (librealsense, onnxruntime) does
    not hold the exit: everything of ours is done by then, so the process ends with ``os._exit``."""
    import concurrent.futures
    import os
    import sys
    import threading
    import time

    loop = asyncio.new_event_loop()
    executor = concurrent.futures.ThreadPoolExecutor(thread_name_prefix="companion-worker")
    loop.set_default_executor(executor)
    failure: BaseException | None = None
    status = 1
    try:
        status = int(loop.run_until_complete(main_coro))
    except BaseException as err:  # reported below, after the worker threads had their chance to finish
        failure = err
    finally:
        try:  # as asyncio.run does: cancel what is left, close async generators
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            loop.close()
            executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + EXECUTOR_GRACE_S
    workers = [t for t in threading.enumerate() if t.name.startswith("companion-worker")]
    for t in workers:
        t.join(max(0.0, deadline - time.monotonic()))
    stuck = [t.name for t in workers if t.is_alive()]
    if stuck:
        log.error("a worker thread is stuck (%s): exiting without waiting for it", ", ".join(stuck))
        if failure is not None:  # what the CLI would have printed, since it will not get the chance
            from companion.errors import CompanionError

            if isinstance(failure, CompanionError):
                print(f"companion: error: {failure}", file=sys.stderr)
                status = 2
            else:
                import traceback

                traceback.print_exception(failure)
                status = 1
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    if failure is not None:
        raise failure
    return status


def make_source_factory(cfg: Config, link: Any) -> Any:
    """The camera source per ``camera.source``; the synthetic camera renders its scenario's scene from the pose
    the vehicle reports over MAVLink (the scenario's start pose until one arrives)."""
    from companion.camera.base import PacedRecording, PlayedFlag, open_source

    if cfg.camera.source in ("mcap", "bag"):
        # at the recording's pace, and once: the daemon restarts a camera that ended, and a recording
        # started again (its frames stamped on arrival) would look live; ended, frames go stale, guidance holds
        flag = PlayedFlag()

        def recording() -> Any:
            if flag.ended:
                raise CameraError(f"{cfg.camera.path}: the recording has ended (it plays once)")
            if flag.played:  # the camera task restarted: a gap in the recording longer than the frame timeout
                at_s = ((flag.last_t_ns or 0) - (flag.first_t_ns or 0)) / 1e9
                raise CameraError(f"{cfg.camera.path}: playback stopped {at_s:.1f} s into the recording (no "
                                  f"frame within camera.frame_timeout_s {cfg.camera.frame_timeout_s:g} s: a gap "
                                  "in it); a recording plays once, not resumed: set camera.frame_timeout_s above "
                                  "its longest gap to play through")
            return PacedRecording(open_source(cfg.camera), flag=flag)

        return recording
    if cfg.camera.source != "synthetic":
        return lambda: open_source(cfg.camera)
    log.warning("camera: synthetic: frames are rendered from the scenario %s, not seen (a bench set-up)",
                cfg.camera.scenario)

    from companion.camera.synthetic import SyntheticSource, intrinsics_from_config
    from companion.sim.camera_faults import stalling_factory
    from companion.sim.render import Renderer, SceneSpec
    from companion.sim.scenario import load_scenario

    run = load_scenario(cfg.camera.scenario).runs[0]
    renderer = Renderer(SceneSpec.from_run(run), intrinsics=intrinsics_from_config(cfg.camera), seed=run.seed)
    start_p = run.start.position_ned_m
    from companion.geometry import quat_from_euler

    start_q = quat_from_euler(0.0, 0.0, math.radians(run.start.yaw_deg))

    def pose() -> Any:
        v = link.vehicle_state_latest()
        return (start_p, start_q) if v is None else (v.p_ned_m, v.q_ned_frd)

    def factory() -> Any:
        return SyntheticSource.from_config(cfg.camera, pose_provider=pose, renderer=renderer)

    if run.camera_stall_after_s is not None:  # the scenario's camera fault injection
        return stalling_factory(factory, run.camera_stall_after_s, run.camera_stall_duration_s)
    return factory


async def run_daemon(cfg: Config, record: str | None) -> int:
    from companion.daemon import Daemon
    from companion.infer.detector import Detector
    from companion.mavlink.link import MavLink
    from companion.pipeline import Perception
    from companion.recorder import FlightRecorder
    from companion.systemd import Notifier

    notifier = Notifier()
    detector = Detector(cfg.detector.model, cfg.detector)  # ModelError: one line, exit 2
    link = MavLink(cfg.mavlink)
    recorder = FlightRecorder(record, cfg) if record else None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    # SIGABRT is systemd's WatchdogSignal: shut down as for SIGTERM (hand-back included) before its SIGKILL;
    # SIGHUP: a dropped SSH session of a daemon started by hand (it killed it with no hand-back, no recording)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGABRT, signal.SIGHUP):
        if sig is signal.SIGHUP and signal.getsignal(sig) is signal.SIG_IGN:
            continue  # started under nohup: a hang-up is to be ignored, as asked
        loop.add_signal_handler(sig, stop.set)
    status = 1
    daemon: Any = None
    try:
        async with link:
            daemon = Daemon(cfg, source_factory=make_source_factory(cfg, link), link=link,
                            perception=Perception(cfg, detector), notifier=notifier, recorder=recorder,
                            stamp_on_arrival=cfg.camera.source in ("mcap", "bag"))  # recording clocks

            async def announce_ready() -> None:
                await daemon.ready.wait()  # camera delivering, model loaded, link open
                for _ in range(100):  # up to 10 s for the autopilot's heartbeat
                    if link.autopilot_status() is not None:
                        break
                    await asyncio.sleep(0.1)
                ap = "autopilot seen" if link.autopilot_status() is not None else "no autopilot heartbeat yet"
                notifier.ready(f"ready ({ap}); approach IDLE")
                log.info("ready: camera %s, model loaded, link %s (%s)", cfg.camera.source, cfg.mavlink.url, ap)

            async with asyncio.TaskGroup() as tg:
                ready_task = tg.create_task(announce_ready())
                status = await daemon.run(stop)
                ready_task.cancel()
    finally:
        if recorder is not None:
            if daemon is not None and daemon.stats.ticks > 0:  # it ran (a dead camera's flight included)
                try:
                    path = recorder.close()
                    log.info("recording written to %s", Path(path))
                except RecordingError as err:  # a write failed in flight (disk full): the .partial keeps the rest
                    log.error("recording not finished: %s", err)
            else:  # start-up failed: leave whatever was at that path alone
                recorder.abort()
                log.info("nothing recorded (the daemon did not start)")
        notifier.close()
    log.info("stopped")
    return status
