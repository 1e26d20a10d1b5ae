"""What every fleet process shares: stop on SIGINT/SIGTERM, logging, the stats file, and the
`ProcessContext` its command line makes (how it joins the networks, its diagnostics: the
environment is read there). Python 3.10 like the rest of what a robot runs."""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path


class StopOnSignals:
    """A stop event set on SIGINT or SIGTERM (the loops check it; sessions close in finally).

    The event is set from a thread of its own, never from the signal handler: a handler runs in
    the main thread between two bytecodes, and `Event.set()` there deadlocks when the main thread
    was itself inside `stop.wait()` holding the event's lock (seen: a leader that hung at exit).
    The C-level handler writes the signal number to a pipe (`signal.set_wakeup_fd`); the watcher
    thread reads it, arms the shutdown watchdog, logs and sets the event. Handlers can only be
    installed from the main thread; elsewhere `install` leaves them alone (the caller owns `stop`).
    `restore` puts back the previous handlers (for callers that are not a whole process)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, stop: threading.Event | None = None):
        self.stop = stop or threading.Event()
        self._previous: dict | None = None
        self._fds: tuple[int, int] | None = None
        self._previous_fd = -1

    def install(self) -> threading.Event:
        if threading.current_thread() is not threading.main_thread():
            return self.stop
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._fds = (r, w)
        self._previous_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self._previous = {sig: signal.signal(sig, _note_signal) for sig in self.SIGNALS}
        threading.Thread(target=self._watch, args=(r,), name="stop-on-signal", daemon=True).start()
        return self.stop

    def _watch(self, r: int) -> None:
        wanted = {int(sig) for sig in self.SIGNALS}
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:  # restore() closed the pipe
                return
            for signum in data:
                if signum in wanted:
                    arm_shutdown_watchdog()
                    logging.getLogger("fleet").info("signal %s: stopping", signal.Signals(signum).name)
                    self.stop.set()

    def restore(self) -> None:
        if self._previous is None:
            return
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(self._previous_fd)
        os.close(self._fds[1])  # the watcher reads end-of-file and ends
        self._previous = None


def _note_signal(signum, _frame) -> None:
    """The Python-level handler does nothing (it must not take locks): StopOnSignals' watcher
    thread acts on the wake-up byte the C-level handler wrote."""


def install_stop(stop: threading.Event | None = None) -> threading.Event:
    """A process's stop event, set on SIGINT/SIGTERM (see StopOnSignals), for the process's life."""
    return StopOnSignals(stop).install()


SHUTDOWN_GRACE_S = 5.0


def arm_shutdown_watchdog(grace_s: float = SHUTDOWN_GRACE_S) -> None:
    """If the process has not exited `grace_s` after a stop signal, dump every thread's
    stack to stderr (the log) and exit with code 1: a hang is reported, never hidden."""
    import faulthandler

    faulthandler.dump_traceback_later(grace_s, exit=True)


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """Log lines `<time> <name> <LEVEL> <logger>: message`; `level` (default INFO) is the CLI's FLEET_LOG."""
    logging.basicConfig(
        level=getattr(logging, (level or "INFO").upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
    )
    return logging.getLogger(name)


def write_json_atomic(path: str | Path | None, data: dict) -> None:
    if not path:
        return
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, path)


class RateMeter:
    """Measured loop rate over a sliding window (for status)."""

    def __init__(self, window: int = 50):
        self.window = window
        self.times: list[float] = []

    def tick(self, now: float | None = None) -> None:
        self.times.append(time.monotonic() if now is None else now)
        if len(self.times) > self.window:
            del self.times[0]

    @property
    def hz(self) -> float:
        if len(self.times) < 2:
            return 0.0
        span = self.times[-1] - self.times[0]
        return (len(self.times) - 1) / span if span > 0 else 0.0


