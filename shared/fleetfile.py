"""The fleet file: one TOML file describes a fleet (robots, graph, gains, formations).

Read with tomllib, validated by pydantic (extra="forbid"). Every validation error
names the field and the robots concerned. Robot 0 is the leader and is implicit.
"""

from __future__ import annotations

import math
try:
    import tomllib  # novermin (3.10 falls back to tomli below)
except ModuleNotFoundError:  # Python 3.10 (a Humble TurtleBot3's Ubuntu 22.04): the same parser, as tomli
    import tomli as tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shared.endpoints import check_endpoint

LEADER_ID = 0

# Platform velocity limits (m/s, rad/s).
PLATFORM_LIMITS: dict[str, tuple[float, float]] = {
    "turtlebot3_burger": (0.22, 2.84),
    "turtlebot3_waffle_pi": (0.26, 1.82),
}
GENERIC_PLATFORM = "unicycle"
PLATFORMS = tuple(PLATFORM_LIMITS) + (GENERIC_PLATFORM,)

# cmd_vel's type when a robot's fleet-file entry does not say (Robot.cmd_vel_type)
DEFAULT_CMD_VEL: dict[str, Literal["twist", "twist_stamped"]] = {
    "humble": "twist", "jazzy": "twist_stamped", "kilted": "twist_stamped", "rolling": "twist_stamped"}


class FleetFileError(ValueError):
    """A fleet file could not be read or is invalid; the message names field and robots."""


class _Model(BaseModel):
    # allow_inf_nan=False: TOML can write nan/inf; none is a valid weight, limit, timeout or rate
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LeaderConfig(_Model):
    """Reference trajectory the leader generates."""

    trajectory: Literal["circle", "figure_eight", "sinusoid"] = "circle"
    v_r: float = Field(0.05, description="reference driving velocity, m/s")
    omega_r: float = Field(0.2, description="reference steering velocity (amplitude for figure_eight), rad/s")
    period_s: float = Field(60.0, gt=0, description="period of the figure_eight / sinusoid modulation, s")
    v_amplitude: float = Field(0.0, ge=0, description="sinusoid only: v_r(t) = v_r + v_amplitude sin(2 pi t / period_s), m/s")

    @model_validator(mode="after")
    def _persistently_exciting(self) -> "LeaderConfig":
        if not math.isfinite(self.v_r) or not math.isfinite(self.omega_r):
            raise ValueError("leader.v_r and leader.omega_r must be finite numbers")
        if self.omega_r == 0.0:
            raise ValueError(
                "leader.omega_r = 0: the reference is not persistently exciting (Assumption 1); "
                "a straight line cannot be tracked without the leader's heading"
            )
        if self.v_r == 0.0:
            raise ValueError("leader.v_r = 0: the orientation observer gain k4 = gamma a v_r^2 vanishes")
        if self.trajectory == "sinusoid" and self.v_amplitude >= abs(self.v_r):
            raise ValueError("leader.v_amplitude must be smaller than |leader.v_r| so v_r(t) never reaches 0")
        return self


class Gains(_Model):
    """Controller gains of CONTROL.md (paper ranges: k1, k2, k3, a > 0; 0 < gamma < 1/2)."""

    k1: float = 0.2
    k2: float = 0.2
    k3: float = 0.4
    a: float = 30.0
    gamma: float = 0.3

    @model_validator(mode="after")
    def _ranges(self) -> "Gains":
        for name in ("k1", "k2", "k3", "a"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"gains.{name} = {value}: must be > 0 (paper's range)")
        if not (0.0 < self.gamma < 0.5):
            raise ValueError(f"gains.gamma = {self.gamma}: must satisfy 0 < gamma < 1/2 (paper's range)")
        return self


class Avoidance(_Model):
    """Collision avoidance, eq (30)."""

    enabled: bool = True
    d_s: float = Field(0.23, gt=0, description="safety distance, m")


