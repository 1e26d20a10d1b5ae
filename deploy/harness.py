"""`fleet run`: the whole fleet as separate OS processes on loopback.

The harness hosts two Zenoh routers (the mocap network and the fleet network, on
separate endpoints), starts world, bridge, leader and one agent per follower as
child processes (clients of those routers), waits for them by liveliness, shows
progress, stops every child by its PID at the end or on Ctrl-C, and writes the same
summary JSON as `fleet simulate`.
"""

from __future__ import annotations

import json
import logging
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from shared.fleetfile import FleetFile, load_fleet
from shared.keys import Keys
from shared.messages import Formation, decode
from shared.proc import rt_priority_env

from deploy.spawn import spawn, stop_children

log = logging.getLogger("harness")


ROOT = Path(__file__).resolve().parents[1]  # the children run here
STOP_GRACE_S = 10.0  # between SIGTERM and SIGKILL at the end of a run


def free_tcp_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@dataclass
class RunOptions:
    mode: str = "lockstep"
    duration_s: float = 300.0
    seed: int = 0
    initial_path: Path | None = None
    summary_path: Path | None = None
    record_path: Path | None = None
    plots_dir: Path | None = None
    fleet_endpoint: str | None = None
    mocap_endpoint: str | None = None
    progress: bool = True
    workdir: Path | None = None
    world_args: list[str] = field(default_factory=list)  # extra `fleet world` flags (faults)
    late_agents: dict[int, float] = field(default_factory=dict)  # robot -> start delay after the others, s
    ready_timeout_s: float = 120.0
    secure: bool = False  # fleet network on mutual TLS + the generated access-control list
    # where the children dial the fleet network (e.g. a delay proxy in front of the router); default: the router
    fleet_connect_endpoint: str | None = None
    zenoh_mode: str = "client"  # children: "client" (through the harness's routers) or "peer" (direct links)
    # told a line for the operator once the routers listen (`fleet run` prints it on stderr): with `secure`,
    # the exact operator command line (its --endpoint tls/... and --certs WORKDIR/certs)
    announce: Callable[[str], None] | None = None
    console_http: str | None = None  # also run `fleet console` on the run, serving its page at this HOST:PORT
    world: str = "kinematic"  # the world's engine (sim.engines): "kinematic" | "mujoco"
    accel_limit: float | None = None  # MuJoCo: the wheels' acceleration ramp, m/s² (None: the platform's)
    rt_priority: int | None = None  # children under SCHED_RR at this priority (FLEET_RT_PRIORITY, shared.proc)


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    stats_path: Path | None
    proc: subprocess.Popen | None = None
    returncode: int | None = None
    expect_exit: bool = False  # killed on purpose (Harness.kill): its exit is not a crash
    optional: bool = False  # an onlooker (the console): its exit is logged, the run goes on
    killed: list[int] = field(default_factory=list)  # exit codes of the instances Harness.kill ended


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", *args]