class GcPauses:
    """The garbage collector's pauses, per generation (through gc.callbacks), for a process's stats.

    `freeze()` (after start-up) collects once and moves every object alive then into the permanent
    generation, so the later full collections scan only what the loop allocated: the imports,
    the sessions and the models stay out of the collector's way."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_s = [0.0, 0.0, 0.0]
        self.total_s = 0.0
        self._t0 = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = info.get("generation", 2)
        d = time.perf_counter() - self._t0
        self.count[g] += 1
        self.max_s[g] = max(self.max_s[g], d)
        self.total_s += d

    @staticmethod
    def freeze() -> None:
        gc.collect()
        gc.freeze()

    def summary(self) -> dict:
        return {"gc_collections": list(self.count), "gc_max_ms": [round(1e3 * x, 3) for x in self.max_s],
                "gc_total_ms": round(1e3 * self.total_s, 3)}


# ------------------------------------------------------------------ a process's context


@dataclass(frozen=True)
class ProcessContext:
    """How a process joins its networks, and its diagnostics. Every process's command line makes
    one (`fleet agent|leader|world` in deploy/, `python -m agent` on a robot): the environment is
    read here (FLEET_LOG, FLEET_TRACE, FLEET_PROFILE), at the edge, and nowhere below."""

    zenoh_mode: str = "client"  # client (through the routers) | peer
    tls: dict | None = None  # mutual-TLS client settings (shared.security.tls_client)
    log_level: str | None = None  # FLEET_LOG (default INFO)
    trace_dir: str | None = None  # FLEET_TRACE: every bus put/receive, see shared.zenoh_bus.SessionConfig
    profile_dir: str | None = None  # FLEET_PROFILE: a cProfile of the process's loop
    receive: str = "thread"  # FLEET_RECEIVE: how samples reach the loop (shared.zenoh_bus.SessionConfig)
    rt_priority: int | None = None  # FLEET_RT_PRIORITY: run under SCHED_RR at this priority (1-99), see start

    @classmethod
    def from_env(cls, *, zenoh_mode: str = "client", tls: dict | None = None) -> "ProcessContext":
        """ValueError, naming the variable, for a FLEET_RT_PRIORITY that is not an integer 1-99."""
        env = os.environ
        return cls(zenoh_mode=zenoh_mode, tls=tls, log_level=env.get("FLEET_LOG") or None,
                   trace_dir=env.get("FLEET_TRACE") or None, profile_dir=env.get("FLEET_PROFILE") or None,
                   receive=env.get("FLEET_RECEIVE") or "thread",
                   rt_priority=parse_rt_priority(env.get(RT_PRIORITY_ENV)))

    def session(self, fleet, endpoint: str | None, which: str = "fleet", realtime: bool = True):
        """The shared.zenoh_bus.SessionConfig of one of the fleet's networks (TLS on the fleet network only)."""
        from shared.zenoh_bus import fleet_session_config

        tls = self.tls if which == "fleet" else None
        return fleet_session_config(fleet, endpoint, which, self.zenoh_mode, tls, realtime=realtime,
                                    trace_dir=self.trace_dir, receive=self.receive)

    def start(self, name: str) -> threading.Event:
        """Logging, Zenoh's own log, the stop event (SIGINT/SIGTERM)."""
        from shared.zenoh_bus import init_logging

        setup_logging(name, self.log_level)
        init_logging()
        if self.rt_priority is not None:  # before any session opens: Zenoh's threads inherit the policy
            set_rt_priority(self.rt_priority)
        return install_stop()

    def run_loop(self, name: str, fn, *args) -> tuple:
        """Run a process's loop fn(*args): start-up's objects frozen out of the garbage collector's
        way first, its pauses counted (GcPauses); under cProfile into profile_dir/<name>.prof when
        profiling (diagnostics). Returns (fn's result, the GC pauses' summary)."""
        gc_pauses = GcPauses()
        gc_pauses.freeze()
        if not self.profile_dir:
            result = fn(*args)
        else:
            import cProfile

            prof = cProfile.Profile()
            try:
                result = prof.runcall(fn, *args)
            finally:
                prof.dump_stats(str(Path(self.profile_dir) / f"{name}.prof"))
        return result, gc_pauses.summary()


RT_PRIORITY_ENV = "FLEET_RT_PRIORITY"


def rt_priority_env(prio: int | None) -> dict[str, str]:
    """The environment that asks a fleet process for SCHED_RR at `prio` (none for None): what the
    harness and a deployment plan give their processes."""
    return {} if prio is None else {RT_PRIORITY_ENV: str(prio)}


def parse_rt_priority(text: str | None) -> int | None:
    """FLEET_RT_PRIORITY's value: None when unset or empty, else an integer 1-99 (ValueError otherwise)."""
    if text is None or text.strip() == "":
        return None
    try:
        prio = int(text)
    except ValueError:
        prio = 0
    if not 1 <= prio <= 99:
        raise ValueError(f"FLEET_RT_PRIORITY={text!r}: must be an integer from 1 to 99 (SCHED_RR priority), or unset")
    return prio


def set_rt_priority(prio: int) -> bool:
    """Put this process (the calling thread, and every thread it starts from now on) under SCHED_RR
    at `prio`, so that its wake-ups preempt ordinary (SCHED_OTHER) work on a busy computer: what keeps
    a control loop's latency when other programs load the cores (bench/bench_latency.py --rt-priority).
    The kernel's RT throttling (sched_rt_runtime_us) still leaves other tasks their share. Without the
    permission (root, CAP_SYS_NICE, or an rtprio limit: the deployed units' LimitRTPRIO) it logs why
    and the process runs at normal priority: False."""
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(prio))
    except OSError as err:  # PermissionError among them
        logging.getLogger("fleet").warning("FLEET_RT_PRIORITY=%d not applied (%s): running at normal priority; "
                                           "it needs root, CAP_SYS_NICE or an rtprio limit", prio, err)
        return False
    return True


