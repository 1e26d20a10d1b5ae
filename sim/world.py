"""The stand-in world: every robot (leader included) and emulated VICON frames.

It integrates each robot from its latest `cmd/<robot>` (an engine, sim.engines: the exact
arc of an ideal unicycle by default, or MuJoCo's rigid bodies on wheels) and emits VICON-style
frames on the mocap network. The time mode is an object (sim.pacing), so the loop is the same
in both: frame k goes out, the pacing advances until step k's commands are in force (lockstep:
every cmd[k]; realtime: the frame period on the wall clock, stale commands zeroed), integrate.

Faults for tests (all off by default): position noise, random dropouts, scheduled
occlusions and identity swaps.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from shared.bus import Bus, Event
from shared.fleetfile import LEADER_ID, FleetFile
from shared.keys import Keys
from shared.messages import Clock, Command, MocapFrame, Truth, encode
from shared.mocap_frames import world_pose_to_subject
from shared.rejects import RejectCounter, decode_or_count
from sim.engines import make_engine, world_engine_options
from sim.pacing import CLOCK_EVERY_STEPS, make_pacing

log = logging.getLogger("world")


@dataclass(frozen=True)
class Occlusion:
    robot: int
    start_s: float
    duration_s: float


@dataclass(frozen=True)
class Swap:
    a: int
    b: int
    start_s: float
    frames: int


@dataclass
class WorldOptions:
    mode: str = "realtime"
    duration_s: float = 300.0
    frame_rate_hz: float | None = None  # realtime; default: the fleet file's mocap rate
    noise_mm: float = 0.0
    dropout: float = 0.0
    occlusions: list[Occlusion] = field(default_factory=list)
    swaps: list[Swap] = field(default_factory=list)
    cmd_timeout_s: float = 0.5
    seed: int = 0
    publish_truth: bool = False
    wait_for: list[int] | None = None  # robots whose agents must be up before the run starts (default all)
    ready_timeout_s: float = 120.0
    step_timeout_s: float = 60.0  # lockstep: a step that waits this long for commands ends the run (exit 1)
    engine: str = "kinematic"  # sim.engines: "kinematic" (ideal unicycles) or "mujoco" (rigid bodies on wheels)
    engine_options: dict = field(default_factory=dict)


class World:
    def __init__(self, fleet: FleetFile, poses: dict[int, tuple[float, float, float]], mocap: Bus, fleet_bus: Bus,
                 opts: WorldOptions):
        self.fleet, self.mocap, self.bus, self.opts = fleet, mocap, fleet_bus, opts
        self.keys = Keys(fleet.name)
        self.ids = [LEADER_ID] + fleet.follower_ids
        self.index = {rid: n for n, rid in enumerate(self.ids)}
        self.names = ["robot0"] + [fleet.robot(i).subject for i in fleet.follower_ids]
        n = len(self.ids)
        self.pacing = make_pacing(opts.mode, n=n, dt=fleet.dt_s, frame_rate_hz=self._frame_rate(),
                                  cmd_timeout_s=opts.cmd_timeout_s, step_timeout_s=opts.step_timeout_s,
                                  alive=self._alive_robot)
        # the engine steps once per frame (lockstep: the control step; realtime: the mocap frame period)
        self.engine_options = world_engine_options(opts.engine, self.pacing.dt, opts.engine_options)
        self.engine = make_engine(opts.engine, fleet, self.ids, np.array([poses[i] for i in self.ids], dtype=float),
                                  **self.engine_options)
        self.state = self.engine.state  # (N+1, 3)
        self.v = np.zeros(n)
        self.w = np.zeros(n)
        self.rng = np.random.default_rng(opts.seed + 7919)
        self.rejects = RejectCounter("world")
        self.alive: set[str] = set()
        self.frame_number = 0
        # ground truth, preallocated (and touched) for the whole run: memory stays flat however long
        n_rec = self.pacing.steps(opts.duration_s) + 2
        self._times = np.full(n_rec, np.nan)
        self._wall_ns = np.zeros(n_rec, dtype=np.int64)  # the wall clock at each record (realtime plots)
        self._poses = np.full((n_rec, n, 3), np.nan)
        self.n_rec = 0
        self.min_distance = float("inf")
        self._pairs = np.triu_indices(n, 1)  # every pair of robots (i < j), for the closest distance
        self._lat = np.full(max(1000, int(opts.duration_s * fleet.rate_hz * len(fleet.follower_ids) * 1.2)), np.nan)
        self.n_lat = 0
        self._answered = np.full(n, np.nan)  # per robot: the sensing time its latest counted command answered
        self.cmd_counts = np.zeros(n, dtype=int)  # command messages received
        # realtime, while the world steps: commands received, and those that were a watchdog's zero (a reason)
        self.stepping = False
        self.run_cmds = np.zeros(n, dtype=int)
        self.run_zero_cmds = np.zeros(n, dtype=int)
        self.nonfinite_cmds = 0
        self.t = 0.0
        self.failed = False

    # ------------------------------------------------------------- frames
    def _frame(self, t_s: float, step: int | None) -> MocapFrame:
        o = self.opts
        subjects = []
        # fault schedules run on the run's own clock (sim seconds; realtime: seconds since the run began),
        # not on the frame's stamp (wall-clock epoch time in realtime)
        t_run = self.t
        swap_pairs = [(s.a, s.b) for s in o.swaps if s.start_s <= t_run < s.start_s + s.frames / self._frame_rate()]
        swapped = {}
        for a, b in swap_pairs:
            swapped[a], swapped[b] = b, a
        for rid, name in zip(self.ids, self.names):
            src = swapped.get(rid, rid)
            x, y, th = self.state[self.index[src]]
            occluded = any(oc.robot == rid and oc.start_s <= t_run < oc.start_s + oc.duration_s for oc in o.occlusions)
            if o.dropout > 0 and self.rng.random() < o.dropout:
                occluded = True
            if o.noise_mm > 0:
                x += self.rng.normal(0, o.noise_mm) / 1000.0
                y += self.rng.normal(0, o.noise_mm) / 1000.0
            subjects.append(world_pose_to_subject(name, float(x), float(y), float(th), occluded=occluded))
        self.frame_number += 1
        return MocapFrame(frame_number=self.frame_number, frame_rate_hz=self._frame_rate(), timestamp_s=t_s,
                          step=step, subjects=subjects)

    def _frame_rate(self) -> float:
        """Lockstep: a frame per control step; realtime: the mocap system's rate."""
        if self.opts.mode == "lockstep":
            return self.fleet.rate_hz
        return self.opts.frame_rate_hz or self.fleet.mocap.frame_rate_hz

    def _publish_frame(self, t_s: float, step: int | None) -> None:
        self.mocap.put(self.keys.frames, encode(self._frame(t_s, step)))

    def _record(self, t_s: float, step: int, wall_ns: int | None = None) -> None:
        """Ground truth at t_s (the state now), the closest pair so far; `wall_ns`: when that state
        came to be (default: now)."""
        if self.n_rec < len(self._times):
            self._times[self.n_rec] = t_s
            self._wall_ns[self.n_rec] = time.time_ns() if wall_ns is None else wall_ns
            self._poses[self.n_rec] = self.state
            self.n_rec += 1
        if self._pairs[0].size:
            p = self.state[:, :2]
            d = p[self._pairs[0]] - p[self._pairs[1]]
            self.min_distance = min(self.min_distance, float(np.sqrt((d * d).sum(-1).min())))
        if self.opts.publish_truth:
            truth = Truth(step=step, time_s=t_s, poses={rid: tuple(map(float, self.state[n])) for rid, n in self.index.items()})
            self.mocap.put(self.keys.truth, encode(truth))

    # ------------------------------------------------------------ commands
    def _on_cmd(self, key: str, payload: bytes):
        m = decode_or_count(Command, payload, self.rejects, key)
        if m is None:
            return None
        n = self.index.get(m.robot)
        if n is None or str(m.robot) != Keys.last_segment(key):
            self.rejects.reject("wrong_robot", key)
            return None
        return n, m

    def drain(self, wait_s: float | None = None) -> bool:
        """Take the queued events (waiting up to `wait_s` for the first one): liveliness and commands,
        which the pacing puts in force. True when anything came."""
        events = self.bus.drain()
        if not events and wait_s is not None:
            ev = self.bus.next_event(wait_s)
            events = [ev] + self.bus.drain() if ev is not None else []
        for ev in events:
            self._on_event(ev)
        return bool(events)

    def _on_event(self, ev: Event) -> None:
        if ev.kind == "alive":
            self.alive.add(ev.key)
        elif ev.kind == "gone":
            self.alive.discard(ev.key)
        elif ev.kind == "sample":
            r = self._on_cmd(ev.key, ev.payload)
            if r is None:
                return
            n, m = r
            self.cmd_counts[n] += 1
            self.pacing.on_command(n, m, ev.t_s, self.v, self.w)
            if not self.pacing.realtime:
                return
            if self.stepping:
                self.run_cmds[n] += 1
                self.run_zero_cmds[n] += bool(m.reason)
            if m.sense_time_s is not None and m.robot != LEADER_ID and not m.reason and self.n_lat < len(self._lat) \
                    and m.sense_time_s != self._answered[n]:
                # a frame's latency: the first command that acted on it (an agent's fallback tick, when no
                # fresh sensing came, acts again on sensing an earlier command answered: not a new answer);
                # receive time of the command (wall clock), not the time of this drain
                self._answered[n] = m.sense_time_s
                t_recv_wall = time.time() - (time.monotonic() - ev.t_s)
                self._lat[self.n_lat] = 1e3 * (t_recv_wall - m.sense_time_s)
                self.n_lat += 1

    def _expected_tokens(self) -> set[str]:
        robots = self.opts.wait_for if self.opts.wait_for is not None else self.fleet.follower_ids
        return self.keys.expected_tokens(robots)

    def _alive_robot(self, n: int) -> bool:
        rid = self.ids[n]
        role = "leader" if rid == LEADER_ID else "agent"
        return self.keys.alive(role, rid) in self.alive

    # --------------------------------------------------------------- runs
    def wait_ready(self, stop: threading.Event) -> bool:
        """Publish the first frame until every expected process is up (liveliness)."""
        need = self._expected_tokens()
        deadline = time.monotonic() + self.opts.ready_timeout_s
        last_log = 0.0
        while not stop.is_set() and time.monotonic() < deadline:
            self.drain()
            if need <= self.alive:
                log.info("all %d processes up", len(need))
                return True
            self._publish_frame(self.pacing.stamp(0), self.pacing.frame_step(0))
            if time.monotonic() - last_log > 5:
                last_log = time.monotonic()
                log.info("waiting for %s", ", ".join(sorted(need - self.alive)))
            stop.wait(0.1)
        if not stop.is_set():
            log.error("not ready after %.0f s: missing %s", self.opts.ready_timeout_s, sorted(need - self.alive))
        return False

    def run_steps(self, stop: threading.Event) -> None:
        """The same in both modes: frame k out, advance until step k's commands are in force, integrate."""
        pacing, dt = self.pacing, self.pacing.dt
        steps = pacing.steps(self.opts.duration_s)
        per_second = max(1, int(round(pacing.rate_hz)))
        self._record(0.0, 0)
        self.stepping = True
        pending = None  # the record of the state just integrated: taken once the next frame is out
        for k in range(steps):
            pacing.begin(k, self.v, self.w)
            self._publish_frame(pacing.stamp(k), pacing.frame_step(k))
            if pending is not None:  # off the step's critical path: the bridge already has frame k
                self._record(*pending)
                pending = None
            if pacing.clock_due(k):
                self.bus.put(self.keys.clock, encode(Clock(step=k, time_s=k * dt, every_steps=CLOCK_EVERY_STEPS)))
            if not pacing.advance(k, self.drain, stop, self.v, self.w):
                self.failed = not stop.is_set()
                break
            self._integrate(dt)
            self.t = (k + 1) * dt
            pending = (self.t, k + 1, time.time_ns())
            if k % per_second == 0:
                self._progress(k + 1, steps)
        if pending is not None:
            self._record(*pending)
        self.stepping = False
        self._progress(steps, steps, done=True)

    def _integrate(self, dt: float) -> None:
        bad = ~(np.isfinite(self.v) & np.isfinite(self.w))
        if bad.any():
            self.nonfinite_cmds += int(bad.sum())
            self.v[bad] = self.w[bad] = 0.0
        self.state = self.engine.step(self.v, self.w, dt)

    def _progress(self, k: int, total: int, done: bool = False) -> None:
        msg = {"role": "world", "step": k, "total": total, "time_s": self.t, "done": done}
        self.bus.put(self.keys.status_of("world"), json.dumps(msg).encode())

    def run(self, stop: threading.Event) -> bool:
        self.bus.subscribe(self.keys.cmd("*"))
        self.bus.watch_alive(self.keys.alive_all)
        self.bus.token(self.keys.alive_of("world"))
        if not self.wait_ready(stop):
            return False
        t0, c0 = time.monotonic(), time.process_time()
        self.run_steps(stop)
        self.run_wall_s = time.monotonic() - t0
        self.run_cpu_s = time.process_time() - c0  # this process's CPU while it stepped (every thread)
        return not self.failed

    def engine_stats(self) -> dict:
        """The engine by name, its contact events (None where robots are not bodies: nothing was counted)
        and the options it ran with (MuJoCo: physics step, acceleration limit)."""
        e = self.engine
        opts = {k: v for k, v in self.engine_options.items() if isinstance(v, (int, float, str))}
        return {"engine": e.name, "contacts": int(e.contacts) if getattr(e, "collides", True) else None,
                "engine_options": opts}

    def truth_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self._times[: self.n_rec].copy(), self._poses[: self.n_rec].copy()

    def truth_wall_ns(self) -> np.ndarray:
        """The wall clock (ns) at each ground-truth record."""
        return self._wall_ns[: self.n_rec].copy()

    def summary(self) -> dict:
        lat = self._lat[: self.n_lat]
        out = {"role": "world", "steps": self.n_rec, "min_distance_m": self.min_distance,
               "sim_time_s": self.t, "run_wall_s": getattr(self, "run_wall_s", None),
               "run_cpu_s": getattr(self, "run_cpu_s", None),
               "cmd_counts": {str(r): int(c) for r, c in zip(self.ids, self.cmd_counts)},
               "commanded_steps": {str(r): int(c) for r, c in zip(self.ids, self.pacing.commanded_steps)},
               "run_cmd_counts": {str(r): int(c) for r, c in zip(self.ids, self.run_cmds)},
               "run_zero_cmd_counts": {str(r): int(c) for r, c in zip(self.ids, self.run_zero_cmds)},
               "nonfinite_cmds": self.nonfinite_cmds, "rejected_messages": self.rejects.snapshot(),
               "cpu_s": round(time.process_time(), 3), **self.engine_stats()}
        if lat.size:
            out["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                 "n": int(lat.size)}
        return out
