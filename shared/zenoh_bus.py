"""The one module that opens Zenoh sessions.

`open_bus(endpoint, ...)` gives a `Bus` (shared.bus) on a Zenoh session. Defaults
follow ZENOH-NOTES.md: multicast scouting off, explicit endpoints, callbacks
that only enqueue, the session always closed (a session left open never exits).

Lossy links (a robots' radio): a `udp/` endpoint is Zenoh's reliable UDP link (QUIC without
TLS; `quic/` is the same with TLS) with mixed reliability: declarations, liveliness, queries
and every reliable sample ride one QUIC stream, in order, while samples published best-effort
go as QUIC datagrams: a lost one is simply missed, never retransmitted late, and never holds
up what follows. `SessionConfig.best_effort` names the keys published that way (the
control-rate streams in realtime, `fleet_session_config`); over a `tcp/` or `tls/` link
everything still travels the one TCP stream (where 20 % loss means seconds-long stalls).
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import zenoh

from shared.bus import Bus, Event, Handle, key_matches
from shared.endpoints import ZENOH_PROTOCOLS, check_endpoint, is_host  # noqa: F401  (re-exported)
from shared.security import secure_endpoint  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)
_TRACE_SEQ = itertools.count()

# Control-rate streams of the fleet network: each sample supersedes the previous one a tick
# later, so in realtime a lost one is better missed than retransmitted late (and holding up
# the next). Lockstep needs every sample (the world waits for each cmd[k]): reliable there.
CONTROL_STREAMS = ("fleet/*/sense/*", "fleet/*/ref", "fleet/*/est/*", "fleet/*/cmd/*", "fleet/*/status/**")

# Link metadata added to a bare `udp/` or `quic/` endpoint (Zenoh 1.10, verified on the wire):
# rel=1 makes `udp/` a reliable link (QUIC without TLS) instead of raw datagrams (plain Zenoh
# UDP has no reliability: a lost declaration or close breaks the session for good); mixed_rel=1
# pairs it with a datagram link for the best-effort samples. multistream=0: the default (auto)
# opens a QUIC stream per priority, and then a new publisher's first samples overtake its key
# declaration (sent on the control stream) and the router drops them ("Route data with unknown
# scope"): up to all 50 of 50 fresh publishers' first puts lost, which stalls a lockstep run.
# Both ends must use the same metadata (every session here is opened by this module).
UDP_LINK_METADATA = "rel=1;mixed_rel=1;multistream=0"
QUIC_LINK_METADATA = "mixed_rel=1;multistream=0"

# keep-alives per lease: Zenoh's default 4 lets a best-effort datagram link that carries nothing
# but keep-alives in one direction expire under 20 % loss (4 lost in a row, seen on the wire);
# 10 per lease makes that ~1e-7 per lease period. Costs 10 tiny messages per second per link.
KEEP_ALIVES_PER_LEASE = 10


def link_endpoint(endpoint: str) -> str:
    """The endpoint as Zenoh gets it: a bare `udp/` (`quic/`) one gets the mixed-reliability
    metadata above; anything with metadata (`?...`) or of another protocol is left as it is."""
    locator, hash_, config = endpoint.partition("#")  # proto/address[?metadata][#config]
    meta = {"udp": UDP_LINK_METADATA, "quic": QUIC_LINK_METADATA}.get(locator.partition("/")[0])
    if meta is None or "?" in locator:
        return endpoint
    return f"{locator}?{meta}{hash_}{config}"


def check_key_expr(text: str) -> str:
    """`text` if it is a Zenoh key expression (e.g. fleet/**), else ValueError with Zenoh's reason."""
    try:
        zenoh.KeyExpr(text)
    except zenoh.ZError as err:
        raise ValueError(f"{text!r}: not a key expression: {str(err).split(' at /', 1)[0]}") from None
    return text


def endpoint_host(endpoint: str) -> str:
    """tcp/10.0.0.1:7447 -> 10.0.0.1; tcp/[::1]:7447 -> ::1."""
    rest = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return rest[1:rest.index("]")]
    return rest.rsplit(":", 1)[0]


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
    # key expressions published best-effort, congestion control "drop" (see CONTROL_STREAMS)
    best_effort: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)  # path -> JSON value, inserted verbatim
    # diagnostics (bench/trace_lockstep.py): every put, receive (callback thread) and hand-over to
    # the owner's loop, with monotonic ns, written as JSON into this folder when the bus closes
    trace_dir: str | None = None
    # how a sample reaches the owner's queue: "thread" (Zenoh-Python's default: a Python thread per
    # subscriber runs the callback) or "direct" (the callback runs on Zenoh's own receiving thread,
    # `Callback(indirect=False)`: one thread hand-over fewer per sample; the callback only enqueues)
    receive: str = "thread"

    def to_zenoh(self) -> "zenoh.Config":
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.multicast:
            cfg.insert_json5("scouting/multicast/interface", json.dumps("lo"))
        cfg.insert_json5("connect/endpoints", json.dumps([link_endpoint(e) for e in self.connect]))
        cfg.insert_json5("listen/endpoints", json.dumps([link_endpoint(e) for e in self.listen]))
        if self.mode == "router" and not self.multicast:
            # a router's open() otherwise spends scouting/delay (500 ms) looking for others to connect to
            # before it returns; without multicast there is nothing to find (its `connect` endpoints are
            # dialled either way): 0.5 s less per router start (a `fleet run` opens two)
            cfg.insert_json5("scouting/delay", json.dumps(0))
        if self.mode == "client" and self.connect:
            # keep retrying while the router comes up instead of failing at open
            cfg.insert_json5("connect/timeout_ms", json.dumps(10000))
        if self.lease_ms:
            cfg.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
            cfg.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVES_PER_LEASE))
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
                         tls: dict | None = None, realtime: bool = True, trace_dir: str | None = None,
                         receive: str = "thread") -> SessionConfig:
    """How a fleet process joins one of its networks: `which` is "fleet" or "mocap"; the
    endpoint defaults to the fleet file's. Mode "client" (through the router; the default),
    or "peer" (direct links between processes, learnt through the router; loopback only:
    each peer listens on 127.0.0.1, with the endpoint's protocol). `realtime`: the control-rate
    streams go best-effort on the fleet network (CONTROL_STREAMS); lockstep (`realtime=False`)
    keeps every sample reliable. `trace_dir`: see SessionConfig."""

    ep = endpoint or (fleet.network.fleet_endpoint if which == "fleet" else fleet.network.mocap_endpoint)
    multicast = fleet.network.multicast
    best_effort = CONTROL_STREAMS if which == "fleet" and realtime else ()
    if mode == "peer" and not tls:
        listen = ("udp/127.0.0.1:0",) if ep.startswith("udp/") else ("tcp/127.0.0.1:0",)
        return SessionConfig(mode="peer", connect=(ep,), listen=listen, multicast=multicast, best_effort=best_effort,
                             trace_dir=trace_dir, receive=receive)
    return client(ep, multicast=multicast, tls=tls, best_effort=best_effort, trace_dir=trace_dir, receive=receive)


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
        self._trace_dir = config.trace_dir
        self.trace: list | None = [] if self._trace_dir else None

    # ------------------------------------------------------------------ data
    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            if any(key_matches(expr, key) for expr in self.config.best_effort):
                pub = self.session.declare_publisher(key, reliability=zenoh.Reliability.BEST_EFFORT,
                                                     congestion_control=zenoh.CongestionControl.DROP)
            else:
                pub = self.session.declare_publisher(key)
            self._publishers[key] = pub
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

        if self.config.receive == "direct":
            return self._keep(self.session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample, indirect=False)))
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

        name = f"{os.getpid()}-{next(_TRACE_SEQ)}.json"  # a process may have two buses (fleet, mocap)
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
        t0 = time.monotonic()
        self.session.close()
        took = time.monotonic() - t0
        if took > 1.0:  # e.g. a TCP link stalled by packet loss (the shutdown watchdog allows 5 s)
            log.warning("session close took %.1f s", took)
        if self.trace is not None:
            self._write_trace()


class BusUnreachable(ConnectionError):
    """A Zenoh session could not be opened: a client found no router at its endpoint (or TLS refused it)."""


def open_bus(config: SessionConfig) -> ZenohBus:
    """A bus on a new Zenoh session; BusUnreachable (naming the endpoints) when it cannot be opened."""
    try:
        return ZenohBus(config)
    except zenoh.ZError as err:
        where = ", ".join(config.connect or config.listen) or "(no endpoint)"
        raise BusUnreachable(f"cannot open a Zenoh {config.mode} session at {where}: {err} (is the router up? "
                             f"with TLS: the right certificates? RUST_LOG=warn tells more)") from None


def init_logging() -> None:
    """Route Zenoh's own log (RUST_LOG) to Python logging, once per process."""
    try:
        zenoh.init_log_from_env_or("error")
    except Exception:
        pass
