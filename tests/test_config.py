"""Configuration: defaults, round trips, and one clear line for every kind of bad input."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest
import yaml

from companion.cli import main
from companion.config import Config, config_to_dict, load_config, parse_config
from companion.errors import ConfigError


def test_shipped_default_file_equals_the_built_in_defaults():
    text = (resources.files("companion") / "data" / "default_config.yaml").read_text()
    assert parse_config(yaml.safe_load(text), "default_config.yaml") == Config()


def test_dict_round_trip_gives_an_equal_config():
    cfg = parse_config({"guidance": {"rate_hz": 25.0}, "mavlink": {"gcs_system_ids": [250, 255]}})
    assert parse_config(config_to_dict(cfg)) == cfg
    assert cfg.guidance.rate_hz == 25.0 and cfg.mavlink.gcs_system_ids == (250, 255)


def test_empty_file_gives_the_defaults(tmp_path: Path):
    p = tmp_path / "c.yaml"
    p.write_text("")
    assert load_config(p) == Config()


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ({"camera": {"fps": "fast"}}, "camera.fps: expected an integer"),
        ({"camera": {"fpz": 30}}, "camera.fpz: unknown key"),
        ({"cam": {}}, "cam: unknown key"),
        ({"guidance": {"rate_hz": 0.5}}, "guidance.rate_hz: expected a value in"),
        ({"guidance": {"dock_height_m": float("nan")}}, "guidance.dock_height_m: expected a finite number"),
        ({"camera": {"source": "webcam"}}, "camera.source: expected one of"),
        ({"camera": {"t_body_cam_m": [0, 0]}}, "camera.t_body_cam_m: expected 3 items"),
        ({"camera": {"R_body_cam": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}}, "camera.R_body_cam: expected a 3x3 rotation"),
        ({"camera": {"source": "mcap"}}, "camera.path: required"),
        ({"mavlink": {"gcs_system_ids": [1, "x"]}}, "mavlink.gcs_system_ids[1]: expected an integer"),
        ({"record": {"compress_color": "yes"}}, "record.compress_color: expected true or false"),
        ({"guidance": {"min_clearance_m": 2.0}}, "guidance.min_clearance_m: expected at most"),
        ({"guidance": {"dock_point_body_m": [0.0, 0.0, -0.5]}}, "guidance.dock_point_body_m: a docking point"),
        ({"guidance": {"rate_hz": 10**400}}, "guidance.rate_hz: number out of range (401 digits)"),
        ({"mavlink": {"baud": -10**400}}, "mavlink.baud: number out of range (401 digits)"),
        ({"guidance": []}, "guidance: expected a mapping"),
        ([1, 2], "expected a mapping at the top level"),
    ],
)
def test_bad_values_are_rejected_with_the_file_and_key_path(tmp_path: Path, doc, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_invalid_yaml_names_the_line(tmp_path: Path):
    p = tmp_path / "bad.yaml"
    p.write_text("camera:\n  fps: [30\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line"):
        load_config(p)


def test_missing_file_is_one_line(tmp_path: Path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.yaml")


def test_cli_config_check_reports_ok_and_errors(tmp_path: Path, capsys):
    good = tmp_path / "good.yaml"
    good.write_text("guidance: {rate_hz: 30}\n")
    assert main(["config", "check", str(good)]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("guidance: {rate_hz: 3000}\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "guidance.rate_hz" in err[0]


def test_cli_config_show_prints_a_loadable_config(tmp_path: Path, capsys):
    assert main(["config", "show"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    assert parse_config(shown) == Config()