class Robot(_Model):
    """A follower robot."""

    id: int = Field(ge=1, description="follower id, 1..; 0 is the leader")
    platform: str = "turtlebot3_burger"
    v_max_mps: float | None = Field(None, gt=0, description="|v| limit, m/s (required for the generic 'unicycle')")
    omega_max_radps: float | None = Field(None, gt=0, description="|omega| limit, rad/s (required for 'unicycle')")
    host: str = Field("localhost", description="where deploy runs this robot's agent")
    driver: Literal["sim", "ros2"] = "sim"
    mocap_subject: str | None = Field(None, description="mocap subject name; default robot<id>")
    ros_namespace: str | None = Field(None, description="ros2 driver: namespace, default tb3_<id>")
    ros_key_format: Literal["rmw_zenoh", "bridge_ros2dds"] = "rmw_zenoh"
    ros_distro: Literal["humble", "jazzy", "kilted", "rolling"] = Field(
        "jazzy", description="ros2 driver: the robot's ROS 2 distribution (rmw_zenoh's type hash: the constant "
                             "TypeHashNotSupported on humble, RIHS01 from jazzy on; a DDS bridge for the robot must "
                             "run with the same ROS_DISTRO)")
    ros_cmd_vel: Literal["twist", "twist_stamped"] | None = Field(
        None, description="ros2 driver: cmd_vel's message type, geometry_msgs/msg/Twist or TwistStamped; default as "
                          "stock TurtleBot3 bringup for ros_distro: twist on humble, twist_stamped on the others")
    ros_frame_id: str = Field("base_link", description="ros2 driver: header.frame_id of a TwistStamped")
    ros2_zenoh_mode: Literal["client", "peer"] | None = Field(
        None, description="ros2 driver: the driver's Zenoh session toward [deploy] ros2_endpoint; default "
                          "[deploy] ros2_zenoh_mode")

    @model_validator(mode="after")
    def _platform(self) -> "Robot":
        if self.platform not in PLATFORMS:
            raise ValueError(
                f"robots[id={self.id}].platform = {self.platform!r}: unknown platform; known: {', '.join(PLATFORMS)}"
            )
        if self.platform == GENERIC_PLATFORM and (self.v_max_mps is None or self.omega_max_radps is None):
            raise ValueError(
                f"robots[id={self.id}]: platform 'unicycle' needs v_max_mps and omega_max_radps in the fleet file"
            )
        return self

    @property
    def limits(self) -> tuple[float, float]:
        """(v_max m/s, omega_max rad/s): the file's values override the platform's."""
        v_max, w_max = PLATFORM_LIMITS.get(self.platform, (None, None))
        return (self.v_max_mps or v_max, self.omega_max_radps or w_max)  # type: ignore[return-value]

    @property
    def subject(self) -> str:
        return self.mocap_subject or f"robot{self.id}"

    @property
    def cmd_vel_type(self) -> Literal["twist", "twist_stamped"]:
        """`ros_cmd_vel`, or what stock TurtleBot3 bringup reads on `ros_distro`: ROBOTIS-GIT/turtlebot3
        (branches humble, jazzy) turtlebot3_bringup/launch/robot.launch.py loads param/humble/<model>.yaml
        on humble (enable_stamped_cmd_vel: false) and param/<model>.yaml otherwise (true, since 2.2.6)."""
        if self.ros_cmd_vel is not None:
            return self.ros_cmd_vel
        return DEFAULT_CMD_VEL[self.ros_distro]


class Edge(_Model):
    """Directed edge: `to` senses `from_` (and receives its estimates). a_ij = weight."""

    from_: int
    to: int
    weight: float = Field(1.0, gt=0)


class Graph(_Model):
    edges: list[Edge]

    @field_validator("edges", mode="before")
    @classmethod
    def _from_lists(cls, value):
        if not isinstance(value, (list, tuple)):
            return value  # not a list: pydantic reports "graph.edges: Input should be a valid list"
        out = []
        for n, item in enumerate(value):
            if isinstance(item, (list, tuple)):
                if len(item) not in (2, 3):
                    raise ValueError(f"graph.edges[{n}] = {item!r}: expected [from, to] or [from, to, weight]")
                d = {"from_": item[0], "to": item[1]}
                if len(item) == 3:
                    d["weight"] = item[2]
                out.append(d)
            else:
                out.append(item)
        return out


Offset = tuple[float, float]


class Formations(_Model):
    active: str
    shapes: dict[str, dict[int, Offset]]


class Safety(_Model):
    """Watchdog limits of an agent."""

    sense_timeout_s: float = Field(0.2, gt=0)
    ref_timeout_s: float = Field(0.5, gt=0)
    neighbour_timeout_s: float = Field(0.5, gt=0, description="a neighbour's estimate older than this is dropped")


class Network(_Model):
    """Where the two Zenoh networks live (flags override)."""

    fleet_endpoint: str = Field(
        "tcp/127.0.0.1:7447",
        description="the fleet router's Zenoh endpoint. On a lossy radio link use udp/HOST:PORT: reliable UDP "
                    "(QUIC) for declarations, liveliness and queries, datagrams for the control-rate streams "
                    "(quic/ with --secure / TLS); tcp/ stalls for seconds under packet loss")
    mocap_endpoint: str = "tcp/127.0.0.1:7448"
    multicast: bool = False

    @field_validator("fleet_endpoint", "mocap_endpoint")
    @classmethod
    def _endpoint(cls, value: str) -> str:
        return _check_endpoint(value)


