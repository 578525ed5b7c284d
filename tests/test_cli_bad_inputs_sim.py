"""Bad input to ``sim``, ``vehicle-sim``, ``record``, ``eval localization`` and ``gcs``: one clear line, exit 2,
refused before any work, and nothing written or overwritten."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import yaml

from companion.cli import main

try:
    from tests.test_camera_cli import one_error_line, small_config
except ImportError:  # run from tests/
    from test_camera_cli import one_error_line, small_config  # type: ignore[no-redef]

TABLE = "sleeve approach errors"  # the first line of sim's result table: printed only after the runs


def _run(name: str, **extra: object) -> dict[str, object]:
    return {"name": name, "sleeve": {"position_ned_m": [-14.5, 14.5, -11.1], "yaw_deg": 90},
            "start": {"position_ned_m": [-12.5, 14.5, -15.5], "yaw_deg": 30}, "timeout_s": 1, **extra}


def scenario(tmp_path: Path, *runs: dict[str, object], name: str = "two.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump({"runs": list(runs) or [_run("a"), _run("b")]}))
    return p


def sim(tmp_path: Path, *flags: str, scen: Path | None = None) -> int:
    return main(["sim", "--scenario", str(scen or scenario(tmp_path)), "--config", str(small_config(tmp_path)),
                 "--detector", "oracle", *flags])


@pytest.mark.parametrize("flag", ["--json", "--plot", "--record"])
def test_sim_checks_each_output_before_running(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               flag: str) -> None:
    assert sim(tmp_path, flag, str(tmp_path / "nodir" / "out")) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "nodir" in lines[0] and "does not exist" in lines[0], lines
    assert TABLE not in out
    assert not (tmp_path / "nodir").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_sim_refuses_a_json_in_a_read_only_directory_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert sim(tmp_path, "--json", str(ro / "x.json")) == 2
        out, err = capsys.readouterr()
        assert "cannot write in" in err and TABLE not in out
    finally:
        ro.chmod(0o755)


def test_sim_refuses_the_same_file_for_two_outputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    j = tmp_path / "same.json"
    assert sim(tmp_path, "--json", str(j), "--plot", str(j)) == 2
    assert "named for two outputs" in one_error_line(capsys)
    assert not j.exists()


def test_sim_records_each_of_two_runs_to_its_own_file_whatever_the_suffix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "flight.rec"
    assert sim(tmp_path, "--run", "a", "--run", "b", "--record", str(rec), "--json", str(tmp_path / "r.json")) in (0, 1)
    assert TABLE in capsys.readouterr().out
    assert (tmp_path / "flight-a.rec").stat().st_size > 0 and (tmp_path / "flight-b.rec").stat().st_size > 0
    assert not rec.exists() and not list(tmp_path.glob("*.partial"))
    assert [r["name"] for r in json.loads((tmp_path / "r.json").read_text())["runs"]] == ["a", "b"]


def test_record_paths_are_per_run_for_several_runs_and_the_name_itself_for_one(tmp_path: Path) -> None:
    from companion.sim.closed_loop import record_paths
    from companion.sim.scenario import load_scenario

    sc = load_scenario(str(scenario(tmp_path)))
    assert record_paths(sc, "d/y.mcap") == {"a": Path("d/y-a.mcap"), "b": Path("d/y-b.mcap")}
    assert record_paths(sc, "y.mcap", ["a", "b"]) == {"a": Path("y-a.mcap"), "b": Path("y-b.mcap")}
    assert record_paths(sc, "y", ["b"]) == {"b": Path("y")}


def test_a_scenario_with_two_runs_of_one_name_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = scenario(tmp_path, _run("a"), _run("a"), name="dup.yaml")
    assert sim(tmp_path, scen=p) == 2
    line = one_error_line(capsys)
    assert "dup.yaml" in line and "runs[1].name" in line and "'a' given twice" in line


def test_a_run_name_with_a_slash_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim(tmp_path, scen=scenario(tmp_path, _run("../a"), name="slash.yaml")) == 2
    assert "slash.yaml: runs[0].name" in one_error_line(capsys)


def test_sim_refuses_an_existing_run_recording_without_force(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    prev = tmp_path / "x-a.mcap"
    prev.write_bytes(b"last flight")
    assert sim(tmp_path, "--record", str(tmp_path / "x.mcap")) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "x-a.mcap: already exists (use --force" in err
    assert TABLE not in out and prev.read_bytes() == b"last flight"
    assert not (tmp_path / "x-b.mcap").exists()


def test_sim_refuses_a_directory_as_the_recording_before_running(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "recdir"
    d.mkdir()
    assert sim(tmp_path, "--record", str(d)) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "recdir: is a directory" in err and TABLE not in out
    assert not list(tmp_path.glob("recdir*.partial")) and not list(d.iterdir())


def _negative_seed(tmp_path: Path) -> Path:
    return scenario(tmp_path, _run("a", seed=-1), name="neg.yaml")


def test_a_negative_seed_in_a_scenario_is_one_line_in_sim_and_vehicle_sim(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = _negative_seed(tmp_path)
    assert sim(tmp_path, scen=p) == 2
    assert "neg.yaml: runs[0].seed: expected an integer >= 0" in one_error_line(capsys)
    assert main(["vehicle-sim", "--scenario", str(p), "--mavlink", "udpout:127.0.0.1:9", "--duration", "1"]) == 2
    assert "neg.yaml: runs[0].seed" in one_error_line(capsys)


def test_a_scenario_that_is_an_endless_device_is_refused_unread(capsys: pytest.CaptureFixture[str]) -> None:
    """/dev/zero as the scenario was read whole: 15 GB before the kernel killed it (and a training beside)."""
    assert main(["vehicle-sim", "--scenario", "/dev/zero", "--mavlink", "udpout:127.0.0.1:9", "--duration", "1"]) == 2
    assert "/dev/zero: larger than 1 MiB" in one_error_line(capsys)


def test_record_from_a_scenario_with_a_negative_seed_writes_nothing(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cam.yaml"
    cfg.write_text(small_config(tmp_path).read_text() + f"  scenario: {_negative_seed(tmp_path)}\n")
    out = tmp_path / "s.mcap"
    assert main(["record", str(out), "--config", str(cfg), "--source", "synthetic", "--frames", "1"]) == 2
    assert "runs[0].seed" in one_error_line(capsys)
    assert not list(tmp_path.glob("s.mcap*"))


@pytest.mark.parametrize("sway", ["nan", "inf", "-1"])
def test_record_refuses_a_bad_sway_before_writing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  sway: str) -> None:
    out = tmp_path / "s.mcap"
    assert main(["record", str(out), "--config", str(small_config(tmp_path)), "--source", "synthetic",
                 "--frames", "1", "--sway", sway]) == 2
    assert "--sway" in one_error_line(capsys)
    assert not list(tmp_path.glob("s.mcap*"))


def test_eval_localization_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "localization", "--n", "2", "--seed", "-1", "--coarse", "perturbed"]) == 2
    assert "--seed" in one_error_line(capsys)


def test_eval_localization_checks_its_json_first_and_writes_it_whole(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    cfg = str(small_config(tmp_path))
    assert main(["eval", "localization", "--n", "2", "--coarse", "perturbed", "--config", cfg,
                 "--json", str(tmp_path / "nodir" / "x.json")]) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "does not exist" in err
    assert "localization on" not in out  # refused before the frames were rendered
    j = tmp_path / "loc.json"
    assert main(["eval", "localization", "--n", "2", "--coarse", "perturbed", "--config", cfg,
                 "--json", str(j)]) == 0
    assert "fine" in json.loads(j.read_text()) and not list(tmp_path.glob("*.partial"))


def test_the_gcs_client_refuses_out_of_range_ids_and_timeouts() -> None:
    """The library check under the CLI's (companion gcs checks its flags first, by name)."""
    import asyncio

    from companion.errors import LinkError
    from companion.mavlink.gcs import GcsClient

    for kwargs, why in (({"system_id": 999}, "system id 999"), ({"system_id": 0}, "system id 0"),
                        ({"heartbeat_period_s": math.nan}, "heartbeat period nan")):
        with pytest.raises(LinkError, match=why):
            GcsClient("udpout:127.0.0.1:9", **kwargs)  # type: ignore[arg-type]

    async def send(**kwargs: object) -> None:
        async with GcsClient("udpout:127.0.0.1:9") as gcs:
            await gcs.send_approach(True, **kwargs)  # type: ignore[arg-type]

    for kwargs, why in (({"target_system": 999}, "target system id 999"), ({"timeout_s": -1.0}, "timeout -1"),
                        ({"timeout_s": math.nan}, "timeout nan"), ({"retries": -5}, "retries -5")):
        with pytest.raises(LinkError, match=why):
            asyncio.run(send(**kwargs))
