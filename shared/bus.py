"""The small bus interface every process talks to, and an in-memory implementation.

Only shared.zenoh_bus opens Zenoh sessions; everything else sees a `Bus`. All
incoming traffic (samples, liveliness changes, queries) becomes an `Event` on the
bus's single queue: callbacks only enqueue, the owner's loop does the work.
"""

from __future__ import annotations

import queue
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Literal

EventKind = Literal["sample", "alive", "gone", "query"]


@dataclass(slots=True)
class Event:
    kind: EventKind
    key: str
    payload: bytes = b""
    t_s: float = field(default_factory=time.monotonic)  # receive time, monotonic clock
    reply: Callable[[str, bytes], None] | None = None  # queries only: reply(key, payload)
    done: Callable[[], None] | None = None  # queries only: finish (sends the final reply)
    attachment: bytes | None = None  # samples only: the sender's attachment, if any


class Handle(ABC):
    @abstractmethod
    def undeclare(self) -> None: ...


class Bus(ABC):
    """What a process may do on a network."""

    def __init__(self) -> None:
        # queue.Queue, not SimpleQueue: SimpleQueue.get(timeout) was seen to hang when a signal
        # arrived during the wait (CPython 3.11), which kept a stopped process alive
        self.events: "queue.Queue[Event]" = queue.Queue()

    @abstractmethod
    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish payload on key; `attachment` (optional metadata bytes, e.g. rmw_zenoh's
        sequence number / timestamp / GID) travels beside the payload, not inside it."""

    @abstractmethod
    def subscribe(self, key_expr: str) -> Handle:
        """Samples matching key_expr arrive as Event('sample') on self.events."""

    @abstractmethod
    def token(self, key: str) -> Handle:
        """Declare a liveliness token."""

    @abstractmethod
    def watch_alive(self, key_expr: str) -> Handle:
        """Liveliness changes under key_expr arrive as Event('alive'/'gone'); current tokens first."""

    @abstractmethod
    def serve(self, key_expr: str) -> Handle:
        """Queries on key_expr arrive as Event('query') with reply()/done()."""

    @abstractmethod
    def query(self, key_expr: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        """Ask queryables; returns (key, payload) replies."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def session_id(self) -> str | None:
        """The network's id of this session (Zenoh: the zid, hex), or None if it has none."""
        return None

    # helpers shared by every implementation -----------------------------------
    def drain(self, max_events: int = 100_000) -> list[Event]:
        """Everything queued now (bounded), without blocking."""
        out = []
        for _ in range(max_events):
            try:
                out.append(self.events.get_nowait())
            except queue.Empty:
                break
        return out

    def next_event(self, timeout_s: float) -> Event | None:
        try:
            return self.events.get(timeout=timeout_s)
        except queue.Empty:
            return None


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style matching of a key against an expression with `*` and `**` chunks."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    head = e[0]
    if head == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    if head == "*" or head == k[0]:
        return _match(e[1:], k[1:])
    return False


# ------------------------------------------------------------------ in-memory


class MemoryNetwork:
    """A shared in-process 'network' that several MemoryBus instances join."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.subs: list[tuple[str, "MemoryBus"]] = []
        self.tokens: dict[str, int] = {}
        self.watchers: list[tuple[str, "MemoryBus"]] = []
        self.queryables: list[tuple[str, "MemoryBus"]] = []
        self.log: list[tuple[str, bytes]] = []  # everything put, for tests
        self.attachments: list[tuple[str, bytes]] = []  # (key, attachment) of puts that had one

    def bus(self) -> "MemoryBus":
        return MemoryBus(self)


class _MemHandle(Handle):
    def __init__(self, undo: Callable[[], None]):
        self._undo = undo
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._undo()


class MemoryBus(Bus):
    def __init__(self, net: MemoryNetwork | None = None):
        super().__init__()
        self.net = net or MemoryNetwork()
        self._handles: list[Handle] = []
        self.closed = False

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        net = self.net
        att = bytes(attachment) if attachment is not None else None
        with net._lock:
            net.log.append((key, bytes(payload)))
            if att is not None:
                net.attachments.append((key, att))
            targets = [b for e, b in net.subs if key_matches(e, key)]
        for b in targets:
            b.events.put(Event("sample", key, bytes(payload), attachment=att))

    def _register(self, lst, item) -> Handle:
        with self.net._lock:
            lst.append(item)

        def undo():
            with self.net._lock:
                if item in lst:
                    lst.remove(item)

        h = _MemHandle(undo)
        self._handles.append(h)
        return h

    def subscribe(self, key_expr: str) -> Handle:
        return self._register(self.net.subs, (key_expr, self))

    def token(self, key: str) -> Handle:
        net = self.net
        with net._lock:
            net.tokens[key] = net.tokens.get(key, 0) + 1
            watchers = [b for e, b in net.watchers if key_matches(e, key)]
        for b in watchers:
            b.events.put(Event("alive", key))

        def undo():
            with net._lock:
                net.tokens[key] -= 1
                gone = net.tokens[key] == 0
                if gone:
                    del net.tokens[key]
                ws = [b for e, b in net.watchers if key_matches(e, key)]
            if gone:
                for b in ws:
                    b.events.put(Event("gone", key))

        h = _MemHandle(undo)
        self._handles.append(h)
        return h

    def watch_alive(self, key_expr: str) -> Handle:
        with self.net._lock:
            current = [k for k in self.net.tokens if key_matches(key_expr, k)]
        h = self._register(self.net.watchers, (key_expr, self))
        for k in current:
            self.events.put(Event("alive", k))
        return h

    def serve(self, key_expr: str) -> Handle:
        return self._register(self.net.queryables, (key_expr, self))

    def query(self, key_expr: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        with self.net._lock:
            targets = [(e, b) for e, b in self.net.queryables if key_matches(e, key_expr) or key_matches(key_expr, e)]
        replies: list[tuple[str, bytes]] = []
        done = threading.Event()
        pending = [len(targets)]
        lock = threading.Lock()

        def finish():
            with lock:
                pending[0] -= 1
                if pending[0] <= 0:
                    done.set()

        for expr, b in targets:
            b.events.put(
                Event("query", key_expr, bytes(payload), reply=lambda k, p: replies.append((k, bytes(p))), done=finish)
            )
        if targets:
            done.wait(timeout_s)
        return list(replies)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for h in reversed(self._handles):
            h.undeclare()
        self._handles.clear()
