"""``companion config check FILE`` and ``companion config show [FILE]``."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from typing import Any

import yaml

from companion.config import config_to_dict, load_config


def register(sub: Any) -> None:
    p = sub.add_parser("config", help="check or show the configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    c = csub.add_parser("check", help="validate a configuration file")
    c.add_argument("file")
    c.add_argument("--without-key", action="store_true",
                   help="do not check mavlink.signing_key_file (e.g. at installation, before the key is there)")
    c.set_defaults(func=_check)
    s = csub.add_parser("show", help="print the effective configuration (defaults merged with FILE)")
    s.add_argument("file", nargs="?", default=None)
    s.set_defaults(func=_show)


def _check(args: argparse.Namespace) -> int:
    """What the daemon checks at start, short of opening the camera and the links: the file parses into a
    configuration; the detector model it names loads and matches it (the file exists, is ONNX, has the
    YOLOv8-OBB layout and the class count); the signing key it names loads (exists, a regular file, mode
    0600 or stricter, 32 bytes or 64 hex characters; unless ``--without-key``); a synthetic camera's
    scenario loads. Under systemd a configuration that passes here and fails at start is a restart loop."""
    from companion.infer.detector import Detector

    cfg = load_config(args.file)
    Detector(None, replace(cfg.detector, threads=1))
    key = cfg.mavlink.signing_key_file
    if key and not args.without_key:
        from companion.mavlink.signing import load_signing_key

        load_signing_key(key)
    if cfg.camera.source == "synthetic":
        from companion.sim.scenario import load_scenario

        load_scenario(cfg.camera.scenario)
    note = f" (signing key {key} not checked: --without-key)" if key and args.without_key else ""
    print(f"{args.file}: ok{note}")
    return 0


def _show(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)
    sys.stdout.write(yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None))
    return 0
