"""The `fleet` command line. It only parses and calls; the work lives in the packages."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from shared.lean import skip_pydantic_plugin_scan

skip_pydantic_plugin_scan()  # before the first pydantic model is built (shared.lean): 0.1 s less per process start

from shared.fleetfile import FleetFile  # noqa: E402

from deploy import cli_common as need
from deploy import cli_console, cli_deploy, cli_operator
from deploy.cli_common import FleetArg, FleetGroup, flag_address, load_fleet_file

DEFAULT_CONSOLE_HTTP = "127.0.0.1:8765"  # `fleet console --http`'s default

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Formation control of a robot fleet over Zenoh.",
                  cls=FleetGroup)


@app.command()
def check(fleet: Path = FleetArg) -> None:
    """Validate a fleet file and print each follower's group (A senses the leader, B does not)."""
    f = load_fleet_file(fleet)
    typer.echo(f"{fleet}: fleet {f.name!r} is valid: {len(f.robots)} followers, rate {f.rate_hz} Hz")
    for rid in f.follower_ids:
        r = f.robot(rid)
        nbrs = ", ".join(str(j) for j in sorted(f.in_neighbours(rid)))
        dx, dy = f.active_offsets()[rid]
        typer.echo(f"  robot {rid:>4}  group {f.group(rid)}  {r.platform:<22} senses [{nbrs}]  d_i0 = ({dx:+.3f}, {dy:+.3f}) m")
    ros2_ids = [rid for rid in f.follower_ids if f.robot(rid).driver == "ros2"]
    if ros2_ids:  # what each ros2 driver publishes, exactly (ROS_DOMAIN_ID / FLEET_ROS2_ENDPOINT as `fleet agent`)
        from agent.drivers import ros2_session_mode
        from shared.ros2 import ros2_publication

        ros2 = _ros2_from_env(f)
        for rid in ros2_ids:
            p = ros2_publication(f, rid, ros2.domain_id)
            frame = f", frame_id {p.frame_id!r}" if p.cmd_vel.stamped else ""
            via = (f"Zenoh {ros2_session_mode(f, rid, ros2.endpoint)} via {ros2.endpoint}" if ros2.endpoint
                   else f"on the fleet network ({f.network.fleet_endpoint})")
            typer.echo(f"  ros2 robot {rid}: {p.cmd_vel.ros_type} ({p.distro}, {p.key_format}{frame}), {via}")
            typer.echo(f"    key {p.key}")


@app.command()
def schema() -> None:
    """Print the fleet file's JSON Schema."""
    typer.echo(json.dumps(FleetFile.model_json_schema(), indent=2))


