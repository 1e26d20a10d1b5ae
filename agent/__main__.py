"""A robot's agent process: `python -m agent FLEET --robot N [options]`.

The entry point a robot runs (`fleet deploy up` puts it in the robot's systemd unit): it imports
only agent/ and shared/, so it runs on the robot's own Python 3.10 (a stock TurtleBot3 on ROS 2
Humble, Ubuntu 22.04) with nothing but eclipse-zenoh, numpy, pydantic and tomli installed.
`fleet agent` (the operator side's CLI, Python 3.11) takes the same options and calls `run_agent`.

Exit codes: 0 stopped (SIGINT/SIGTERM); 2 bad input (fleet file, robot, option), the message
on stderr (argparse's usage and `error: argument --FLAG: ...`), before anything opens or is written:
the same checks as `fleet agent`'s (shared.endpoints.check_endpoint, shared.proc.initial_entry,
check_writable, tls_for); 3 the fleet network cannot be reached (no router at the endpoint, TLS
refused), one line on stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.lean import skip_pydantic_plugin_scan

skip_pydantic_plugin_scan()  # before the first pydantic model is built (shared.lean): 3.3 MB less per agent

from shared.fleetfile import FleetFile, FleetFileError, load_fleet
from shared.proc import ProcessContext, check_writable, initial_entry, ros2_from_env, tls_for, write_json_atomic
from shared.ros2 import Ros2Settings
from shared.zenoh_bus import BusUnreachable


def run_agent(fleet: FleetFile, robot: int, *, mode: str, fleet_endpoint: str | None, initial: Path | None,
              seed: int, stats: Path | None, ctx: ProcessContext = ProcessContext(),
              ros2: Ros2Settings | None = None) -> int:
    """Open the fleet network, run the agent until SIGINT/SIGTERM, write the stats file, close."""
    from agent.process import Agent
    from shared.zenoh_bus import open_bus

    stop = ctx.start(f"agent{robot}")
    fleet.robot(robot)  # KeyError -> caller reports
    bus = open_bus(ctx.session(fleet, fleet_endpoint, realtime=mode == "realtime"))
    try:
        agent = Agent(fleet, robot, bus, mode=mode, initial=initial_entry(initial, robot), seed=seed, ros2=ros2)
        result, gc_stats = ctx.run_loop(f"agent{robot}", agent.run, stop)
    finally:
        bus.close()
    write_json_atomic(stats, {**result, **gc_stats})
    return 0


def _endpoint(text: str) -> str:
    from shared.endpoints import check_endpoint

    try:
        return check_endpoint(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _seed(text: str) -> int:
    if not (text.isascii() and text.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 0")
    return int(text)


def _stats(text: str) -> Path:
    try:
        return check_writable(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agent", description="One follower's agent process (a robot's own "
                                                                    "entry point; `fleet agent` is the same).")
    p.add_argument("fleet", type=Path, metavar="FLEET", help="fleet file (TOML)")
    p.add_argument("--robot", type=int, required=True, help="follower id")
    p.add_argument("--mode", default="realtime", choices=("lockstep", "realtime"))
    p.add_argument("--fleet-endpoint", default=None, type=_endpoint,
                   help="fleet network endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--initial", type=Path, default=None, help="initial-state JSON (this robot's estimates)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--stats", type=_stats, default=None, help="write counters here at exit")
    p.add_argument("--zenoh-mode", default="client", choices=("client", "peer"))
    p.add_argument("--tls-dir", type=Path, default=None,
                   help="certificates from `fleet deploy certs` (TLS with mutual auth)")
    p.add_argument("--identity", default=None,
                   help="which certificate to present (default with --tls-dir: robot-<id>)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    a = p.parse_args(argv)  # a bad option: usage on stderr, exit code 2
    try:
        fleet = load_fleet(a.fleet)
    except FleetFileError as err:
        print(str(err), file=sys.stderr)
        return 2
    if a.robot not in fleet.follower_ids:
        p.error(f"argument --robot: robot {a.robot} is not a follower of fleet {fleet.name!r} "
                f"(have {fleet.follower_ids})")
    try:
        initial_entry(a.initial, a.robot)
    except ValueError as err:
        p.error(f"argument --initial: {err}")
    if a.identity is not None and a.tls_dir is None:
        p.error(f"argument --identity: {a.identity!r}: needs --tls-dir (the certificates of `fleet deploy certs`)")
    try:
        tls = tls_for(a.tls_dir, (a.identity or f"robot-{a.robot}") if a.tls_dir else None)
    except ValueError as err:
        p.error(f"argument --tls-dir: {err}")
    try:
        ros2 = ros2_from_env(fleet)
    except ValueError as err:
        p.error(str(err))
    try:
        ctx = ProcessContext.from_env(zenoh_mode=a.zenoh_mode, tls=tls)
    except ValueError as err:  # FLEET_RT_PRIORITY
        p.error(str(err))
    try:
        return run_agent(fleet, a.robot, mode=a.mode, fleet_endpoint=a.fleet_endpoint, initial=a.initial, seed=a.seed,
                         stats=a.stats, ctx=ctx, ros2=ros2)
    except BusUnreachable as err:  # no router at the endpoint (or TLS refused): one line, exit code 3
        print(f"error: {err}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