def tls_for(tls_dir: str | Path | None, identity: str | None) -> dict | None:
    """Mutual-TLS client settings for `identity` from a `fleet deploy certs` folder (None: plain TCP).
    ValueError when a folder is given without an identity, or lacks that identity's files."""
    if tls_dir is None:
        return None
    from shared.security import tls_client

    if not identity:
        raise ValueError("--tls-dir needs --identity (the certificate to present)")
    d = Path(tls_dir)
    missing = [n for n in ("ca.pem", f"{identity}.pem", f"{identity}.key") if not (d / n).is_file()]
    if missing:
        raise ValueError(f"{d}: {'' if d.is_dir() else 'no such folder: '}no {', '.join(missing)} for identity "
                         f"{identity!r} (make them with `fleet deploy certs FLEET --out {d}`)")
    return tls_client(tls_dir, identity)


def ros2_from_env(fleet, environ=None):
    """The ros2 driver's settings: FLEET_ROS2_ENDPOINT and ROS_DOMAIN_ID override the fleet file's
    [deploy] ros2_* (read here, at the edge). ValueError when ROS_DOMAIN_ID is not an integer."""
    from shared.ros2 import Ros2Settings

    env = os.environ if environ is None else environ
    domain = env.get("ROS_DOMAIN_ID")
    try:
        domain_id = int(domain) if domain not in (None, "") else None
    except ValueError:
        raise ValueError(f"ROS_DOMAIN_ID={domain!r} is not an integer") from None
    return Ros2Settings.of(fleet, endpoint=env.get("FLEET_ROS2_ENDPOINT") or None, domain_id=domain_id)


_ENTRY_FIELDS = ("x", "y", "theta", "varsigma", "ex_hat", "ey_hat", "s_hat", "c_hat")


def initial_entry(path: str | Path | None, robot: int) -> dict | None:
    """One robot's entry of an initial-state JSON (`{"robots": {"<id>": {...}}}`), or None when the file
    has none for it. ValueError ("PATH: what is wrong") when the file is missing, unreadable, not that
    JSON, or the entry has anything but finite numbers for its fields (sim.initial documents them)."""
    if path is None:
        return None
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such initial-state file") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read the initial-state file: {err.strerror or err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from None
    if not isinstance(data, dict) or not isinstance(data.get("robots"), dict):
        raise ValueError(f'{path}: expected {{"robots": {{"<id>": {{...}}, ...}}}}')
    entry = data["robots"].get(str(robot))
    if entry is None:
        return None
    if not isinstance(entry, dict):
        raise ValueError(f"{path}: robots.{robot}: expected an object of numbers ({', '.join(_ENTRY_FIELDS)})")
    for k, v in entry.items():
        if k not in _ENTRY_FIELDS:
            raise ValueError(f"{path}: robots.{robot}.{k}: unknown field (have {', '.join(_ENTRY_FIELDS)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{path}: robots.{robot}.{k} = {v!r}: expected a finite number")
    return entry


def check_writable(path: str | Path, *, folder: bool = False, make_parents: bool = False) -> Path:
    """`path` if a file (`folder`: a folder) can be written there, else ValueError saying why. Missing
    folders on the way are an error unless `make_parents` (the writer makes them); a folder given is
    made with its parents by its writer. Nothing is left behind: the folder that would receive the
    file is probed with a temporary file, deleted at once (permission bits do not tell root, a
    read-only mount or /proc apart from a writable folder)."""
    p = Path(path)
    if p.exists():
        if folder != p.is_dir():
            raise ValueError(f"{p}: is {'a file' if folder else 'a folder'}, expected {'a folder' if folder else 'a file'}")
        if not os.access(p, os.W_OK | (os.X_OK if folder else 0)) or not _can_create_in(p if folder else p.parent):
            raise ValueError(f"{p}: not writable")
        return p
    d, make = p.parent, make_parents or folder
    while not d.exists():
        if not make:
            raise ValueError(f"{p}: no such folder {d}")
        d = d.parent
    if not d.is_dir():
        raise ValueError(f"{p}: {d} is a file, not a folder")
    if not os.access(d, os.W_OK | os.X_OK) or not _can_create_in(d):
        raise ValueError(f"{p}: cannot write in {d}")
    return p


def _can_create_in(folder: Path) -> bool:
    import tempfile

    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".fleet-probe-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True
