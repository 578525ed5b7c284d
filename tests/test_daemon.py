"""The daemon in-process, on real loopback sockets: faults in one task end the approach safely."""

from __future__ import annotations

import asyncio
import dataclasses
import logging

from companion.camera.synthetic import SyntheticSource
from companion.config import Config
from companion.daemon import Daemon
from companion.domain import ApproachState, OrientedBox, RGBDFrame
from companion.guidance import Guidance
from companion.mavlink.gcs import GcsClient
from companion.mavlink.link import MavLink
from companion.mavlink.px4 import MainMode, MavResult
from companion.pipeline import Perception
from companion.sim.oracle import OracleDetector, PoseLog
from companion.sim.render import Renderer, SceneSpec
from companion.sim.scenario import load_scenario
from companion.sim.vehicle import VehicleEndpoint, vehicle_for_run


class CrashingDetector:
    """A detector whose every call fails, as a broken model or driver would."""

    calls = 0

    def detect(self, frame: RGBDFrame) -> list[OrientedBox]:
        self.calls += 1
        raise RuntimeError("detector blew up")


class GuidanceThatCrashes(Guidance):
    """Real guidance that raises once the approach is under way (a bug in the tick)."""

    def tick(self, tick, now_ns):  # type: ignore[no-untyped-def]
        if self.state in (ApproachState.POSITION_ADJUST, ApproachState.ALTITUDE_ADJUST):
            raise ZeroDivisionError("bug in the guidance tick")
        return super().tick(tick, now_ns)


async def _bench(cfg: Config, detector_kind: str, guidance_cls: type[Guidance] = Guidance,
                 arm_after_s: float = 1.0, run_for_s: float = 12.0) -> dict[str, object]:
    run = load_scenario("paper-table5").runs[0]
    vehicle = vehicle_for_run(run)
    ep = VehicleEndpoint(vehicle, ["udpin:127.0.0.1:0", "udpin:127.0.0.1:0"])
    await ep.start()
    link = MavLink(dataclasses.replace(cfg.mavlink, url=f"udpout:127.0.0.1:{ep.local_port(0)}"))
    scene = SceneSpec.from_run(run)
    renderer = Renderer(scene, seed=1)
    poses = PoseLog(vehicle.true_pose)
    detector = CrashingDetector() if detector_kind == "crash" else OracleDetector(
        scene, poses, __import__("numpy").asarray(cfg.camera.R_body_cam), (0.0, 0.0, 0.0))
    daemon = Daemon(cfg, source_factory=lambda: SyntheticSource(renderer, poses, fps=10.0), link=link,
                    perception=Perception(cfg, detector))
    daemon.guidance = guidance_cls(cfg.guidance)
    stop = asyncio.Event()
    out: dict[str, object] = {"daemon": daemon, "endpoint": ep, "detector": detector}

    async def operator() -> None:
        async with GcsClient(f"udpout:127.0.0.1:{ep.local_port(1)}") as gcs:
            await asyncio.sleep(arm_after_s)
            out["arm"] = (await gcs.send_approach(True)).result
            await asyncio.sleep(run_for_s)
        stop.set()

    try:
        async with link, asyncio.TaskGroup() as tg:
            tg.create_task(operator())
            out["status"] = await daemon.run(stop)
    finally:
        await ep.close()
    return out


def test_a_crashing_detector_is_restarted_and_the_approach_ends_without_an_estimate(caplog):
    cfg = Config()
    cfg = dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance, identify_timeout_s=3.0))
    with caplog.at_level(logging.ERROR, logger="companion.daemon"):
        out = asyncio.run(_bench(cfg, "crash", run_for_s=12.0))
    daemon: Daemon = out["daemon"]  # type: ignore[assignment]
    assert out["arm"] == MavResult.ACCEPTED
    assert out["status"] == 0
    assert 2 <= daemon.stats.task_crashes <= 8  # crashed, restarted with growing back-off, crashed again
    assert "perception task crashed" in caplog.text
    states = [s for _, s, _ in daemon.stats.states]
    # timed out identifying: never flew toward anything, aborted (it had OFFBOARD), handed back
    assert states[0] == "HOVER_IDENTIFY" and "ABORT" in states and states[-1] == "IDLE"
    assert "POSITION_ADJUST" not in states
    assert daemon.stats.setpoints > 0  # the stream kept going while the detector was failing


def test_a_crash_in_the_guidance_tick_stops_streaming_and_asks_px4_to_hold():
    cfg = Config()
    out = asyncio.run(_bench(cfg, "oracle", GuidanceThatCrashes, run_for_s=15.0))
    daemon: Daemon = out["daemon"]  # type: ignore[assignment]
    ep: VehicleEndpoint = out["endpoint"]  # type: ignore[assignment]
    assert out["status"] == 1
    assert daemon.stats.task_crashes == 1
    modes = [m.main_mode for m in ep.mode_log]
    assert int(MainMode.OFFBOARD) in modes
    assert modes[-1] == int(MainMode.AUTO)  # held by PX4, not left in OFFBOARD with frozen setpoints
