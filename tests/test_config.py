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
        # values the daemon could not fly with
        ({"mavlink": {"heartbeat_timeout_s": 1.5}}, "mavlink.heartbeat_timeout_s: expected more than twice"),
        ({"guidance": {"heartbeat_timeout_s": 1.5}}, "guidance.heartbeat_timeout_s: expected more than twice"),
        ({"camera": {"fps": 5, "frame_timeout_s": 0.2}}, "camera.frame_timeout_s: expected more than one frame period"),
        ({"camera": {"fps": 10}, "guidance": {"frame_stale_s": 0.1}}, "guidance.frame_stale_s: expected more than one"),
        ({"mavlink": {"component_id": 1}}, "mavlink.component_id: 1/1 is the autopilot's own address"),
        ({"mavlink": {"url": "bogus://x"}}, "mavlink.url: mavlink url 'bogus://x': unknown scheme"),
        ({"mavlink": {"gcs_url": "udpin:0.0.0.0:port"}}, "mavlink.gcs_url: mavlink url"),
        ({"mavlink": {"url": "serial:/dev/ttyS0", "baud": 1300}}, "mavlink.baud: "),
    ],
)
def test_bad_values_are_rejected_with_the_file_and_key_path(tmp_path: Path, doc, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


@pytest.mark.parametrize(("text", "needle"), [
    ("camera: {fps: 010}\n", "'010': write an integer in plain decimal"),  # YAML 1.1: octal 8
    ("camera: {width_px: 0x100}\n", "'0x100': write an integer"),
    ("camera: {height_px: 4_80}\n", "'4_80': write an integer"),
    ("guidance: {hold_time_s: 1:00}\n", "'1:00': write an integer"),  # YAML 1.1: sexagesimal 60
    ("guidance: {hold_time_s: 1_0.5}\n", "'1_0.5': write a number in plain decimal"),
    ("detector: {spin_wait: on}\n", "'on': write true or false"),
    ("record: {compress_color: yes}\n", "'yes': write true or false"),
    ("camera: {serial: 012345}\n", "'012345': write an integer"),  # not the 5349 it would become
    ("guidance: {hold_time_s: &a 1.0, abort_hold_s: *a}\n", "anchors and aliases"),
    ("log_level: " + "[" * 3000 + "\n", "nested deeper than 20 levels"),  # (a RecursionError traceback)
    ("camera: {fps: " + "1" * 5001 + "}\n", "number out of range (5001 digits)"),  # (a ValueError traceback)
])
def test_yaml_1_1_spellings_anchors_and_deep_nesting_are_one_line_naming_the_line(tmp_path: Path, text, needle):
    p = tmp_path / "odd.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    msg = str(info.value)
    assert needle in msg and str(p) in msg and "at line 1" in msg and "\n" not in msg, msg


def test_plain_yaml_numbers_still_load(tmp_path: Path):
    p = tmp_path / "ok.yaml"
    p.write_text("guidance: {hold_time_s: 1e1, abort_hold_s: 2.5, rate_hz: 50}\ndetector: {spin_wait: True}\n"
                 "camera: {serial: '012345'}\n")
    cfg = load_config(p)
    assert (cfg.guidance.hold_time_s, cfg.guidance.abort_hold_s, cfg.guidance.rate_hz) == (10.0, 2.5, 50)
    assert cfg.detector.spin_wait is True and cfg.camera.serial == "012345"


def test_a_file_too_large_for_a_configuration_is_refused_unread(tmp_path: Path):
    with pytest.raises(ConfigError, match=r"/dev/zero: larger than 1 MiB"):
        load_config("/dev/zero")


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


def test_cli_config_check_refuses_what_the_daemon_refuses_at_start(tmp_path: Path, capsys):
    """Each of these passed `config check` and failed at `companion run`: under systemd a restart loop."""
    def check(text: str, *extra: str) -> tuple[int, str, str]:
        p = tmp_path / "c.yaml"
        p.write_text(text)
        rc = main(["config", "check", *extra, str(p)])
        out, err = capsys.readouterr()
        return rc, out, err.strip()

    missing = tmp_path / "none.key"
    rc, _, err = check(f"mavlink: {{signing_key_file: {missing}}}\n")
    assert rc == 2 and err.endswith(f"{missing}: signing key file not found") and len(err.splitlines()) == 1
    rc, out, _ = check(f"mavlink: {{signing_key_file: {missing}}}\n", "--without-key")
    assert rc == 0 and "not checked: --without-key" in out
    key = tmp_path / "open.key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o644)
    rc, _, err = check(f"mavlink: {{signing_key_file: {key}}}\n")
    assert rc == 2 and "mode 0644" in err and len(err.splitlines()) == 1
    key.chmod(0o600)
    assert check(f"mavlink: {{signing_key_file: {key}}}\n")[0] == 0
    rc, _, err = check("camera: {source: synthetic, scenario: nosuch}\n")
    assert rc == 2 and "nosuch" in err and len(err.splitlines()) == 1
    for gcs in ("udpin:127.0.0.1:14999", "udpin:0.0.0.0:14999"):
        rc, _, err = check(f"mavlink: {{url: 'udpin:127.0.0.1:14999', gcs_url: '{gcs}'}}\n")
        assert rc == 2 and "mavlink.gcs_url" in err and "same endpoint" in err
    assert check("mavlink: {url: 'udpin:127.0.0.1:14999', gcs_url: 'udpin:0.0.0.0:14560'}\n")[0] == 0
    assert check("mavlink: {url: 'udpin:127.0.0.1:14999', gcs_url: 'tcpin:0.0.0.0:14999'}\n")[0] == 0
