"""Perception over rendered frames: which of a frame's boxes the tracker gets."""

from __future__ import annotations

import dataclasses

import pytest

from companion.config import Config
from companion.domain import OrientedBox, RGBDFrame, VehicleState
from companion.geometry import R_BODY_CAM_DOWN, camera_pose_ned, quat_from_euler
from companion.pipeline import Perception
from companion.sim.oracle import OracleDetector, PoseLog
from companion.sim.render import ConductorGeom, Renderer, SceneSpec, SleeveGeom

A = SleeveGeom((0.0, 0.0, -10.0), 0.0)
B = SleeveGeom((0.0, 0.6, -10.0), 0.0)  # a second sleeve on the neighbouring sub-conductor of a bundle
P_VEHICLE = (0.0, 0.3, -13.0)
Q_VEHICLE = quat_from_euler(0.0, 0.0, 0.0)


class ScriptedScores:
    """The true boxes of A and B (projected from the scene); A alone first, then B outscoring A."""

    def __init__(self, boxes: list[OrientedBox], a_alone_frames: int) -> None:
        self.box_a, self.box_b = boxes
        self.a_alone_frames = a_alone_frames
        self.calls = 0

    def detect(self, frame: RGBDFrame) -> list[OrientedBox]:
        self.calls += 1
        a = dataclasses.replace(self.box_a, score=0.8)
        if self.calls <= self.a_alone_frames:
            return [a]
        return [a, dataclasses.replace(self.box_b, score=0.9)]


def test_a_higher_scoring_second_sleeve_does_not_take_the_tracker_from_the_tracked_one() -> None:
    scene = SceneSpec((A, B), (ConductorGeom(A.p_ned_m, 0.0), ConductorGeom(B.p_ned_m, 0.0)), seed=3)
    renderer = Renderer(scene, seed=3)
    R, o = camera_pose_ned(P_VEHICLE, Q_VEHICLE, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0))
    frames = [renderer.render(R, o, t_ns=0, seq=k).frame for k in range(2)]
    poses = PoseLog(lambda: (P_VEHICLE, Q_VEHICLE))
    poses()
    boxes = OracleDetector(scene, poses, R_BODY_CAM_DOWN, (0.0, 0.0, 0.0)).detect(frames[0])
    assert len(boxes) == 2
    cfg = Config()
    detector = ScriptedScores(boxes, a_alone_frames=10)
    perception = Perception(cfg, detector)
    n = 10 + 2 * cfg.localization.tracker_reset_after_rejects
    res = None
    for k in range(n):
        t_ns = k * 33_000_000
        frame = dataclasses.replace(frames[k % 2], t_ns=t_ns, seq=k)
        res = perception.process(frame, VehicleState(t_ns, P_VEHICLE, (0.0, 0.0, 0.0), Q_VEHICLE))
        if k >= 10:  # both in view, B first by score: the observation is still A's
            assert res.observation is not None and res.observation.p_ned_m[1] == pytest.approx(0.0, abs=0.1)
            assert res.accepted
    assert res is not None and res.estimate is not None and res.estimate.confident
    assert res.estimate.p_ned_m[1] == pytest.approx(0.0, abs=0.05)
    assert res.estimate.n_observations == n