def _check_endpoint(value: str | None) -> str | None:
    """An endpoint Zenoh can open (shared.endpoints.check_endpoint, as the command lines check theirs)."""
    return None if value is None else check_endpoint(value)


class Mocap(_Model):
    frame_rate_hz: float = Field(100.0, gt=0)


class Deploy(_Model):
    """`fleet deploy`: where the non-robot processes run and how hosts are reached.
    Every default keeps a fleet on one machine (localhost)."""

    leader_host: str = Field("localhost", description="host of the leader (and, by default, the fleet router)")
    bridge_host: str = Field("localhost", description="host of the mocap bridge (and, by default, the mocap router)")
    world_host: str | None = Field(None, description="host of the sim world (--with-world); default bridge_host")
    fleet_router_host: str | None = Field(
        None, description="host of the router listening at network.fleet_endpoint; default leader_host")
    mocap_router_host: str | None = Field(
        None, description="host of the router listening at network.mocap_endpoint; default bridge_host")
    mocap_system: str | None = Field(
        None, description="live mocap for the bridge (vicon, optitrack, qualisys, vrpn); default: frames from the "
                          "mocap network (the sim world)")
    mocap_host: str = Field("localhost", description="address of the live mocap system, as seen from bridge_host")
    ssh_user: str | None = Field(None, description="remote target: ssh user (default: ssh's own default)")
    python: str = Field("python3", description="remote target: interpreter with this package installed")
    remote_dir: str = Field("fleet", description="remote target: files go to <remote_dir>/<fleet name>/ "
                                                 "(relative to the remote home, or absolute)")
    systemd: Literal["user", "system"] = Field("user", description="remote target: systemd user or system units")
    ros2_endpoint: str | None = Field(
        None, description="ros2 driver: Zenoh endpoint of the robots' ROS 2 network (rmw_zenohd or "
                          "zenoh-bridge-ros2dds) as seen from each agent's host; default: the fleet network")
    ros2_domain_id: int = Field(0, ge=0, le=232, description="ros2 driver: ROS_DOMAIN_ID (rmw_zenoh key prefix)")
    ros2_zenoh_mode: Literal["client", "peer"] | None = Field(
        None, description="ros2 driver: the driver's Zenoh session toward ros2_endpoint, unless a robot says "
                          "(robots[].ros2_zenoh_mode); default: client when ros2_endpoint names another host "
                          "(rmw_zenohd routes nothing between peers), peer when it is loopback")

    rt_priority: int | None = Field(
        None, ge=1, le=99,
        description="run the deployed leader, bridge, world and agents under SCHED_RR at this priority "
                    "(FLEET_RT_PRIORITY; system units get LimitRTPRIO to allow it): latency holds when other "
                    "programs load a host's cores; default: normal priority")

    @field_validator("ros2_endpoint")
    @classmethod
    def _endpoint(cls, value: str | None) -> str | None:
        return _check_endpoint(value)