class Harness:
    def __init__(self, fleet_path: Path, opts: RunOptions):
        self.fleet_path = Path(fleet_path)
        self.fleet: FleetFile = load_fleet(fleet_path)
        self.opts = opts
        self.keys = Keys(self.fleet.name)
        self.work = Path(opts.workdir or tempfile.mkdtemp(prefix=f"fleet-{self.fleet.name}-"))
        self.work.mkdir(parents=True, exist_ok=True)
        self.fleet_ep = opts.fleet_endpoint or free_tcp_endpoint()
        self.certs: Path | None = None
        if opts.secure:
            from deploy.certs import make_certs
            from shared.security import secure_endpoint

            self.fleet_ep = secure_endpoint(self.fleet_ep)  # tcp/ -> tls/, udp/ -> quic/
            self.certs = make_certs(self.fleet, self.work / "certs")
        self.mocap_ep = opts.mocap_endpoint or free_tcp_endpoint()
        self.children: list[Child] = []
        self.formations: dict[int, Formation] = {}
        self.recorder = None
        self.est_raw: list[tuple[str, int, bytes]] = []  # with --plots: (key, receive time ns, payload)
        self._est_prefix = self.keys.est("")
        self._mono_to_wall_s = time.time() - time.monotonic()
        self.spans = None
        self.console_said = False  # the console's URL (or its exit) announced
        self._lock = threading.RLock()  # children vs. kill/restart from another thread
        self._stopping = False
        self._stop_requested = threading.Event()

    # -------------------------------------------------------------- set-up
    def _initial_state(self) -> Path:
        from sim.initial import draw_initial_state, read_initial_json

        overrides = read_initial_json(self.opts.initial_path) if self.opts.initial_path else None
        state = draw_initial_state(self.fleet, self.opts.seed, overrides)
        path = self.work / "initial.json"
        path.write_text(state.to_json())
        return path

    def _children(self, initial: Path) -> list[Child]:
        f, o, w = str(self.fleet_path), self.opts, self.work
        common = ["--fleet-endpoint", o.fleet_connect_endpoint or self.fleet_ep, "--zenoh-mode", o.zenoh_mode]
        if self.certs is not None:  # each process presents its own identity (the CLI's default for the role)
            common += ["--tls-dir", str(self.certs)]
        mode = ["--mode", o.mode]
        kids = [
            Child("world", _cli("world", f, *mode, *common, "--mocap-endpoint", self.mocap_ep, "--initial", str(initial),
                                "--duration", repr(o.duration_s), "--seed", str(o.seed), "--truth", str(w / "truth.npz"),
                                "--stats", str(w / "world.json"), "--ready-timeout", repr(o.ready_timeout_s),
                                *(["--publish-truth"] if o.record_path else []), *self._engine_args(),
                                *(["--wait-for", ",".join(str(i) for i in self.fleet.follower_ids
                                                          if i not in o.late_agents)] if o.late_agents else []),
                                *o.world_args),
                  w / "world.log", w / "world.json"),
            Child("bridge", _cli("bridge", f, *common, "--mocap-endpoint", self.mocap_ep, "--stats", str(w / "bridge.json"),
                                 *(["--lockstep"] if o.mode == "lockstep" else [])), w / "bridge.log", w / "bridge.json"),
            Child("leader", _cli("leader", f, *mode, *common, "--stats", str(w / "leader.json")),
                  w / "leader.log", w / "leader.json"),
        ]
        for rid in self.fleet.follower_ids:
            # the robot's own entry point (python -m agent: agent/ and shared/ only, as on a robot; the
            # operator side's CLI would add typer, rich and click to every agent's start-up and memory)
            kids.append(Child(f"agent{rid}", [sys.executable, "-m", "agent", f, "--robot", str(rid), *mode, *common,
                                              "--initial", str(initial), "--seed", str(o.seed), "--stats",
                                              str(w / f"agent{rid}.json")],
                              w / f"agent{rid}.log", w / f"agent{rid}.json"))
        if o.console_http:  # an onlooker: it joins both networks as an operator would, its exit is not a crash
            kids.append(Child("console", _cli("console", f, "--endpoint", self.fleet_ep, "--mocap-endpoint",
                                              self.mocap_ep, "--http", o.console_http, "--zenoh-mode", o.zenoh_mode,
                                              *(["--certs", str(self.certs)] if self.certs is not None else [])),
                              w / "console.log", None, optional=True))
        return kids

    def operator_command(self, command: str = "status") -> str:
        """The exact command line that operates this run (`fleet status`, `fleet formation set line`, ...):
        its endpoint and, secured, the certificates it leaves in WORKDIR/certs (the operator identity)."""
        argv = ["fleet", *command.split(), "--fleet", str(self.fleet_path), "--endpoint", self.fleet_ep]
        if self.certs is not None:
            argv += ["--certs", str(self.certs)]
        return shlex.join(argv)

    def _engine_args(self) -> list[str]:
        o = self.opts
        return ["--engine", o.world, *(["--accel-limit", repr(float(o.accel_limit))] if o.accel_limit is not None
                                       else [])]

    def _start(self, child: Child) -> None:
        env = {"PYTHONUNBUFFERED": "1", **rt_priority_env(self.opts.rt_priority)}
        child.proc = spawn(child.argv, child.log_path, env=env, cwd=ROOT)

    # ----------------------------------------------------------------- run
    def run(self) -> dict:
        from shared.zenoh_bus import open_bus, router

        t_wall = time.monotonic()
        initial = self._initial_state()
        if self.certs is not None:
            from shared.security import fleet_acl, tls_server

            fleet_router = open_bus(router(self.fleet_ep, tls=tls_server(self.certs), access_control=fleet_acl(self.fleet)))
        else:
            fleet_router = open_bus(router(self.fleet_ep))
        mocap_router = open_bus(router(self.mocap_ep))
        if self.certs is not None and self.opts.announce is not None:
            self.opts.announce(f"secured fleet: operate it with {self.operator_command()} (formation set|show, "
                               f"estop and resume take the same --endpoint and --certs)")
        interrupted = False
        try:
            fleet_router.subscribe(self.keys.status_of("world"))
            fleet_router.subscribe(self.keys.formation)
            fleet_router.watch_alive(self.keys.alive_all)
            if self.opts.record_path:
                self._start_recording(fleet_router, mocap_router)
            elif self.opts.plots_dir:  # the estimates figure: the fleet's own est/<robot> streams
                fleet_router.subscribe(self.keys.est("*"))
            self.children = self._children(initial)
            late = {f"agent{r}": d for r, d in self.opts.late_agents.items()}
            for c in self.children:
                if c.name not in late:
                    self._start(c)
            self._wait(fleet_router, mocap_router, late)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: stopping the fleet")
        finally:
            self.stop_all()
            fleet_router.close()
            mocap_router.close()
        try:
            summary = self._summarize(time.monotonic() - t_wall, interrupted)
        finally:
            if self.recorder is not None:
                self._close_recording(locals().get("summary"))
        return summary

    def _truth_dt_s(self) -> float:
        return self.fleet.dt_s if self.opts.mode == "lockstep" else 1.0 / self.fleet.mocap.frame_rate_hz

    def _close_recording(self, summary: dict | None) -> None:
        if summary is None:
            self.recorder.close()
            return
        keep = ("mode", "seed", "duration_s", "dt_s", "tolerance_m", "converged", "convergence_time_s",
                "min_distance_m", "formation", "followers", "final_poses", "wall_time_s")
        extra = {k: v for k, v in summary.items() if k not in keep}
        self.recorder.close(wall_time_s=summary["wall_time_s"], duration_s=summary["duration_s"],
                            min_distance_m=summary["min_distance_m"], extra=extra)

    def _start_recording(self, fleet_router, mocap_router) -> None:
        from analysis.recording import Recorder

        meta = {"world": self.opts.world}  # the engine, named in the recording's `run` record
        if self.opts.accel_limit is not None:
            meta["accel_limit_mps2"] = repr(float(self.opts.accel_limit))
        self.recorder = Recorder(self.opts.record_path, self.fleet_path, mode=self.opts.mode, seed=self.opts.seed,
                                 dt_s=self._truth_dt_s(), metadata=meta)
        fleet_router.subscribe(f"{self.keys.prefix}/**")
        mocap_router.subscribe(f"{self.keys.mocap_prefix}/**")

    def _wait(self, fleet_router, mocap_router, late: dict[str, float]) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        world = self.children[0]
        total = self.opts.duration_s
        started_at = None
        alive: set[str] = set()
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                      TimeElapsedColumn(), disable=not self.opts.progress, transient=False) as bar:
            task = bar.add_task(f"{self.fleet.name} ({self.opts.mode})", total=total, info="starting")
            while True:
                for bus in (fleet_router, mocap_router):
                    for ev in bus.drain(10_000):
                        self._on_event(ev, bar, task, alive)
                if started_at is None and len(alive) > 0:
                    started_at = time.monotonic()
                for c in self.children:
                    if c.proc is None and c.name in late and started_at is not None \
                            and time.monotonic() - started_at >= late[c.name]:
                        log.info("starting late joiner %s", c.name)
                        self._start(c)
                if world.proc.poll() is not None or self._stop_requested.is_set():
                    break
                self._watch_console()
                with self._lock:
                    crashed = [c for c in self.children[1:] if c.proc is not None and not c.expect_exit
                               and not c.optional and c.proc.poll() is not None]
                if crashed:
                    raise RuntimeError(f"{crashed[0].name} exited with code {crashed[0].proc.returncode}; "
                                       f"see {crashed[0].log_path}")
                ev = fleet_router.next_event(0.2)
                if ev is not None:
                    self._on_event(ev, bar, task, alive)
            if self.recorder is not None:  # the last messages in flight
                for bus in (fleet_router, mocap_router):
                    for ev in bus.drain(100_000):
                        self._on_event(ev, bar, task, alive)

    def _watch_console(self) -> None:
        """Announce the console's URL once it prints it (its first line), or say that it ended."""
        c = next((c for c in self.children if c.name == "console"), None)
        if c is None or c.proc is None or self.console_said:
            return
        if c.proc.poll() is not None:
            self.console_said = True
            self._say(f"fleet console exited with code {c.proc.returncode} (the run goes on); see {c.log_path}")
            return
        for line in c.log_path.read_text(errors="replace").splitlines():
            if line.startswith(("http://", "https://")):
                self.console_said = True
                self._say(f"console: {line.strip()}")
                return

    def _say(self, line: str) -> None:
        (self.opts.announce or log.info)(line)

    def _on_event(self, ev, bar, task, alive: set[str]) -> None:
        if ev.kind in ("alive", "gone"):
            (alive.add if ev.kind == "alive" else alive.discard)(ev.key)
            bar.update(task, info=f"{len(alive)} up")
            return
        if ev.kind != "sample":
            return
        if self.recorder is not None:  # log time: sim time in lockstep (from clock), wall time in realtime
            self.recorder.write(ev.key, ev.payload, None)
        if self.opts.plots_dir and ev.key.startswith(self._est_prefix):  # receive time, wall clock (ns)
            self.est_raw.append((ev.key, int((ev.t_s + self._mono_to_wall_s) * 1e9), ev.payload))
        elif ev.key == self.keys.status_of("world"):
            try:
                st = json.loads(ev.payload)
                bar.update(task, completed=min(st["time_s"], self.opts.duration_s), info=f"t = {st['time_s']:.1f} s")
            except (ValueError, KeyError):
                pass
        elif ev.key == self.keys.formation:
            f = decode(Formation, ev.payload)
            if isinstance(f, Formation):
                self.formations.setdefault(f.version, f)

    # ------------------------------------------------- fault injection (tests)
    def child(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(f"no child {name!r} (have {[c.name for c in self.children]})")

    def pid(self, name: str) -> int | None:
        c = self.child(name)
        return None if c.proc is None else c.proc.pid

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 10.0) -> float:
        """Send `sig` to one child (by its PID) on purpose and wait until it has exited; the run goes on
        (its exit is not taken for a crash). Returns the monotonic time the signal was sent."""
        with self._lock:
            c = self.child(name)
            if self._stopping or c.proc is None or c.proc.poll() is not None:
                raise RuntimeError(f"{name} is not running")
            c.expect_exit = True
            t = time.monotonic()
            c.proc.send_signal(sig)
        code = c.proc.wait(timeout_s)
        with self._lock:
            c.killed.append(code)
        log.info("%s (pid %d) killed by %s: exit code %s", name, c.proc.pid, signal.Signals(sig).name, code)
        return t

    def restart(self, name: str) -> float:
        """Start a child that Harness.kill ended again, with the same command line (its log is appended to).
        Returns the monotonic time it was started."""
        with self._lock:
            c = self.child(name)
            if self._stopping:
                raise RuntimeError("the run is ending")
            if c.proc is None or c.proc.poll() is None or not c.expect_exit:
                raise RuntimeError(f"{name} was not killed by Harness.kill")
            t = time.monotonic()
            self._start(c)
            c.expect_exit = False
        log.info("%s restarted (pid %d)", name, c.proc.pid)
        return t

    def request_stop(self) -> None:
        """End the run early (as if the world had finished): the children are stopped, the summary made."""
        self._stop_requested.set()

    def stop_all(self) -> None:
        """SIGTERM every child we started (by PID, the agents first), wait, SIGKILL what is left.
        `run` calls it at the end (a subclass may extend it: tests/test_soak.py times every exit);
        to end a run early, `request_stop`."""
        import psutil

        with self._lock:
            self._stopping = True  # no kill/restart from now on
        self.cpu_s = {}
        for c in self.children:
            try:
                t = psutil.Process(c.proc.pid).cpu_times()
                self.cpu_s[c.name] = round(t.user + t.system, 3)
            except (psutil.Error, AttributeError):
                pass
        t = psutil.Process().cpu_times()
        self.cpu_s["harness"] = round(t.user + t.system, 3)
        started = [c for c in reversed(self.children) if c.proc is not None]
        outcome = stop_children({c.name: c.proc for c in started}, STOP_GRACE_S)
        for c in started:
            if outcome[c.name] == "killed":
                log.error("%s (pid %d) did not stop within %.0f s: killed", c.name, c.proc.pid, STOP_GRACE_S)
            c.returncode = c.proc.returncode

    # ------------------------------------------------------------- summary
    def _world_extra(self, world: dict) -> dict:
        """The world's engine and the contacts it counted (None: robots are not bodies, or no stats), and the
        engine's options (an infinite acceleration limit as the string "inf": the summary is strict JSON)."""
        out = {"world": world.get("engine", self.opts.world), "contacts": world.get("contacts")}
        if world.get("engine_options"):
            out["engine_options"] = {k: v if not isinstance(v, float) or np.isfinite(v) else str(v)
                                     for k, v in world["engine_options"].items()}
        return out

    def _summarize(self, wall_s: float, interrupted: bool) -> dict:
        from analysis.summary import summarize

        truth_path = self.work / "truth.npz"
        if not truth_path.exists():
            raise RuntimeError(f"the world wrote no ground truth; see {self.work / 'world.log'}")
        truth = np.load(truth_path)
        times, poses = truth["times"], truth["poses"]
        if len(times) == 0:
            raise RuntimeError(f"the world never started the run (not every process came up?); "
                               f"see {self.work / 'world.log'}")
        stats = {c.name: json.loads(c.stats_path.read_text()) for c in self.children
                 if c.stats_path is not None and c.stats_path.exists()}
        rejected: dict[str, int] = {}
        for st in stats.values():
            for reason, n in st.get("rejected_messages", {}).items():
                rejected[reason] = rejected.get(reason, 0) + n
        extra = {
            "rejected_messages": rejected,
            "exit_codes": {c.name: c.returncode for c in self.children},
            "interrupted": interrupted,
            # a child that had exited by then (the world ends the run) reports its own
            "cpu_s": {**{n: st["cpu_s"] for n, st in stats.items() if isinstance(st.get("cpu_s"), (int, float))},
                      **getattr(self, "cpu_s", {})},
            "workdir": str(self.work),
            "fleet_endpoint": self.fleet_ep,
        }
        killed = {c.name: c.killed for c in self.children if c.killed}
        if killed:
            extra["killed"] = killed  # exit codes of the instances ended on purpose (Harness.kill)
        world = stats.get("world", {})
        extra.update(self._world_extra(world))
        if world.get("run_wall_s"):
            extra["speed_sim_s_per_wall_s"] = world["sim_time_s"] / world["run_wall_s"]
        if self.opts.mode == "realtime":
            extra["latency_ms"] = world.get("latency_ms")
            agents = [c.name for c in self.children if c.name.startswith("agent") and c.name in stats]
            # misses while the law ran (start-up ticks, before sensing and reference flow, not counted)
            extra["deadline_misses"] = {a.removeprefix("agent"): stats[a].get("active_misses", 0) for a in agents}
            extra["ticks"] = {a.removeprefix("agent"): stats[a].get("active_ticks", 0) for a in agents}
            extra["deadline_misses_all_ticks"] = {a.removeprefix("agent"): stats[a].get("deadline_misses", 0)
                                                  for a in agents}
        self.spans = spans = [(f.activation_time_s, f.name, f.version, dict(f.offsets_m))
                              for _, f in sorted(self.formations.items())] or None
        return summarize(self.fleet, times, poses, mode=self.opts.mode, seed=self.opts.seed,
                         duration_s=float(times[-1]) if len(times) else 0.0,
                         dt_s=self._truth_dt_s(),
                         wall_time_s=wall_s, formation_spans=spans,
                         min_distance_m=float(truth["min_distance"]), extra=extra)