@app.command()
def simulate(
    fleet: Path = FleetArg,
    duration: float = typer.Option(300.0, "--duration", help="simulated seconds"),
    seed: int = typer.Option(0, "--seed"),
    initial: Optional[Path] = typer.Option(None, "--initial", help="initial-state JSON"),
    summary: Optional[Path] = typer.Option(None, "--summary", help="write the summary JSON here"),
    plots: Optional[Path] = typer.Option(None, "--plots", help="write PNG plots into this folder"),
    controller: str = typer.Option("paper", "--controller", help="paper | baseline"),
    avoidance: Optional[bool] = typer.Option(None, "--avoidance/--no-avoidance", help="override the fleet file"),
    noise_m: float = typer.Option(0.0, "--noise-m", help="position noise std, m"),
    delay_s: float = typer.Option(0.0, "--delay-s", help="delay on neighbours' estimates, s"),
    loss: float = typer.Option(0.0, "--loss", help="loss probability of neighbours' estimates (hold last)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Run the in-process reference simulator (the paper's sampled semantics)."""
    from deploy.simulate import run_simulate

    f = load_fleet_file(fleet)
    need.positive("--duration", duration)
    need.seed("--seed", seed)
    need.initial_state("--initial", initial, f, seed)
    need.writable_file("--summary", summary, make_parents=True)
    need.writable_dir("--plots", plots)
    need.choice("--controller", controller, ("paper", "baseline"))
    need.non_negative("--noise-m", noise_m)
    need.non_negative("--delay-s", delay_s)
    need.probability("--loss", loss, below_one=True)
    code = run_simulate(
        f, duration_s=duration, seed=seed, initial_path=initial, summary_path=summary, plots_dir=plots,
        controller=controller, avoidance=avoidance, noise_m=noise_m, delay_s=delay_s, loss=loss, progress=not quiet,
    )
    raise typer.Exit(code)


ModeOpt = typer.Option("realtime", "--mode", help="lockstep | realtime")
EndpointOpt = typer.Option(None, "--fleet-endpoint", help="fleet network endpoint, e.g. tcp/127.0.0.1:7447")
TlsDirOpt = typer.Option(None, "--tls-dir", help="certificates from `fleet deploy certs` (TLS with mutual auth)")
IdentityOpt = typer.Option(None, "--identity", help="which certificate to present (robot-<id>, leader, bridge, ...)")


ZenohModeOpt = typer.Option("client", "--zenoh-mode", help="client | peer")


def _ctx(tls_dir: Optional[Path], identity: Optional[str], zenoh_mode: str = "client"):
    """The process context: TLS identity, Zenoh mode, and the environment's diagnostics switches."""
    from deploy.processes import ProcessContext, tls_for

    zenoh_mode = _zenoh_mode(zenoh_mode)
    try:
        tls = tls_for(tls_dir, identity)
    except ValueError as err:  # (the commands check it first: need.tls_identity)
        raise typer.BadParameter(str(err), param_hint="--tls-dir")
    try:
        return ProcessContext.from_env(zenoh_mode=zenoh_mode, tls=tls)
    except ValueError as err:  # FLEET_RT_PRIORITY
        raise typer.BadParameter(str(err))


def _ros2_from_env(f: FleetFile):
    """FLEET_ROS2_ENDPOINT and ROS_DOMAIN_ID override the fleet file's [deploy] ros2_* (shared.proc.ros2_from_env,
    as the robot's `python -m agent` reads them)."""
    from shared.proc import ros2_from_env

    try:
        return ros2_from_env(f)
    except ValueError as err:
        raise typer.BadParameter(str(err))


def _exit_unless_unreachable(main, *args, **kwargs) -> None:
    """Run a process's entry point and exit with its code; a network that cannot be reached (no router at
    the endpoint, TLS refused) is one line and exit code 3, not a traceback."""
    from shared.zenoh_bus import BusUnreachable

    try:
        code = main(*args, **kwargs)
    except BusUnreachable as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(3)
    raise typer.Exit(code)


def _mode(mode: str) -> str:
    return need.choice("--mode", mode, ("lockstep", "realtime"))


def _zenoh_mode(zenoh_mode: str) -> str:
    return need.choice("--zenoh-mode", zenoh_mode, ("client", "peer"))


@app.command()
def agent(
    fleet: Path = FleetArg,
    robot: int = typer.Option(..., "--robot", help="follower id"),
    mode: str = ModeOpt,
    fleet_endpoint: Optional[str] = EndpointOpt,
    initial: Optional[Path] = typer.Option(None, "--initial", help="initial-state JSON (this robot's estimates)"),
    seed: int = typer.Option(0, "--seed"),
    stats: Optional[Path] = typer.Option(None, "--stats", help="write counters here at exit"),
    zenoh_mode: str = ZenohModeOpt,
    tls_dir: Optional[Path] = TlsDirOpt,
    identity: Optional[str] = IdentityOpt,
) -> None:
    """One follower's agent process."""
    from deploy.processes import run_agent_main

    f = load_fleet_file(fleet)
    need.robot("--robot", f, robot)
    _mode(mode)
    need.endpoint("--fleet-endpoint", fleet_endpoint)
    need.initial_entry("--initial", initial, robot)
    need.seed("--seed", seed)
    need.writable_file("--stats", stats)
    identity = need.tls_identity(tls_dir, identity, f"robot-{robot}")
    _exit_unless_unreachable(run_agent_main, f, robot, mode=_mode(mode), fleet_endpoint=fleet_endpoint, initial=initial,
                                    seed=seed, stats=stats, ros2=_ros2_from_env(f),
                                    ctx=_ctx(tls_dir, identity, zenoh_mode))


@app.command()
def leader(
    fleet: Path = FleetArg,
    mode: str = ModeOpt,
    fleet_endpoint: Optional[str] = EndpointOpt,
    stats: Optional[Path] = typer.Option(None, "--stats"),
    zenoh_mode: str = ZenohModeOpt,
    tls_dir: Optional[Path] = TlsDirOpt,
    identity: Optional[str] = IdentityOpt,
) -> None:
    """The leader: broadcasts (v_r, ω_r, v_r') and owns the formation. Never its pose."""
    from deploy.processes import run_leader_main

    f = load_fleet_file(fleet)
    _mode(mode)
    need.endpoint("--fleet-endpoint", fleet_endpoint)
    need.writable_file("--stats", stats)
    identity = need.tls_identity(tls_dir, identity, "leader")
    _exit_unless_unreachable(run_leader_main, f, mode=_mode(mode), fleet_endpoint=fleet_endpoint, stats=stats,
                                     ctx=_ctx(tls_dir, identity, zenoh_mode))


@app.command()
def bridge(
    fleet: Path = FleetArg,
    mocap_endpoint: Optional[str] = typer.Option(None, "--mocap-endpoint"),
    fleet_endpoint: Optional[str] = EndpointOpt,
    replay: Optional[Path] = typer.Option(None, "--replay", help="replay frames from an MCAP recording"),
    replay_speed: float = typer.Option(1.0, "--replay-speed", help="1 = recorded pace, 0 = as fast as possible"),
    lockstep: bool = typer.Option(False, "--lockstep", help="process every frame in order (lockstep runs)"),
    mocap_system: Optional[str] = typer.Option(None, "--mocap-system",
                                               help="live system via motioncapture: vicon, optitrack, qualisys, vrpn"),
    mocap_host: str = typer.Option("localhost", "--mocap-host"),
    stats: Optional[Path] = typer.Option(None, "--stats", help="write counters here at exit"),
    zenoh_mode: str = ZenohModeOpt,
    tls_dir: Optional[Path] = TlsDirOpt,
    identity: Optional[str] = IdentityOpt,
) -> None:
    """The mocap bridge: world-frame poses in, per-robot relative sensing out."""
    from mocap_bridge.process import main

    load_fleet_file(fleet)
    need.endpoint("--mocap-endpoint", mocap_endpoint)
    need.endpoint("--fleet-endpoint", fleet_endpoint)
    _replay(replay)
    need.non_negative("--replay-speed", replay_speed)
    need.writable_file("--stats", stats)
    if mocap_system is not None and not mocap_host:
        need.bad("--mocap-host", "'': a host is needed with --mocap-system")
    ctx = _ctx(tls_dir, need.tls_identity(tls_dir, identity, "bridge"), zenoh_mode)
    raise typer.Exit(main(fleet, mocap_endpoint, fleet_endpoint, replay, lockstep=lockstep, replay_speed=replay_speed,
                          mocap_system=mocap_system, mocap_host=mocap_host, fleet_tls=ctx.tls, stats_path=stats,
                          zenoh_mode=ctx.zenoh_mode, trace_dir=ctx.trace_dir, log_level=ctx.log_level,
                          receive=ctx.receive))


def _replay(path: Path | None) -> None:
    """A recording the bridge can replay: readable, MCAP, one channel of frames (mocap_bridge.sources)."""
    if need.recording("--replay", path) is not None:
        import logging

        from mocap_bridge.sources import ReplaySource, SourceError

        quiet = logging.getLogger("mocap_bridge.sources")  # no "reading it as a stream" warning: one line, ours
        level = quiet.level
        quiet.setLevel(logging.ERROR)
        try:
            ReplaySource(path)
        except SourceError as err:
            need.bad("--replay", str(err))
        finally:
            quiet.setLevel(level)


def _parse_faults(f: FleetFile, occlude: list[str], swap: list[str]):
    """--occlude ROBOT:START_S:DURATION_S and --swap A:B:START_S:FRAMES: robots of the fleet (the leader, 0,
    included), a start >= 0, a duration > 0, at least one frame."""
    from sim.world import Occlusion, Swap

    occ, sw = [], []
    for o in occlude:
        try:
            r, start, dur = o.split(":")
            occ.append(Occlusion(int(r), float(start), float(dur)))
        except ValueError:
            need.bad("--occlude", f"{o!r}: expected ROBOT:START_S:DURATION_S")
        need.robot("--occlude", f, occ[-1].robot, leader=True)
        need.non_negative("--occlude", occ[-1].start_s)
        need.positive("--occlude", occ[-1].duration_s)
    for s_ in swap:
        try:
            a, b, start, frames = s_.split(":")
            sw.append(Swap(int(a), int(b), float(start), int(frames)))
        except ValueError:
            need.bad("--swap", f"{s_!r}: expected A:B:START_S:FRAMES")
        need.robot("--swap", f, sw[-1].a, leader=True)
        need.robot("--swap", f, sw[-1].b, leader=True)
        if sw[-1].a == sw[-1].b or sw[-1].frames < 1:
            need.bad("--swap", f"{s_!r}: two different robots, and FRAMES >= 1")
        need.non_negative("--swap", sw[-1].start_s)
    return occ, sw


def _check_world(f: FleetFile, *, initial, duration, seed, frame_rate, noise_mm, dropout, cmd_timeout, fleet_endpoint,
                 mocap_endpoint, truth, stats, wait_for, ready_timeout) -> None:
    """`fleet world`'s input (a flat table: the flag, its rule)."""
    need.initial_state("--initial", initial, f, seed, every_pose=True)
    need.positive("--duration", duration)
    need.seed("--seed", seed)
    need.positive("--frame-rate", frame_rate)
    need.non_negative("--noise-mm", noise_mm)
    need.probability("--dropout", dropout)
    need.positive("--cmd-timeout", cmd_timeout)
    need.endpoint("--fleet-endpoint", fleet_endpoint)
    need.endpoint("--mocap-endpoint", mocap_endpoint)
    need.writable_file("--truth", truth)
    need.writable_file("--stats", stats)
    need.positive("--ready-timeout", ready_timeout)
    for x in (wait_for.split(",") if wait_for is not None else []):  # ("": nobody, as the harness may pass)
        if x and not (x.strip().isascii() and x.strip().isdigit()):
            need.bad("--wait-for", f"{wait_for!r}: expected robot ids separated by commas, e.g. 1,2,3")
        if x:
            need.robot("--wait-for", f, int(x))


def _engine(name: str, accel_limit: Optional[float], param_hint: str) -> tuple[str, dict]:
    """The world's engine and its options: a known name, MuJoCo installed, an acceleration limit only for it."""
    import importlib.util

    from sim.engines import ENGINES

    if name not in ENGINES:
        raise typer.BadParameter(f"must be one of {', '.join(ENGINES)}", param_hint=param_hint)
    if name == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise typer.BadParameter("the MuJoCo world needs the optional extra: pip install -e '.[physics]'",
                                 param_hint=param_hint)
    if accel_limit is None:
        return name, {}
    if name != "mujoco":
        raise typer.BadParameter(f"only for the MuJoCo world ({param_hint} mujoco)", param_hint="--accel-limit")
    if not accel_limit > 0:
        raise typer.BadParameter("must be > 0 m/s² (inf: no ramp, a stock TurtleBot3)", param_hint="--accel-limit")
    return name, {"accel_limit": accel_limit}


AccelLimitOpt = typer.Option(None, "--accel-limit", help="MuJoCo: the wheels' acceleration ramp, m/s² at the rim "
                                                         "(default: the platform's, 2.5; inf: none, a stock TurtleBot3)")


@app.command()
def world(
    fleet: Path = FleetArg,
    mode: str = ModeOpt,
    initial: Optional[Path] = typer.Option(None, "--initial", help="initial-state JSON (default: drawn from --seed)"),
    duration: float = typer.Option(300.0, "--duration"),
    seed: int = typer.Option(0, "--seed"),
    frame_rate: Optional[float] = typer.Option(None, "--frame-rate", help="realtime frame rate, Hz (default 100)"),
    noise_mm: float = typer.Option(0.0, "--noise-mm", help="position noise std, mm"),
    dropout: float = typer.Option(0.0, "--dropout", help="probability a subject is missing from a frame"),
    occlude: list[str] = typer.Option([], "--occlude", help="ROBOT:START_S:DURATION_S (repeatable)"),
    swap: list[str] = typer.Option([], "--swap", help="A:B:START_S:FRAMES identity swap (repeatable)"),
    cmd_timeout: float = typer.Option(0.5, "--cmd-timeout", help="realtime: a robot stops when its command is older"),
    fleet_endpoint: Optional[str] = EndpointOpt,
    mocap_endpoint: Optional[str] = typer.Option(None, "--mocap-endpoint"),
    truth: Optional[Path] = typer.Option(None, "--truth", help="write ground truth (npz) here at the end"),
    stats: Optional[Path] = typer.Option(None, "--stats"),
    publish_truth: bool = typer.Option(False, "--publish-truth", help="ground truth on the mocap network (recording)"),
    wait_for: Optional[str] = typer.Option(None, "--wait-for", help="comma-separated robots to wait for (default all)"),
    ready_timeout: float = typer.Option(120.0, "--ready-timeout"),
    engine: str = typer.Option("kinematic", "--engine", help="kinematic (ideal unicycles) | mujoco (rigid bodies "
                                                             "on wheels, contacts; pip install -e '.\\[physics]')"),
    accel_limit: Optional[float] = AccelLimitOpt,
    zenoh_mode: str = ZenohModeOpt,
    tls_dir: Optional[Path] = TlsDirOpt,
    identity: Optional[str] = IdentityOpt,
) -> None:
    """The stand-in world: integrates every robot and emits VICON-style frames."""
    from deploy.processes import run_world_main
    from sim.world import WorldOptions

    f = load_fleet_file(fleet)
    _check_world(f, initial=initial, duration=duration, seed=seed, frame_rate=frame_rate, noise_mm=noise_mm,
                 dropout=dropout, cmd_timeout=cmd_timeout, fleet_endpoint=fleet_endpoint, mocap_endpoint=mocap_endpoint,
                 truth=truth, stats=stats, wait_for=wait_for, ready_timeout=ready_timeout)
    _mode(mode)
    _zenoh_mode(zenoh_mode)
    identity = need.tls_identity(tls_dir, identity, "world")
    occ, sw = _parse_faults(f, occlude, swap)
    engine, engine_options = _engine(engine, accel_limit, "--engine")
    if initial is None:
        from sim.initial import draw_initial_state

        initial = Path(f"/tmp/fleet-{f.name}-initial-{seed}.json")
        initial.write_text(draw_initial_state(f, seed).to_json())
    opts = WorldOptions(mode=_mode(mode), duration_s=duration, frame_rate_hz=frame_rate, noise_mm=noise_mm,
                        dropout=dropout, occlusions=occ, swaps=sw, cmd_timeout_s=cmd_timeout, seed=seed,
                        publish_truth=publish_truth, ready_timeout_s=ready_timeout, engine=engine,
                        engine_options=engine_options,
                        wait_for=[int(x) for x in wait_for.split(",") if x] if wait_for is not None else None)
    _exit_unless_unreachable(run_world_main, f, opts=opts, initial=initial, fleet_endpoint=fleet_endpoint,
                                    mocap_endpoint=mocap_endpoint, truth_out=truth, stats=stats,
                                    ctx=_ctx(tls_dir, identity, zenoh_mode))


def _check_run(f: FleetFile, *, duration, seed, initial, summary, record, plots, fleet_endpoint, mocap_endpoint,
               workdir, secure) -> None:
    """`fleet run`'s input: checked before the harness makes its workdir or starts anything. The harness's router
    listens at --fleet-endpoint (made tls/ or quic/ with --secure): it must be free here."""
    need.positive("--duration", duration)
    need.seed("--seed", seed)
    need.initial_state("--initial", initial, f, seed)
    need.writable_file("--summary", summary, make_parents=True)
    need.writable_file("--record", record)
    need.writable_dir("--plots", plots)
    need.writable_dir("--workdir", workdir)
    proto = need.endpoint("--fleet-endpoint", fleet_endpoint) and fleet_endpoint.split("/", 1)[0]
    if proto in ("tls", "quic") and not secure:
        need.bad("--fleet-endpoint", f"{fleet_endpoint}: a {proto}/ endpoint needs --secure (the run makes the "
                                     f"certificates)")
    if secure and proto not in (None, "tcp", "udp", "tls", "quic"):
        need.bad("--fleet-endpoint", f"{fleet_endpoint}: --secure needs a tcp/ or udp/ endpoint (made tls/ or quic/)")
    need.listenable("--fleet-endpoint", fleet_endpoint)
    if need.endpoint("--mocap-endpoint", mocap_endpoint) and mocap_endpoint.split("/", 1)[0] not in ("tcp", "udp"):
        need.bad("--mocap-endpoint", f"{mocap_endpoint}: expected a tcp/ or udp/ endpoint (the mocap network is "
                                     f"plain, as a motion-capture system's is)")
    if mocap_endpoint is not None and mocap_endpoint == fleet_endpoint:
        need.bad("--mocap-endpoint", f"{mocap_endpoint}: the same as --fleet-endpoint (two networks, two routers)")
    need.listenable("--mocap-endpoint", mocap_endpoint)


@app.command(context_settings={"allow_extra_args": True})
def run(
    ctx: typer.Context,
    fleet: Path = FleetArg,
    mode: str = typer.Option("lockstep", "--mode", help="lockstep | realtime"),
    duration: float = typer.Option(300.0, "--duration", help="simulated seconds"),
    seed: int = typer.Option(0, "--seed"),
    initial: Optional[Path] = typer.Option(None, "--initial", help="initial-state JSON"),
    summary: Optional[Path] = typer.Option(None, "--summary", help="write the summary JSON here"),
    record: Optional[Path] = typer.Option(None, "--record", help="record the run to MCAP"),
    plots: Optional[Path] = typer.Option(None, "--plots", help="write PNG plots into this folder"),
    fleet_endpoint: Optional[str] = typer.Option(None, "--fleet-endpoint",
                                                 help="where the fleet network listens (tools join here)"),
    mocap_endpoint: Optional[str] = typer.Option(None, "--mocap-endpoint",
                                                 help="where the mocap network listens (the world's frames; "
                                                      "`fleet console` joins here; default: a free loopback port)"),
    workdir: Optional[Path] = typer.Option(None, "--workdir", help="logs, pid and stats files (default: a temp dir)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
    secure: bool = typer.Option(False, "--secure", help="fleet network on mutual TLS with the generated ACL; the "
                                                        "certificates stay in WORKDIR/certs and the operator's "
                                                        "command line is printed"),
    zenoh_mode: str = typer.Option("client", "--zenoh-mode",
                                   help="client (through the routers) | peer (direct links, loopback, not with "
                                        "--secure; experimental: a 50-peer mesh once lost liveliness tokens)"),
    console: bool = typer.Option(False, "--console", help="--console [HOST:PORT]: also start `fleet console` on "
                                                          "the run (the page at HOST:PORT, default 127.0.0.1:8765) "
                                                          "and print its URL"),
    world_engine: str = typer.Option("kinematic", "--world", help="the world's engine: kinematic | mujoco (rigid "
                                                                  "bodies on wheels; pip install -e '.\\[physics]')"),
    accel_limit: Optional[float] = AccelLimitOpt,
    rt_priority: Optional[int] = typer.Option(None, "--rt-priority", min=1, max=99,
                                              help="run every fleet process under SCHED_RR at this priority "
                                                   "(1-99; needs root or CAP_SYS_NICE): the latency holds when "
                                                   "other programs load the cores"),
) -> None:
    """Run the whole fleet as separate processes on loopback (world, bridge, leader, agents)."""
    from deploy.harness import RunOptions, run_fleet
    from analysis.summary import print_summary

    extra, console_http = flag_address(ctx.args, console, "--console", DEFAULT_CONSOLE_HTTP)
    if extra:
        raise typer.BadParameter(f"unexpected {' '.join(extra)}", param_hint="FLEET")
    f = load_fleet_file(fleet)  # exit code 2 before anything starts, as for every input below
    _check_run(f, duration=duration, seed=seed, initial=initial, summary=summary, record=record, plots=plots,
               fleet_endpoint=fleet_endpoint, mocap_endpoint=mocap_endpoint, workdir=workdir, secure=secure)
    zenoh_mode = _zenoh_mode(zenoh_mode)
    world_engine, _ = _engine(world_engine, accel_limit, "--world")
    opts = RunOptions(mode=_mode(mode), duration_s=duration, seed=seed, initial_path=initial, summary_path=summary,
                      record_path=record, plots_dir=plots, fleet_endpoint=fleet_endpoint,
                      mocap_endpoint=mocap_endpoint, workdir=workdir,
                      progress=not quiet, secure=secure, zenoh_mode=zenoh_mode, console_http=console_http,
                      announce=lambda line: typer.echo(line, err=True), world=world_engine,
                      accel_limit=accel_limit, rt_priority=rt_priority)
    import signal as _signal

    def _term(signum, frame):  # SIGTERM: stop the fleet like Ctrl-C does
        raise KeyboardInterrupt

    _signal.signal(_signal.SIGTERM, _term)
    try:
        result, _h = run_fleet(fleet, opts)
    except RuntimeError as err:
        typer.echo(f"fleet run failed: {err}", err=True)
        raise typer.Exit(1)
    print_summary(result)
    bad = {k: v for k, v in result.get("exit_codes", {}).items() if v != 0}
    if bad:
        typer.echo(f"processes exited with errors: {bad}", err=True)
        raise typer.Exit(1)
    raise typer.Exit(130 if result.get("interrupted") else 0)


@app.command("router")
def router_cmd(
    listen: list[str] = typer.Option(..., "--listen", help="endpoint to listen on (repeatable)"),
    connect: list[str] = typer.Option([], "--connect", help="another router's endpoint (repeatable)"),
    watch: str = typer.Option("fleet/**", "--watch", help="log liveliness changes under this key ('' = none)"),
    tls_dir: Optional[Path] = typer.Option(None, "--tls-dir", help="listen on mutual TLS with these certificates"),
    acl_fleet: Optional[Path] = typer.Option(None, "--acl-fleet", help="enforce this fleet file's access-control list"),
) -> None:
    """A standalone Zenoh router (one per network) where a deployed fleet's clients meet."""
    from deploy.router import main as router_main

    for e in listen:
        need.endpoint("--listen", e, listen=True)
    for e in connect:
        need.endpoint("--connect", e)
    need.key_expr("--watch", watch or None)
    need.certs_dir("--tls-dir", tls_dir, "router")
    if acl_fleet is not None:
        load_fleet_file(acl_fleet, param_hint="--acl-fleet")
    argv = [x for e in listen for x in ("--listen", e)] + [x for e in connect for x in ("--connect", e)]
    argv += ["--watch", watch] + (["--tls-dir", str(tls_dir)] if tls_dir else [])
    argv += ["--acl-fleet", str(acl_fleet)] if acl_fleet else []
    raise typer.Exit(router_main(argv))


@app.command()
def report(
    recording: Path = typer.Argument(..., help="an MCAP recording of `fleet run --record`"),
    plots: Optional[Path] = typer.Option(None, "--plots"),
    summary: Optional[Path] = typer.Option(None, "--summary"),
) -> None:
    """Regenerate the summary and the plots from a recording (CRCs validated)."""
    from analysis.report import report as make_report
    from analysis.summary import print_summary, write_summary

    need.recording("RECORDING", recording)
    need.writable_dir("--plots", plots)
    need.writable_file("--summary", summary, make_parents=True)
    try:
        result = make_report(recording, plots_dir=plots)
    except ValueError as err:  # analysis.report.RecordingError: corrupt, truncated or not a fleet's recording
        need.bad("RECORDING", str(err))
    except OSError as err:
        typer.echo(str(err), err=True)
        raise typer.Exit(1)
    if summary:
        write_summary(summary, result)
    print_summary(result)


# the sub-commands in their own modules, after this module's (the order `fleet --help` lists them)
cli_operator.register(app)
cli_console.register(app)
cli_deploy.register(app)

if __name__ == "__main__":
    app()
