"""The plan of `fleet deploy`: who runs where (`make_plan`).

- one agent per follower on `robots[].host`; the leader on `[deploy] leader_host`; the bridge
  on `bridge_host`; the world (only with --with-world, simulation) on `world_host`.
- Zenoh topology: a router listens at `network.fleet_endpoint` on `fleet_router_host`
  (default: the leader's host) and, when the bridge reads frames from a mocap network (the
  sim world, or anything else publishing VICON-style frames), a second router at
  `network.mocap_endpoint` on `mocap_router_host` (default: the bridge's host). Two routers,
  never one: a single router would join the two networks. Everyone else is a client.

A process is a `ProcSpec`: its command line after the interpreter, with `FLEET_FILE_TOKEN`
standing for the fleet file as its host sees it. An agent runs the robot's own entry point,
`python -m agent` (agent/ and shared/ only: Python 3.10 is enough); the others `python -m deploy.…`. deploy.launcher carries a plan out.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from pathlib import Path

from shared.fleetfile import FleetFile, load_fleet
from shared.keys import ROLES, Keys
from shared.proc import rt_priority_env
from shared.security import secure_endpoint
from shared.zenoh_bus import endpoint_host

FLEET_FILE_TOKEN = "{fleet_file}"
ROUTER_ROLES = ("router",)
DEFAULT_WORLD_DURATION_S = 3600.0


class DeployError(RuntimeError):
    """A deployment cannot be planned or carried out; the message says why."""


@dataclass
class ProcSpec:
    name: str  # router-fleet, router-mocap, world, bridge, leader, agent<id>
    role: str  # router | world | bridge | leader | agent
    host: str
    args: list[str]  # after the interpreter; FLEET_FILE_TOKEN stands for the fleet file on that host
    env: dict[str, str] = field(default_factory=dict)
    restart: bool = True
    robot: int | None = None
    identity: str | None = None  # its certificate (secured fleets): robot-<id>, leader, bridge, world, router

    def argv(self, python: str, fleet_file: str) -> list[str]:
        return [python] + [fleet_file if a == FLEET_FILE_TOKEN else a for a in self.args]


@dataclass
class Plan:
    fleet: FleetFile
    fleet_path: Path
    procs: list[ProcSpec]
    with_world: bool
    notes: list[str] = field(default_factory=list)
    tls: bool = False  # fleet network on mutual TLS with the fleet's access-control list

    def hosts(self) -> list[str]:
        """Hosts in start order: the fleet router's first, then the mocap router's, then the rest."""
        out: list[str] = []
        for p in self.procs:
            if p.host not in out:
                out.append(p.host)
        return out

    def on(self, host: str) -> list[ProcSpec]:
        return [p for p in self.procs if p.host == host]

    def token_of(self, proc: ProcSpec) -> str | None:
        """The liveliness token a process holds once it is up (routers hold none)."""
        if proc.role not in ROLES:
            return None
        return Keys(self.fleet.name).alive_of(proc.role, proc.robot)

    def expected_tokens(self) -> list[str]:
        return [t for p in self.procs if (t := self.token_of(p)) is not None]

    @property
    def local(self) -> bool:
        return all(is_local_host(h) for h in self.hosts())


def is_local_host(host: str) -> bool:
    h = (host or "").strip().lower()
    return h in ("", "localhost", "::1", "ip6-localhost") or h.startswith("127.") or h == socket.gethostname().lower()


def default_with_world(fleet: FleetFile) -> tuple[bool, str]:
    """A laptop user running a simulated fleet expects it to move: the world is on when every
    robot uses the `sim` driver, every process runs here, and no live mocap system is set."""
    dep = fleet.deploy
    hosts = [r.host for r in fleet.robots] + [dep.leader_host, dep.bridge_host]
    if any(r.driver != "sim" for r in fleet.robots):
        return False, "some robots are real (driver ros2); --with-world to simulate them anyway"
    if dep.mocap_system:
        return False, f"the bridge reads a live mocap system ({dep.mocap_system}); --with-world to simulate"
    if not all(is_local_host(h) for h in hosts):
        return False, "the fleet runs on several hosts; --with-world to simulate"
    return True, "every robot is simulated and local; --no-world to leave the world out"


def make_plan(fleet_path: str | Path, fleet: FleetFile | None = None, *, with_world: bool | None = None,
              seed: int = 0, world_duration_s: float = DEFAULT_WORLD_DURATION_S,
              world_ready_timeout_s: float = 600.0, tls: bool = False) -> Plan:
    """Who runs where. `tls`: the fleet network on mutual TLS (certificates of `fleet deploy certs`
    in each host's `certs/`, only the ones its processes present), the router enforcing the
    fleet's access-control list; the mocap network stays as it is (inside the lab)."""
    fleet_path = Path(fleet_path)
    fleet = fleet or load_fleet(fleet_path)
    dep, net = fleet.deploy, fleet.network
    notes: list[str] = []
    if with_world is None:
        with_world, why = default_with_world(fleet)
        notes.append(f"world: {'on' if with_world else 'off'} ({why})")
    world_host = dep.world_host or dep.bridge_host
    fleet_router_host = dep.fleet_router_host or dep.leader_host
    mocap_router_host = dep.mocap_router_host or dep.bridge_host
    live_mocap = dep.mocap_system is not None and not with_world
    if with_world and dep.mocap_system:
        notes.append(f"bridge: frames from the sim world, not from {dep.mocap_system} (--with-world)")
    fep, mep = net.fleet_endpoint, net.mocap_endpoint
    sec: list[str] = []
    if tls:
        fep = secure_endpoint(fep)  # tcp/ -> tls/, udp/ -> quic/
        sec = ["--tls-dir", "certs"]
    common = ["--fleet-endpoint", fep, *sec]
    # FLEET_RT_PRIORITY: shared.proc.set_rt_priority, in each process (the routers ignore it)
    env = {"PYTHONUNBUFFERED": "1", **rt_priority_env(dep.rt_priority)}
    procs = [ProcSpec("router-fleet", "router", fleet_router_host,
                      ["-m", "deploy.router", "--listen", fep, "--watch", f"fleet/{fleet.name}/alive/**",
                       *(sec + ["--acl-fleet", FLEET_FILE_TOKEN] if tls else [])], dict(env), identity="router")]
    if not live_mocap:
        procs.append(ProcSpec("router-mocap", "router", mocap_router_host,
                              ["-m", "deploy.router", "--listen", mep, "--watch", ""], dict(env)))
    if with_world:
        procs.append(ProcSpec("world", "world", world_host,
                              ["-m", "deploy.cli", "world", FLEET_FILE_TOKEN, "--mode", "realtime", *common,
                               "--mocap-endpoint", mep, "--duration", repr(float(world_duration_s)), "--seed",
                               str(seed), "--ready-timeout", repr(float(world_ready_timeout_s))], dict(env),
                              restart=False, identity="world"))
    bridge_src = (["--mocap-system", dep.mocap_system, "--mocap-host", dep.mocap_host] if live_mocap
                  else ["--mocap-endpoint", mep])
    procs.append(ProcSpec("bridge", "bridge", dep.bridge_host,
                          ["-m", "deploy.cli", "bridge", FLEET_FILE_TOKEN, *common, *bridge_src], dict(env),
                          identity="bridge"))
    procs.append(ProcSpec("leader", "leader", dep.leader_host,
                          ["-m", "deploy.cli", "leader", FLEET_FILE_TOKEN, "--mode", "realtime", *common], dict(env),
                          identity="leader"))
    for rid in fleet.follower_ids:
        r = fleet.robot(rid)
        procs.append(ProcSpec(f"agent{rid}", "agent", r.host,
                              ["-m", "agent", FLEET_FILE_TOKEN, "--robot", str(rid), "--mode", "realtime", *common], dict(env, FLEET_ROBOT=str(rid)), robot=rid, identity=f"robot-{rid}"))
    plan = Plan(fleet, fleet_path, procs, with_world, notes, tls=tls)
    if not plan.local:
        _check_endpoints_reachable(procs, fep, None if live_mocap else mep)
    return plan


def _check_endpoints_reachable(procs: list[ProcSpec], fleet_ep: str, mocap_ep: str | None) -> None:
    """Several machines: a loopback endpoint is only fine when one host uses it."""
    users = {"network.fleet_endpoint": (fleet_ep, {p.host for p in procs})}
    if mocap_ep is not None:
        users["network.mocap_endpoint"] = (mocap_ep, {p.host for p in procs if p.name == "router-mocap"
                                                      or p.role in ("bridge", "world")})
    for what, (ep, hosts) in users.items():
        if is_local_host(endpoint_host(ep)) and len(hosts) > 1:
            raise DeployError(f"{what} = {ep!r} is a loopback address, but processes on {', '.join(sorted(hosts))} "
                              f"must reach it: set it to the router host's address")