def run_fleet(fleet_path: Path, opts: RunOptions) -> tuple[dict, Harness]:
    from analysis.summary import write_summary

    h = Harness(fleet_path, opts)
    summary = h.run()
    if opts.summary_path:
        write_summary(opts.summary_path, summary)
    if opts.plots_dir:
        write_run_plots(h, opts.plots_dir)
    return summary, h


def write_run_plots(h: Harness, plots_dir: Path) -> list[Path]:
    """The four figures of `fleet simulate` (trajectories, errors, distances, estimates), from the
    world's ground truth and, for the estimates, the fleet's own est/<robot> streams: in lockstep
    the estimate of step k with truth step k; in realtime the latest one received at each truth
    sample (zero-order hold)."""
    from analysis.plots import write_plots

    truth = np.load(h.work / "truth.npz")
    return write_plots(h.fleet, truth["times"], truth["poses"], out_dir=plots_dir, estimates=run_estimates(h, truth),
                       formation_spans=h.spans)


def run_estimates(h: Harness, truth=None) -> np.ndarray | None:
    """(T, N, 4) every follower's published (ê^x, ê^y, ŝ, ĉ) at each ground-truth record of a run
    made with `plots_dir` (the harness kept the est/<robot> samples)."""
    from analysis.report import estimates_over_steps

    truth = np.load(h.work / "truth.npz") if truth is None else truth
    n = len(truth["times"])
    wall_ns = truth["wall_ns"] if "wall_ns" in truth.files else np.zeros(n, dtype=np.int64)
    return estimates_over_steps(h.fleet, h.est_raw, np.arange(n), wall_ns, by_step=h.opts.mode == "lockstep",
                                rejected={})
