"""The one module that opens Zenoh sessions.

`open_bus(endpoint, ...)` gives a `Bus` (shared.bus) on a Zenoh session. Defaults
follow ZENOH-NOTES.md: multicast scouting off, explicit TCP endpoints, callbacks
that only enqueue, the session always closed (a session left open never exits).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import zenoh

from shared.bus import Bus, Event, Handle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SessionConfig:
    """How to join one network. `mode`: client (default, through a router), peer or router."""

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast: bool = False
    lease_ms: int | None = 1000  # link lease: a silent cut is noticed after about this long
    tls: dict | None = None  # transport/link/tls settings (paths), see ZENOH-NOTES.md
    access_control: dict | None = None
    extra: dict = field(default_factory=dict)  # path -> JSON value, inserted verbatim

    def to_zenoh(self) -> "zenoh.Config":
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.multicast:
            cfg.insert_json5("scouting/multicast/interface", json.dumps("lo"))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.mode == "client" and self.connect:
            # keep retrying while the router comes up instead of failing at open
            cfg.insert_json5("connect/timeout_ms", json.dumps(10000))
        if self.lease_ms:
            cfg.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        if self.tls:
            for k, v in self.tls.items():
                cfg.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
        if self.access_control:
            cfg.insert_json5("access_control", json.dumps(self.access_control))
        for path, value in self.extra.items():
            cfg.insert_json5(path, json.dumps(value))
        return cfg


def client(endpoint: str, **kw) -> SessionConfig:
    return SessionConfig(mode="client", connect=(endpoint,), **kw)


def router(endpoint: str, **kw) -> SessionConfig:
    return SessionConfig(mode="router", listen=(endpoint,), **kw)


def fleet_session_config(fleet, endpoint: str | None, which: str = "fleet", mode: str = "client",
                         tls: dict | None = None) -> SessionConfig:
    """How a fleet process joins one of its networks: `which` is "fleet" or "mocap"; the
    endpoint defaults to the fleet file's. Mode "client" (through the router; the default),
    or "peer" (direct links between processes, learnt through the router; loopback only:
    each peer listens on 127.0.0.1). FLEET_ZENOH_MODE overrides the mode (the harness sets it)."""

    ep = endpoint or (fleet.network.fleet_endpoint if which == "fleet" else fleet.network.mocap_endpoint)
    mode = os.environ.get("FLEET_ZENOH_MODE", mode)
    multicast = fleet.network.multicast
    if mode == "peer" and not tls:
        return SessionConfig(mode="peer", connect=(ep,), listen=("tcp/127.0.0.1:0",), multicast=multicast)
    return client(ep, multicast=multicast, tls=tls)


class _ZHandle(Handle):
    def __init__(self, obj):
        self._obj = obj
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            obj, self._obj = self._obj, None
        if obj is not None:
            try:
                obj.undeclare()
            except Exception as err:  # session already closed, or racing a recv
                log.debug("undeclare: %s", err)


class ZenohBus(Bus):
    def __init__(self, config: SessionConfig):
        super().__init__()
        self.config = config
        self.session = zenoh.open(config.to_zenoh())
        self._publishers: dict[str, "zenoh.Publisher"] = {}
        self._handles: list[_ZHandle] = []
        self._closed = False
        # FLEET_TRACE=DIR (diagnostics, bench/trace_lockstep.py): every put, receive (callback
        # thread) and hand-over to the owner's loop, with monotonic ns, written to DIR at close
        self._trace_dir = os.environ.get("FLEET_TRACE")
        self.trace: list | None = [] if self._trace_dir else None

    # ------------------------------------------------------------------ data
    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(key)
        if self.trace is not None:
            self.trace.append((time.monotonic_ns(), "put", key))
        if attachment is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=attachment)

    def subscribe(self, key_expr: str) -> Handle:
        q, trace = self.events, self.trace

        def on_sample(sample: "zenoh.Sample") -> None:
            if trace is not None:
                trace.append((time.monotonic_ns(), "recv", str(sample.key_expr)))
            if sample.kind == zenoh.SampleKind.PUT:
                att = sample.attachment
                q.put(Event("sample", str(sample.key_expr), sample.payload.to_bytes(),
                            attachment=att.to_bytes() if att is not None else None))

        return self._keep(self.session.declare_subscriber(key_expr, on_sample))

    def session_id(self) -> str | None:
        return str(self.session.zid())

    # ------------------------------------------------------------ liveliness
    def token(self, key: str) -> Handle:
        return self._keep(self.session.liveliness().declare_token(key))

    def watch_alive(self, key_expr: str) -> Handle:
        q = self.events

        def on_change(sample: "zenoh.Sample") -> None:
            kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
            q.put(Event(kind, str(sample.key_expr)))

        return self._keep(self.session.liveliness().declare_subscriber(key_expr, on_change, history=True))

    # -------------------------------------------------------------- queries
    def serve(self, key_expr: str) -> Handle:
        q = self.events

        def on_query(query: "zenoh.Query") -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""

            def reply(key: str, data: bytes, _q=query) -> None:
                _q.reply(key, data)

            def done(_q=query) -> None:
                _q.drop()

            q.put(Event("query", str(query.key_expr), payload, reply=reply, done=done))

        return self._keep(self.session.declare_queryable(key_expr, on_query))

    def query(self, key_expr: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        out = []
        # every reply, not one per key (the default consolidation keeps only the latest per key)
        for reply in self.session.get(key_expr, payload=payload, timeout=timeout_s,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                log.warning("query %s: error reply %s", key_expr, reply.err.payload.to_string())
        return out

    def drain(self, max_events: int = 100_000) -> list[Event]:
        out = super().drain(max_events)
        if self.trace is not None and out:
            t = time.monotonic_ns()
            self.trace.extend((t, "take", ev.key) for ev in out)
        return out

    def next_event(self, timeout_s: float) -> Event | None:
        ev = super().next_event(timeout_s)
        if self.trace is not None and ev is not None:
            self.trace.append((time.monotonic_ns(), "take", ev.key))
        return ev

    def _write_trace(self) -> None:
        import sys

        name = f"{os.getpid()}-{abs(hash(self.config.connect)) % 10**6}.json"
        with open(os.path.join(self._trace_dir, name), "w") as f:
            json.dump({"argv": sys.argv, "connect": list(self.config.connect), "events": self.trace}, f)

    # ---------------------------------------------------------------- life
    def _keep(self, obj) -> Handle:
        h = _ZHandle(obj)
        self._handles.append(h)
        return h

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            h.undeclare()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        self.session.close()
        if self.trace is not None:
            self._write_trace()


def open_bus(config: SessionConfig) -> ZenohBus:
    return ZenohBus(config)


def init_logging() -> None:
    """Route Zenoh's own log (RUST_LOG) to Python logging, once per process."""
    try:
        zenoh.init_log_from_env_or("error")
    except Exception:
        pass
