"""Simulation scenarios (DESIGN.md): a YAML file whose ``runs`` is a list of runs.

Built-in scenarios live in ``companion/data/scenarios/<name>.yaml``; ``load_scenario`` takes a name or a path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from companion.config import load_yaml, read_yaml_text
from companion.domain import Vec3
from companion.errors import ScenarioError

__all__ = ["ConductorSpec", "Run", "Scenario", "SleeveSpec", "StartSpec", "WindSpec", "builtin_scenarios",
           "load_scenario", "parse_scenario"]


@dataclass(frozen=True)
class SleeveSpec:
    position_ned_m: Vec3
    yaw_deg: float = 90.0
    length_m: float = 0.6
    diameter_m: float = 0.06

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True)
class ConductorSpec:
    diameter_m: float = 0.03
    extra_offsets_m: tuple[float, ...] = ()  # further parallel conductors, lateral offsets (m, +right of axis)


@dataclass(frozen=True)
class StartSpec:
    position_ned_m: Vec3
    yaw_deg: float = 30.0


@dataclass(frozen=True)
class WindSpec:
    mean_mps: Vec3 = (0.0, 0.0, 0.0)
    gust_mps: float = 0.0


@dataclass(frozen=True)
class EstimateErrorSpec:
    """The autopilot's state-estimate error (PX4's EKF on GNSS), as ``vehicle.KinematicVehicle`` applies it
    (``vehicle.EstimateError`` is this class): a position bias that wanders as a first-order Gauss-Markov
    process (stationary one-sigma ``horizontal_m`` on north and east, ``vertical_m`` down, correlation time
    ``tau_s``) seen through a first-order lag of ``smoothing_s`` (the EKF blends the GNSS error in over
    seconds, so the estimate is smooth in the short term: without the lag the process alone moves 5 cm in a
    second at 0.3 m / 60 s), and a constant heading error (one-sigma ``yaw_deg``), drawn from the run's
    seed. The default is no error."""

    horizontal_m: float = 0.0
    vertical_m: float = 0.0
    tau_s: float = 30.0
    yaw_deg: float = 0.0
    smoothing_s: float = 5.0


@dataclass(frozen=True)
class Run:
    name: str
    sleeve: SleeveSpec
    start: StartSpec
    conductor: ConductorSpec = field(default_factory=ConductorSpec)
    wind: WindSpec = field(default_factory=WindSpec)
    seed: int = 0
    timeout_s: float = 90.0
    ground: str = "farmland"
    camera_tilt_deg: float = 0.0  # extra pitch of the camera mount (forward tilt), for harder scenarios
    position_noise_m: float = 0.0
    camera_stall_after_s: float | None = None  # fault injection: the synthetic camera stops delivering frames
    camera_stall_duration_s: float = 5.0
    estimate_error: EstimateErrorSpec = field(default_factory=EstimateErrorSpec)
    hold_s: float = 0.0  # after docking, hold this long (the radiography job); the run must stay in HOLD


@dataclass(frozen=True)
class Scenario:
    name: str
    runs: tuple[Run, ...]


_KEYS = {
    "run": {"name", "sleeve", "conductor", "start", "wind", "seed", "timeout_s", "ground", "camera_tilt_deg",
            "position_noise_m", "camera_stall_after_s", "camera_stall_duration_s", "estimate_error", "hold_s"},
    "sleeve": {"position_ned_m", "yaw_deg", "length_m", "diameter_m"},
    "conductor": {"diameter_m", "extra_offsets_m"},
    "start": {"position_ned_m", "yaw_deg"},
    "wind": {"mean_mps", "gust_mps"},
    "estimate_error": {"horizontal_m", "vertical_m", "tau_s", "yaw_deg", "smoothing_s"},
}


def _num(v: Any, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ScenarioError(f"{where}: expected a finite number, got {v!r}")
    if not lo <= float(v) <= hi:
        raise ScenarioError(f"{where}: expected a value in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _vec3(v: Any, where: str) -> Vec3:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ScenarioError(f"{where}: expected a list of 3 numbers, got {v!r}")
    a, b, c = (_num(x, f"{where}[{i}]") for i, x in enumerate(v))
    return (a, b, c)


def _mapping(v: Any, kind: str, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(f"{where}: expected a mapping, got {type(v).__name__}")
    unknown = set(v) - _KEYS[kind]
    if unknown:
        raise ScenarioError(f"{where}.{sorted(unknown)[0]}: unknown key (expected one of: "
                            f"{', '.join(sorted(_KEYS[kind]))})")
    return v


def _run(d: Any, where: str, index: int) -> Run:
    d = _mapping(d, "run", where)
    for req in ("sleeve", "start"):
        if req not in d:
            raise ScenarioError(f"{where}.{req}: missing")
    s = _mapping(d["sleeve"], "sleeve", f"{where}.sleeve")
    if "position_ned_m" not in s:
        raise ScenarioError(f"{where}.sleeve.position_ned_m: missing")
    sleeve = SleeveSpec(
        _vec3(s["position_ned_m"], f"{where}.sleeve.position_ned_m"),
        _num(s.get("yaw_deg", 90.0), f"{where}.sleeve.yaw_deg", -360, 360),
        _num(s.get("length_m", 0.6), f"{where}.sleeve.length_m", 0.05, 5.0),
        _num(s.get("diameter_m", 0.06), f"{where}.sleeve.diameter_m", 0.005, 0.5),
    )
    st = _mapping(d["start"], "start", f"{where}.start")
    if "position_ned_m" not in st:
        raise ScenarioError(f"{where}.start.position_ned_m: missing")
    start = StartSpec(_vec3(st["position_ned_m"], f"{where}.start.position_ned_m"),
                      _num(st.get("yaw_deg", 30.0), f"{where}.start.yaw_deg", -360, 360))
    c = _mapping(d.get("conductor", {}) or {}, "conductor", f"{where}.conductor")
    offs = c.get("extra_offsets_m", [])
    if not isinstance(offs, list):
        raise ScenarioError(f"{where}.conductor.extra_offsets_m: expected a list of numbers, got {offs!r}")
    conductor = ConductorSpec(_num(c.get("diameter_m", 0.03), f"{where}.conductor.diameter_m", 0.001, 0.5),
                              tuple(_num(o, f"{where}.conductor.extra_offsets_m[{i}]", -50, 50)
                                    for i, o in enumerate(offs)))
    w = _mapping(d.get("wind", {}) or {}, "wind", f"{where}.wind")
    wind = WindSpec(_vec3(w.get("mean_mps", [0, 0, 0]), f"{where}.wind.mean_mps"),
                    _num(w.get("gust_mps", 0.0), f"{where}.wind.gust_mps", 0, 30))
    e = _mapping(d.get("estimate_error", {}) or {}, "estimate_error", f"{where}.estimate_error")
    est = EstimateErrorSpec(_num(e.get("horizontal_m", 0.0), f"{where}.estimate_error.horizontal_m", 0, 5),
                            _num(e.get("vertical_m", 0.0), f"{where}.estimate_error.vertical_m", 0, 5),
                            _num(e.get("tau_s", 30.0), f"{where}.estimate_error.tau_s", 0.1, 3600),
                            _num(e.get("yaw_deg", 0.0), f"{where}.estimate_error.yaw_deg", 0, 30),
                            _num(e.get("smoothing_s", 5.0), f"{where}.estimate_error.smoothing_s", 0, 600))
    seed = d.get("seed", index)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"{where}.seed: expected an integer >= 0, got {seed!r}")
    name = d.get("name", f"run-{index + 1}")
    if not isinstance(name, str):
        raise ScenarioError(f"{where}.name: expected a string, got {name!r}")
    if not name.strip() or not name.isprintable() or any(c in name for c in "/\\"):
        # the name goes into file names (sim --record OUT-<run>.mcap) and one-line messages
        raise ScenarioError(f"{where}.name: expected a non-empty printable name without '/' or '\\', "
                            f"got {name!r}")
    ground = d.get("ground", "farmland")
    if ground not in ("farmland", "village", "forest"):
        raise ScenarioError(f"{where}.ground: expected one of farmland, village, forest, got {ground!r}")
    return Run(name, sleeve, start, conductor, wind, seed,
               _num(d.get("timeout_s", 90.0), f"{where}.timeout_s", 1, 3600), ground,
               _num(d.get("camera_tilt_deg", 0.0), f"{where}.camera_tilt_deg", -45, 45),
               _num(d.get("position_noise_m", 0.0), f"{where}.position_noise_m", 0, 1),
               None if d.get("camera_stall_after_s") is None
               else _num(d["camera_stall_after_s"], f"{where}.camera_stall_after_s", 0, 3600),
               _num(d.get("camera_stall_duration_s", 5.0), f"{where}.camera_stall_duration_s", 0, 3600), est,
               _num(d.get("hold_s", 0.0), f"{where}.hold_s", 0, 3600))


def parse_scenario(data: Any, name: str, where: str) -> Scenario:
    if not isinstance(data, dict) or "runs" not in data:
        raise ScenarioError(f"{where}: expected a mapping with a 'runs' list")
    extra = sorted(str(k) for k in data if k != "runs")
    if extra:
        raise ScenarioError(f"{where}: {extra[0]!r}: unknown key (expected only 'runs')")
    runs = data["runs"]
    if not isinstance(runs, list) or not runs:
        raise ScenarioError(f"{where}: runs: expected a non-empty list")
    parsed = tuple(_run(r, f"{where}: runs[{i}]", i) for i, r in enumerate(runs))
    first: dict[str, int] = {}
    for i, r in enumerate(parsed):
        if r.name in first:
            raise ScenarioError(f"{where}: runs[{i}].name: run {r.name!r} given twice "
                                f"(runs[{first[r.name]}] has the same name)")
        first[r.name] = i
    return Scenario(name, parsed)


def builtin_scenarios() -> list[str]:
    d = resources.files("companion") / "data" / "scenarios"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario YAML file by path."""
    p = Path(name_or_path)
    if name_or_path in builtin_scenarios():
        text = (resources.files("companion") / "data" / "scenarios" / f"{name_or_path}.yaml").read_text()
        where, name = f"scenario {name_or_path}", name_or_path
    elif p.suffix in (".yaml", ".yml") or p.exists():
        text = read_yaml_text(p, ScenarioError)
        where, name = str(p), p.stem
    else:
        raise ScenarioError(f"unknown scenario {name_or_path!r} (built-in: {', '.join(builtin_scenarios())}; "
                            "or give a .yaml file)")
    try:
        data = load_yaml(text)
    except yaml.YAMLError as err:
        raise ScenarioError(f"{where}: not valid YAML: {getattr(err, 'problem', err)}") from err
    return parse_scenario(data, name, where)