class FleetFile(_Model):
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="fleet name; goes into every key expression")
    rate_hz: float = Field(50.0, gt=0, le=1000, description="control rate, Hz")
    leader: LeaderConfig = LeaderConfig()
    gains: Gains = Gains()
    avoidance: Avoidance = Avoidance()
    robots: list[Robot]
    graph: Graph
    formations: Formations
    safety: Safety = Safety()
    network: Network = Network()
    mocap: Mocap = Mocap()
    deploy: Deploy = Deploy()

    @model_validator(mode="after")
    def _consistent(self) -> "FleetFile":
        errors = []
        ids = [r.id for r in self.robots]
        if not ids:
            raise ValueError("robots: a fleet needs at least one follower")
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            errors.append(f"robots: duplicate id(s) {_fmt(dup)}")
        known = set(ids) | {LEADER_ID}
        for n, e in enumerate(self.graph.edges):
            bad = [x for x in (e.from_, e.to) if x not in known]
            if bad:
                errors.append(f"graph.edges[{n}] = [{e.from_}, {e.to}]: unknown robot(s) {_fmt(bad)}")
            if e.to == LEADER_ID:
                errors.append(f"graph.edges[{n}] = [{e.from_}, {e.to}]: the leader (0) has no incoming edges")
            if e.from_ == e.to:
                errors.append(f"graph.edges[{n}] = [{e.from_}, {e.to}]: self-loop on robot {e.to}")
        pairs = [(e.from_, e.to) for e in self.graph.edges]
        dup_e = sorted({p for p in pairs if pairs.count(p) > 1})
        if dup_e:
            errors.append(f"graph.edges: duplicate edge(s) {dup_e}")
        if not errors:
            unreachable = sorted(set(ids) - reachable_from_leader(self.graph.edges))
            if unreachable:
                errors.append(
                    f"graph.edges: no directed spanning tree rooted at the leader; robot(s) {_fmt(unreachable)} "
                    "cannot be reached from robot 0"
                )
        if self.formations.active not in self.formations.shapes:
            errors.append(
                f"formations.active = {self.formations.active!r}: no such shape in formations.shapes "
                f"(have: {', '.join(sorted(self.formations.shapes)) or 'none'})"
            )
        for shape_name, offsets in self.formations.shapes.items():
            problem = formation_problems(offsets, ids, self.avoidance.d_s)
            if problem:
                errors.append(f"formations.shapes.{shape_name}: {problem}")
        if errors:
            raise ValueError("; ".join(errors))
        return self

    # ----- derived views -------------------------------------------------------
    @property
    def follower_ids(self) -> list[int]:
        return sorted(r.id for r in self.robots)

    def robot(self, robot_id: int) -> Robot:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(f"robot {robot_id} is not in fleet {self.name!r}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    def in_neighbours(self, robot_id: int) -> dict[int, float]:
        """{j: a_ij} for every edge j -> robot_id."""
        return {e.from_: e.weight for e in self.graph.edges if e.to == robot_id}

    def group(self, robot_id: int) -> Literal["A", "B"]:
        return "A" if LEADER_ID in self.in_neighbours(robot_id) else "B"

    def active_offsets(self) -> dict[int, Offset]:
        return dict(self.formations.shapes[self.formations.active])


def _fmt(ids) -> str:
    return ", ".join(str(i) for i in ids)


def reachable_from_leader(edges) -> set[int]:
    out: dict[int, list[int]] = {}
    for e in edges:
        out.setdefault(e.from_, []).append(e.to)
    seen, stack = {LEADER_ID}, [LEADER_ID]
    while stack:
        for nxt in out.get(stack.pop(), []):
            if nxt not in seen:
                seen.add(nxt)
                stack.append(nxt)
    return seen - {LEADER_ID}


def formation_problems(offsets: dict[int, Offset], follower_ids, d_s: float) -> str | None:
    """Why a set of offsets d_i0 is not a valid formation for these followers (None if valid).

    Desired positions include the leader's own (offset 0,0)."""
    problems = []
    ids = set(follower_ids)
    unknown = sorted(set(offsets) - ids)
    if unknown:
        problems.append(f"unknown robot(s) {_fmt(unknown)}")
    missing = sorted(ids - set(offsets))
    if missing:
        problems.append(f"no offset for follower(s) {_fmt(missing)}")
    for rid, (dx, dy) in offsets.items():
        if not (math.isfinite(dx) and math.isfinite(dy)):
            problems.append(f"robot {rid}: offset must be finite")
    if not problems:
        points = [(LEADER_ID, (0.0, 0.0))] + sorted(offsets.items())
        close = []
        for n, (i, pi) in enumerate(points):
            for j, pj in points[n + 1 :]:
                dist = math.hypot(pi[0] - pj[0], pi[1] - pj[1])
                if dist < d_s:
                    close.append(f"robots {i} and {j} are {dist:.3f} m apart")
        if close:
            problems.append(f"desired positions closer than d_s = {d_s} m: " + ", ".join(close))
    return "; ".join(problems) or None


def _loc_part(part) -> str:
    """A key of an error location; quoted when empty or holding spaces / control characters."""
    text = str(part)
    return text if text and text.isprintable() and not any(c.isspace() for c in text) else repr(text)


def _format_validation_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(_loc_part(p) for p in e["loc"] if p != "__root__")
        msg = e["msg"].removeprefix("Value error, ").replace("\n", "\\n")  # one line per error
        lines.append(f"{loc}: {msg}" if loc else msg)
    return "\n".join(lines)


def parse_fleet(data: dict, source: str = "<fleet>") -> FleetFile:
    try:
        return FleetFile.model_validate(data)
    except ValidationError as err:
        raise FleetFileError(f"{source}: invalid fleet file\n{_format_validation_error(err)}") from None


def load_fleet(path: str | Path) -> FleetFile:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FleetFileError(f"{path}: no such fleet file") from None
    except tomllib.TOMLDecodeError as err:
        raise FleetFileError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise FleetFileError(f"{path}: not valid UTF-8 text: {err}") from None
    except RecursionError:
        raise FleetFileError(f"{path}: not valid TOML: arrays or tables nested too deeply") from None
    except OSError as err:  # a directory, no permission, ...
        raise FleetFileError(f"{path}: cannot read the fleet file: {err.strerror or err}") from None
    return parse_fleet(data, str(path))
