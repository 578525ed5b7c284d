"""``companion gcs arm|abort|status --mavlink URL``: a ground station in one command.

``arm`` / ``abort`` send COMMAND_LONG MAV_CMD_USER_1 (param1 1 / 0) to component 191 with retries, print the
COMMAND_ACK and the companion's approach state from its HEARTBEAT, and exit 1 on refusal or silence.
``status`` listens for the companion's HEARTBEAT and STATUSTEXT and prints them (exit 1 if it hears nothing).
"""

from __future__ import annotations

import argparse
import asyncio
import math
from typing import Any

from companion.errors import CompanionError
from companion.mavlink.gcs import CommandOutcome, GcsClient
from companion.mavlink.px4 import MavResult
from companion.mavlink.signing import load_signing_key


def register(sub: Any) -> None:
    p = sub.add_parser("gcs", help="arm / abort the approach or show its state, as a ground station")
    p.add_argument("action", choices=("arm", "abort", "status"))
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="udpout:HOST:PORT toward the companion's gcs_url, or udpin:HOST:PORT to listen")
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's system id (default 1)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="seconds to wait for each COMMAND_ACK; status: seconds to listen "
                        "(default 1, status 3)")
    p.add_argument("--retries", type=int, default=3, metavar="N",
                   help="resends after the first try (default 3)")
    p.add_argument("--system-id", type=int, default=255, help="our system id (default 255)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key file (mode 0600)")
    p.set_defaults(func=_run)


def _check_args(args: argparse.Namespace) -> None:
    for flag, v in (("--system-id", args.system_id), ("--target-system", args.target_system)):
        if not 1 <= v <= 255:
            raise CompanionError(f"{flag}: expected a MAVLink system id 1..255, got {v}")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise CompanionError(f"--timeout: expected a positive number of seconds, got {args.timeout}")
    if args.retries < 0:
        raise CompanionError(f"--retries: expected 0 or more, got {args.retries}")


def _run(args: argparse.Namespace) -> int:
    _check_args(args)
    key = load_signing_key(args.signing_key) if args.signing_key else None
    return asyncio.run(_main(args, key))


def _state_line(client: GcsClient) -> str:
    seen = client.companion
    if seen is None:
        return "companion state: unknown (no heartbeat from component 191)"
    name = seen.state.name if seen.state is not None else f"custom_mode {seen.custom_mode}"
    return f"companion state: {name}"


def _result_name(result: int) -> str:
    try:
        return MavResult(result).name
    except ValueError:
        return str(result)


async def _main(args: argparse.Namespace, key: bytes | None) -> int:
    async with GcsClient(args.mavlink, system_id=args.system_id, signing_key=key) as client:
        if args.action == "status":
            await asyncio.sleep(3.0 if args.timeout is None else args.timeout)
            for _, _, text in client.texts:
                print(f"statustext: {text}")
            print(_state_line(client))
            return 0 if client.companion is not None else 1
        arm = args.action == "arm"
        timeout_s = 1.0 if args.timeout is None else args.timeout
        out: CommandOutcome = await client.send_approach(arm, target_system=args.target_system,
                                                         timeout_s=timeout_s, retries=args.retries)
        await client.wait_companion(0.2 if out.result is not None else 0.0)
        if out.result is None:
            print(f"{args.action}: no COMMAND_ACK after {out.attempts} attempts ({out.elapsed_s:.1f} s)")
        else:
            reason = f": {out.reason}" if out.reason else ""
            print(f"{args.action}: COMMAND_ACK {_result_name(out.result)} (attempt {out.attempts}, "
                  f"{out.elapsed_s * 1000:.0f} ms){reason}")
        print(_state_line(client))
        return 0 if out.result == MavResult.ACCEPTED else 1
