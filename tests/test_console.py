"""`fleet console` without a fleet: the state model on hand-made events, the web server's rules
(token, origin, malformed bodies), the WebSocket stream and its slow and flooding clients, the
Foxglove live server, and what the console puts on the networks (operator requests only), all
on the in-memory bus (shared.bus.MemoryNetwork) with a real leader answering requests.

The browser against a real fleet is tests/test_console_browser.py.
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest

aiohttp = pytest.importorskip("aiohttp", reason="the console's web server needs aiohttp (pip install -e '.[console]')")

from console import process as cproc  # noqa: E402
from console.process import Console, ConsoleOptions  # noqa: E402
from console.server import ConsoleServer, FormationBody, parse_host_port  # noqa: E402
from console.state import BUILTIN_SHAPES, DEFAULT_SPACING_FACTOR, ConsoleState  # noqa: E402
from leader.formation import BUILTIN_SHAPES as LEADER_SHAPES  # noqa: E402
from leader.formation import default_spacing  # noqa: E402
from leader.process import Leader  # noqa: E402
from shared.bus import Event, MemoryBus, MemoryNetwork  # noqa: E402
from shared.fleetfile import load_fleet  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.messages import Command, Estop, Formation, MocapFrame, decode, encode  # noqa: E402
from shared.mocap_frames import occluded_subject, world_pose_to_subject  # noqa: E402

from tests.scenarios import PAPER  # noqa: E402


@pytest.fixture(scope="module")
def paper():
    return load_fleet(PAPER)


class TaggedBus(MemoryBus):
    """A MemoryBus that remembers its own puts (to tell the console's apart in the network's log)."""

    def __init__(self, net: MemoryNetwork):
        super().__init__(net)
        self.mine: list[tuple[str, bytes]] = []

    def put(self, key, payload, attachment=None):
        self.mine.append((key, bytes(payload)))
        super().put(key, payload, attachment)


def frame_payload(fleet, n: int, poses: dict[int, tuple[float, float, float]], *, step: int | None, t_s: float,
                  occluded=()) -> bytes:
    subjects = []
    for rid, (x, y, th) in sorted(poses.items()):
        name = "robot0" if rid == 0 else fleet.robot(rid).subject
        subjects.append(occluded_subject(name) if rid in occluded else world_pose_to_subject(name, x, y, th))
    return encode(MocapFrame(frame_number=n, frame_rate_hz=fleet.rate_hz, timestamp_s=t_s, step=step,
                             subjects=subjects))


def on_slots(fleet, lead=(0.0, 0.0), offsets=None, moved=None) -> dict[int, tuple[float, float, float]]:
    offsets = offsets or fleet.active_offsets()
    moved = moved or {}
    poses = {0: (lead[0], lead[1], 0.0)}
    for rid, (dx, dy) in offsets.items():
        mx, my = moved.get(rid, (0.0, 0.0))
        poses[rid] = (lead[0] + dx + mx, lead[1] + dy + my, 0.1 * rid)
    return poses


def status_event(keys: Keys, role: str, rid: int | None, body: dict, t: float) -> Event:
    return Event("sample", keys.status_of(role, rid), json.dumps(body).encode(), t_s=t)


# ------------------------------------------------------------------ the state model


def test_the_consoles_shape_list_is_the_leaders(paper):
    assert BUILTIN_SHAPES == LEADER_SHAPES
    assert DEFAULT_SPACING_FACTOR * paper.avoidance.d_s == default_spacing(paper)


def test_state_poses_errors_slots_close_pairs_and_the_formation_switch(paper):
    keys = Keys(paper.name)
    st = ConsoleState(paper)
    d_s = paper.avoidance.d_s
    # 3 is 0.1 m off its slot; 5 is moved next to 4 (closer than d_s)
    moved = {3: (0.1, 0.0), 5: (-0.6 + 0.15, 0.0)}
    for k in range(0, 51):
        st.on_frame(frame_payload(paper, k + 1, on_slots(paper, lead=(0.01 * k, 0.0), moved=moved),
                                  step=k, t_s=k * paper.dt_s), t=100.0 + 0.02 * k)
        st.tick(100.0 + 0.02 * k)
    now = 101.0
    s = st.snapshot(now)
    assert s["time"]["mode"] == "lockstep" and s["time"]["step"] == 50 and s["time"]["time_s"] == pytest.approx(1.0)
    by = {r["id"]: r for r in s["robots"]}
    assert by[0]["role"] == "leader" and by[0]["x_m"] == pytest.approx(0.5) and by[0]["slot_m"] is None
    assert by[1]["slot_m"] == pytest.approx([0.5 + 0.6, 0.0]) and by[1]["formation_error_m"] == pytest.approx(0.0)
    assert by[3]["formation_error_m"] == pytest.approx(0.1, abs=1e-4)
    assert by[5]["formation_error_m"] == pytest.approx(0.45, abs=1e-4)
    assert by[1]["group"] == "A" and by[3]["group"] == "B"
    assert [(p["a"], p["b"]) for p in s["close_pairs"]] == [(4, 5)]
    assert s["close_pairs"][0]["distance_m"] == pytest.approx(0.15, abs=1e-4) and 0.15 < d_s
    assert s["errors"]["max_m"] == pytest.approx(0.45, abs=1e-4)
    assert s["formation"]["name"] == "rectangle" and s["formation"]["version"] == 0
    # an occluded robot keeps its last pose (never the origin) and says it is occluded
    st.on_frame(frame_payload(paper, 60, on_slots(paper, lead=(0.5, 0.0), moved=moved), step=51, t_s=51 * paper.dt_s,
                              occluded=(2,)), t=now)
    by = {r["id"]: r for r in st.snapshot(now)["robots"]}
    assert by[2]["occluded"] and by[2]["x_m"] == pytest.approx(0.5) and by[2]["y_m"] == pytest.approx(-0.6)

    # a formation announced for step 100: pending until the frames reach it, then active
    line = Formation(name="line", version=1, activation_step=100, activation_time_s=2.0,
                     offsets_m=dict(paper.formations.shapes["line"]))
    st.on_event(Event("sample", keys.formation, encode(line), t_s=now))
    s = st.snapshot(now)
    assert s["formation"]["version"] == 0 and s["formation"]["pending"]["version"] == 1
    st.on_frame(frame_payload(paper, 61, on_slots(paper, lead=(0.5, 0.0)), step=100, t_s=2.0), t=now + 1)
    s = st.snapshot(now + 1)
    assert s["formation"]["name"] == "line" and s["formation"]["pending"] is None
    by = {r["id"]: r for r in s["robots"]}
    # robots still on the rectangle: robot 2's slot is now (0.5 + 1.2, 0) and it sits at (0.5, -0.6)
    assert by[2]["slot_m"] == pytest.approx([1.7, 0.0])
    assert by[2]["formation_error_m"] == pytest.approx(math.hypot(1.2, 0.6), abs=1e-4)


def test_state_history_trails_and_deltas(paper):
    st = ConsoleState(paper, history_dt_s=0.25, window_s=10.0, trail_s=5.0)
    for k in range(0, 601):  # 12 s of lockstep at 50 Hz
        st.on_frame(frame_payload(paper, k + 1, on_slots(paper, lead=(0.01 * k, 0.0)), step=k, t_s=k * paper.dt_s),
                    t=float(k))
        st.tick(float(k))
    h = st.snapshot(600.0)["history"]
    assert h["complete"] and h["trail_s"] == 5.0 and h["window_s"] == 10.0
    assert h["t_s"][-1] == pytest.approx(12.0) and h["t_s"][0] >= 2.0 - 1e-9  # only the last 10 s are kept
    # one sample per 0.25 s of fleet time: the first frame at or past each multiple (frames every 0.02 s)
    assert all(0.24 - 1e-9 <= b - a <= 0.27 + 1e-9 for a, b in zip(h["t_s"], h["t_s"][1:])), h["t_s"]
    n = len(h["t_s"])
    assert h["seq_last"] == h["seq_first"] + n - 1
    assert h["x_m"]["0"][-1] == pytest.approx(6.0) and len(h["error_m"]["5"]) == n
    last = h["seq_last"]
    for k in range(601, 626):  # 0.5 s more: two samples
        st.on_frame(frame_payload(paper, k + 1, on_slots(paper, lead=(0.01 * k, 0.0)), step=k, t_s=k * paper.dt_s),
                    t=float(k))
        st.tick(float(k))
    d = st.snapshot(626.0, history_since=last)["history"]
    assert not d["complete"] and d["seq_first"] == last + 1 and d["t_s"] == pytest.approx([12.26, 12.5])


def test_state_realtime_time_is_the_leaders_step(paper):
    keys = Keys(paper.name)
    st = ConsoleState(paper)
    wall = 1.8e9
    st.on_frame(frame_payload(paper, 1, on_slots(paper), step=None, t_s=wall), t=10.0)
    s = st.snapshot(10.5)
    assert s["time"]["mode"] == "realtime" and s["time"]["time_base"] == "first_frame"
    assert s["time"]["time_s"] == pytest.approx(0.5)
    st.on_event(status_event(keys, "leader", None, {"role": "leader", "id": 0, "step": 500, "estop": False,
                                                    "formation_version": 0}, 11.0))
    s = st.snapshot(11.2)
    assert s["time"]["time_base"] == "leader" and s["time"]["step"] == 510
    assert s["time"]["time_s"] == pytest.approx(510 * paper.dt_s)
    assert st.snapshot(30.0)["time"]["step"] == 500 + 2 * 50  # extrapolated 2 s at most
    assert s["estop"]["leader_engaged"] is False


def test_state_rates_from_tick_counters_where_a_status_says_zero(paper):
    keys = Keys(paper.name)
    st = ConsoleState(paper)
    st.on_event(status_event(keys, "agent", 2, {"role": "agent", "robot": 2, "rate_hz": 0.0, "ticks": 1000}, 10.0))
    st.on_event(status_event(keys, "agent", 2, {"role": "agent", "robot": 2, "rate_hz": 0.0, "ticks": 1137}, 10.5))
    st.on_event(status_event(keys, "agent", 3, {"role": "agent", "robot": 3, "rate_hz": 49.5, "ticks": 10}, 10.5))
    by = {r["id"]: r for r in st.snapshot(10.6)["robots"]}
    assert by[2]["rate_hz"] == pytest.approx(274.0) and by[3]["rate_hz"] == pytest.approx(49.5)


def test_state_commands_zero_reasons_estop_and_malformed_input(paper):
    keys = Keys(paper.name)
    st = ConsoleState(paper)
    for rid in [0] + paper.follower_ids:
        st.on_event(Event("alive", keys.alive("leader" if rid == 0 else "agent", rid), t_s=1.0))
        st.on_event(Event("sample", keys.cmd(rid), encode(Command(robot=rid, step=1, time_s=0.02, v_mps=0.1,
                                                                  omega_radps=0.0)), t_s=1.0))
    s = st.snapshot(1.1)
    assert not s["estop"]["all_commands_zero"] and all(r["zero_reason"] is None for r in s["robots"])
    for rid in [0] + paper.follower_ids:
        st.on_event(Event("sample", keys.cmd(rid), encode(Command(robot=rid, step=2, time_s=0.04, v_mps=0.0,
                                                                  omega_radps=0.0, reason="estop")), t_s=1.2))
        if rid:
            st.on_event(status_event(keys, "agent", rid, {"role": "agent", "robot": rid, "estop": True}, 1.2))
    st.on_event(Event("sample", keys.estop, encode(Estop(engaged=True, source="leader")), t_s=1.2))
    s = st.snapshot(1.3)
    assert s["estop"]["all_commands_zero"] and s["estop"]["leader_engaged"] is True
    assert s["estop"]["agents_engaged"] == paper.follower_ids
    assert {r["zero_reason"] for r in s["robots"]} == {"estop"} and all(r["up"] for r in s["robots"])
    # an operator's estop (source cli/console) is not the leader's latched state
    st.on_event(Event("sample", keys.estop, encode(Estop(engaged=False, source="cli")), t_s=1.4))
    assert st.snapshot(1.4)["estop"]["leader_engaged"] is True
    # malformed input is counted, never raised
    st.on_frame(b"{nonsense", t=2.0)
    st.on_event(Event("sample", keys.cmd(3), encode(Command(robot=4, step=1, time_s=0.0, v_mps=1.0,
                                                            omega_radps=0.0)), t_s=2.0))
    st.on_event(Event("sample", keys.cmd(3), b"\xff\xfe", t_s=2.0))
    st.on_event(Event("sample", keys.formation, b"[]", t_s=2.0))
    st.on_event(Event("sample", keys.status_of("agent", 3), b"not json", t_s=2.0))
    assert sum(st.rejected.values()) == 5, st.rejected
    # statuses are free-form JSON: wrong types and non-finite numbers are dropped, never met downstream
    hostile = {"role": "agent", "robot": 3, "rate_hz": float("nan"), "sense_age_s": "old", "ref_age_s": [1],
               "estop": "yes", "group": 7, "health": {"x": 1}, "formation_version": 1e400}
    st.on_event(Event("sample", keys.status_of("agent", 3), json.dumps(hostile).encode(), t_s=2.0))
    st.on_event(Event("sample", keys.status_of("leader"), json.dumps(
        {"role": "leader", "step": "many", "pending": {"version": "x"}, "formation_version": 2,
         "estop": None}).encode(), t_s=2.0))
    st.on_event(Event("sample", keys.status_of("bridge"), json.dumps(
        {"role": "bridge", "ages_s": [1, 2], "missing": "all", "frames": float("inf")}).encode(), t_s=2.0))
    st.on_event(Event("sample", keys.status_of("world"), json.dumps({"role": "world", "time_s": "t"}).encode(),
                      t_s=2.0))
    snap = st.snapshot(2.0)
    json.dumps(snap, allow_nan=False)  # still valid JSON
    r3 = next(r for r in snap["robots"] if r["id"] == 3)
    assert r3["rate_hz"] is None and r3["data_age_s"] is None and r3["estop"] is None and r3["group"] == "B"


# ------------------------------------------------------------------ a console on the in-memory bus


class Rig:
    """A console on two MemoryNetworks, with a real leader (serving requests, its step set by hand)
    and a feeder of lockstep frames; what each of them put is told apart from the console's."""

    def __init__(self, fleet, *, foxglove: bool = False, token: str | None = None, frames: bool = True):
        self.fleet, self.keys = fleet, Keys(fleet.name)
        self.fleet_net, self.mocap_net = MemoryNetwork(), MemoryNetwork()
        self.leader_bus = TaggedBus(self.fleet_net)
        self.inject = TaggedBus(self.fleet_net)
        self.frames = TaggedBus(self.mocap_net)
        self.leader = Leader(fleet, self.leader_bus, mode="lockstep")
        self.leader.clock.k = 1000
        opts = ConsoleOptions(http_port=0, token=token, foxglove=("127.0.0.1", 0) if foxglove else None)
        self.console = Console(fleet, self.fleet_net.bus(), self.mocap_net.bus(), opts)
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.url = self.fox_url = None
        self.threads = []
        self.with_frames = frames
        self.step = 1000

    def __enter__(self):
        self.leader.declare()
        for rid in self.fleet.follower_ids:
            self.inject.token(self.keys.alive("agent", rid))

        def serve_leader():
            while not self.stop.is_set():
                ev = self.leader_bus.next_event(0.05)
                if ev is not None:
                    self.leader.handle(ev)

        def feed_frames():
            n = 0
            while not self.stop.is_set() and n < 60_000:  # bounded: 20 min at 50 Hz
                n += 1
                self.step += 1
                self.leader.clock.k = self.step
                self.leader.activate_due()
                poses = on_slots(self.fleet, lead=(0.002 * n, 0.0), offsets=self.leader.formation.offsets_m)
                self.frames.put(self.keys.frames, frame_payload(self.fleet, n, poses, step=self.step,
                                                                t_s=self.step * self.fleet.dt_s))
                self.stop.wait(0.02)

        def run_console():
            self.result = self.console.run(self.stop, self._on_ready)

        self.threads = [threading.Thread(target=serve_leader, daemon=True),
                        threading.Thread(target=run_console, daemon=True)]
        if self.with_frames:
            self.threads.append(threading.Thread(target=feed_frames, daemon=True))
        for t in self.threads:
            t.start()
        assert self.ready.wait(20), "the console did not come up"
        return self

    def _on_ready(self, url, fox_url):
        self.url, self.fox_url = url, fox_url
        self.ready.set()

    def __exit__(self, *exc):
        self.stop.set()
        for t in self.threads:
            t.join(15)
        assert not any(t.is_alive() for t in self.threads)

    def console_puts(self, net: MemoryNetwork, *others: TaggedBus) -> list[tuple[str, bytes]]:
        left = collections.Counter(net.log)
        for b in others:
            left -= collections.Counter(b.mine)
        return sorted(left.elements())


def http(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None,
         timeout: float = 10.0) -> tuple[int, bytes, dict]:
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as err:
        return err.code, err.read(), dict(err.headers)


def post(url: str, data, headers: dict | None = None) -> tuple[int, dict]:
    body = data if isinstance(data, bytes) else json.dumps(data).encode()
    status, raw, _ = http(url, "POST", body, {"Content-Type": "application/json", **(headers or {})})
    return status, json.loads(raw) if raw else {}


def wait_for(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_the_console_puts_nothing_but_operator_requests(paper):
    keys = Keys(paper.name)
    with Rig(paper) as rig:
        base = rig.url
        for path in ("", "static/app.js", "static/style.css", "api/state", "api/server"):
            status, raw, headers = http(base + path)
            assert status == 200, (path, raw[:200])
        wait_for(lambda: json.loads(http(base + "api/state")[1])["time"]["step"] is not None, 10, "frames")
        s = json.loads(http(base + "api/state")[1])
        assert {r["id"] for r in s["robots"]} == {0, 1, 2, 3, 4, 5} and s["history"]["complete"]

        status, out = post(base + "api/formation", {"name": "column", "spacing_m": 0.1})
        assert status == 409 and not out["accepted"] and "closer than d_s" in out["reason"], out
        status, out = post(base + "api/formation", {"name": "wedge", "spacing_m": 0.5})
        assert status == 200 and out["accepted"] and out["formation"]["version"] == 1, out
        assert out["formation"]["activation_step"] > 1000
        for bad in (b"{nonsense", {"name": "line", "bogus": 1}, {"name": "grid", "spacing_m": -1.0}):
            status, out = post(base + "api/formation", bad)
            assert status == 400 and out["error"], out
        status, out = post(base + "api/estop", {})
        assert status == 200 and out["engaged"] and out["leader_latched"] is True, out
        status, out = post(base + "api/resume", b"")
        assert status == 200 and not out["engaged"] and out["leader_latched"] is False, out
        wait_for(lambda: json.loads(http(base + "api/state")[1])["formation"]["last_reply"] is not None, 5, "reply")
        wait_for(lambda: json.loads(http(base + "api/state")[1])["formation"]["version"] == 1, 10, "activation")
    mine = rig.console_puts(rig.fleet_net, rig.leader_bus, rig.inject)
    assert mine, "the console put nothing at all (its estops?)"
    assert {k for k, _ in mine} == {keys.estop}, {k for k, _ in mine}
    estops = [decode(Estop, p) for _, p in mine]
    assert all(isinstance(m, Estop) and m.source == "console" for m in estops)
    assert sorted(m.engaged for m in estops) == [False] * 3 + [True] * 3
    assert rig.console_puts(rig.mocap_net, rig.frames) == []  # nothing at all on the mocap network
    assert set(rig.fleet_net.tokens) == {keys.alive("agent", i) for i in paper.follower_ids} | {keys.alive_of("leader")}


def test_an_estop_never_waits_behind_a_resume_nor_is_undone_by_an_earlier_one(paper):
    from console.ops import EstopSender

    keys = Keys(paper.name)
    net = MemoryNetwork()
    sender = EstopSender(TaggedBus(net), keys)
    resume = threading.Thread(target=sender.send, args=(False,), kwargs={"repeats": 3, "interval_s": 0.2})
    resume.start()
    time.sleep(0.05)
    t0 = time.monotonic()
    times = sender.send(True, repeats=3, interval_s=0.02)
    took = time.monotonic() - t0
    resume.join(5)
    sent = [decode(Estop, p).engaged for k, p in net.log if k == keys.estop]
    assert took < 0.15 and len(times) == 3, took  # its first put at once, not after the resume's repeats
    assert sent == [False, True, True, True], sent  # the resume's repeats ended: the last word is the estop


# ------------------------------------------------------------------ the server's rules


class StubBackend:
    def __init__(self):
        self.calls: list = []

    def snapshot_json(self) -> bytes:
        return json.dumps({"type": "state", "history": {"complete": True}}).encode()

    def request_formation(self, request):
        self.calls.append(("formation", request))
        return 200, {"accepted": True}

    def request_estop(self, engaged):
        self.calls.append(("estop", engaged))
        return 200, {"engaged": engaged}


@pytest.fixture
def stub_server():
    servers = []

    def make(**kw):
        backend = StubBackend()
        srv = ConsoleServer("127.0.0.1", 0, backend, **kw).start()
        servers.append(srv)
        return srv, backend, f"http://127.0.0.1:{srv.port}/"

    yield make
    for s in servers:
        s.stop()


async def _ws_status(url: str, headers: dict | None = None) -> int:
    async with aiohttp.ClientSession() as session:
        try:
            async with session.ws_connect(url, headers=headers or {}) as ws:
                await ws.receive(timeout=5)
                return 101
        except aiohttp.WSServerHandshakeError as err:
            return err.status


def test_with_a_token_every_request_without_it_gets_401(stub_server):
    srv, backend, base = stub_server(token="s3cret-t0ken")
    for path in ("", "static/app.js", "api/state", "api/server"):
        assert http(base + path)[0] == 401, path
        assert http(base + path, headers={"Authorization": "Bearer wrong"})[0] == 401, path
    for path in ("api/formation", "api/estop", "api/resume"):
        assert post(base + path, {"name": "line"} if "formation" in path else {})[0] == 401, path
    assert asyncio.run(_ws_status(base.replace("http", "ws") + "ws")) == 401
    assert backend.calls == []
    good = {"Authorization": "Bearer s3cret-t0ken"}
    assert http(base + "api/state", headers=good)[0] == 200
    assert post(base + "api/estop", {}, good)[0] == 200 and backend.calls == [("estop", True)]
    assert asyncio.run(_ws_status(base.replace("http", "ws") + "ws", good)) == 101
    # the page's URL carries it once: the answer sets an HttpOnly cookie that serves from then on
    status, _, headers = http(base + "?token=s3cret-t0ken")
    assert status == 200 and "fleet_console_token=s3cret-t0ken" in headers.get("Set-Cookie", "")
    assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    cookie = {"Cookie": "fleet_console_token=s3cret-t0ken"}
    assert http(base + "static/app.js", headers=cookie)[0] == 200
    assert asyncio.run(_ws_status(base.replace("http", "ws") + "ws", cookie)) == 101
    assert srv.url.endswith("/?token=s3cret-t0ken")


def test_any_host_but_127_0_0_1_needs_a_token(paper):
    with pytest.raises(ValueError, match="token"):
        ConsoleServer("0.0.0.0", 0, StubBackend())
    said = []
    assert cproc.main(paper, http="0.0.0.0:0", say=said.append) == 2 and "--token" in said[0]
    assert cproc.main(paper, http="127.0.0.1:0", foxglove="0.0.0.0:0", say=said.append) == 2
    assert "Foxglove" in said[-1]
    assert parse_host_port("[::1]:80", 1) == ("::1", 80) and parse_host_port("h", 7) == ("h", 7)
    with pytest.raises(ValueError):
        parse_host_port("h:x", 1)


def test_cross_site_requests_are_refused(stub_server):
    srv, backend, base = stub_server()
    evil = {"Origin": "http://evil.example"}
    assert post(base + "api/estop", {}, evil)[0] == 403
    assert post(base + "api/resume", {}, evil)[0] == 403
    assert asyncio.run(_ws_status(base.replace("http", "ws") + "ws", evil)) == 403
    # DNS rebinding: a page of another name that resolves here
    assert http(base + "api/state", headers={"Host": f"evil.example:{srv.port}"})[0] == 403
    # a form or a text/plain fetch (no CORS preflight) cannot post: JSON only
    status, raw, _ = http(base + "api/resume", "POST", b"{}", {"Content-Type": "text/plain"})
    assert status == 400 and b"application/json" in raw
    assert backend.calls == []
    same = {"Origin": base.rstrip("/")}
    assert post(base + "api/resume", {}, same)[0] == 200 and backend.calls == [("estop", False)]
    status, _, headers = http(base)
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"] and headers["X-Frame-Options"] == "DENY"


@pytest.mark.parametrize("path, body, reason", [
    ("api/formation", b"{nonsense", "not valid JSON"),
    ("api/formation", b"[1, 2]", "JSON object"),
    ("api/formation", b"{}", "give a formation"),
    ("api/formation", {"name": 5}, "name"),
    ("api/formation", {"name": "line", "bogus": 1}, "bogus"),
    ("api/formation", {"name": "grid", "spacing_m": -1}, "spacing_m"),
    ("api/formation", b'{"name": "grid", "spacing_m": NaN}', "spacing_m"),
    ("api/formation", {"name": "grid", "spacing_m": 1e400}, "spacing_m"),
    ("api/formation", {"offsets_m": {"x": [1, 2]}}, "offsets_m"),
    ("api/formation", {"offsets_m": {"1": [1]}}, "offsets_m"),
    ("api/formation", {"offsets_m": {"1": [1, 2]}, "spacing_m": 0.5}, "spacing_m"),
    ("api/estop", {"engaged": False}, "engaged"),
    ("api/estop", b"[]", "JSON object"),
    ("api/resume", b"\xff\xfe", "not valid JSON"),
])
def test_a_malformed_post_gets_400_with_the_reason_and_changes_nothing(stub_server, path, body, reason):
    srv, backend, base = stub_server()
    status, out = post(base + path, body)
    assert status == 400 and reason in out["error"], out
    assert backend.calls == []


def test_formation_bodies_become_requests():
    assert FormationBody(name="grid", spacing_m=0.5).request().spacing_m == 0.5
    assert FormationBody.model_validate({"offsets_m": {"1": [0.6, 0.0]}}).request().offsets_m == {1: (0.6, 0.0)}


# ------------------------------------------------------------------ the WebSocket stream


def _raw_ws_that_never_reads(port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads a byte."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(5)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n" % port)
    head = b""
    while b"\r\n\r\n" not in head and len(head) < 4096:
        head += s.recv(1)  # only the handshake's answer, byte by byte
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def test_the_stream_keeps_its_rate_while_slow_and_flooding_clients_are_dropped(paper):
    with Rig(paper) as rig:
        port = rig.console.server.port
        ws_url = f"ws://127.0.0.1:{port}/ws"

        async def scenario():
            arrivals: list[tuple[float, dict]] = []
            async with aiohttp.ClientSession() as session:
                good = await session.ws_connect(ws_url)

                async def read_good(seconds: float):
                    deadline = time.monotonic() + seconds
                    while time.monotonic() < deadline:
                        msg = await good.receive(timeout=2.0)
                        assert msg.type == aiohttp.WSMsgType.TEXT, msg
                        arrivals.append((time.monotonic(), json.loads(msg.data)))

                await read_good(2.0)
                # a flood: 200 messages as fast as it can
                flood = await session.ws_connect(ws_url)
                flood_task = asyncio.ensure_future(read_good(3.0))
                for n in range(200):
                    try:
                        await flood.send_str('{"op": "spam", "n": %d}' % n)
                    except (ConnectionError, RuntimeError):
                        break
                await flood_task
                # what the server had sent before it dropped the flood (its state, deltas) may still be
                # buffered ahead of the close: read past it, within 5 s and 100 messages
                ended = (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR)
                flood_msg, t_end = None, time.monotonic() + 5.0
                for _ in range(100):
                    flood_msg = await flood.receive(timeout=max(0.1, t_end - time.monotonic()))
                    if flood_msg.type in ended or flood.closed or time.monotonic() > t_end:
                        break
                    assert flood_msg.type == aiohttp.WSMsgType.TEXT, flood_msg
                assert flood_msg.type in ended or flood.closed, flood_msg
                # a client that never reads: dropped once its buffers fill, the others unaffected
                stuck = await asyncio.get_running_loop().run_in_executor(None, _raw_ws_that_never_reads, port)
                try:
                    t0 = time.monotonic()
                    dropped_at = None
                    while time.monotonic() - t0 < 40:
                        await read_good(1.0)
                        if rig.console.server.counters["ws_dropped_slow"] >= 1:
                            dropped_at = time.monotonic() - t0
                            break
                    assert dropped_at is not None, rig.console.server.counters
                    await read_good(2.0)
                finally:
                    stuck.close()
                await good.close()
            return arrivals, dropped_at

        arrivals, dropped_at = asyncio.run(scenario())
        counters = dict(rig.console.server.counters)
    assert counters["ws_dropped_flood"] == 1 and counters["ws_dropped_slow"] == 1, counters
    first = arrivals[0][1]
    assert first["history"]["complete"] and first["type"] == "state"
    assert all(not m["history"]["complete"] for _, m in arrivals[1:])
    times = [t for t, _ in arrivals]
    gaps = [b - a for a, b in zip(times, times[1:])]
    span = times[-1] - times[0]
    rate = (len(times) - 1) / span
    print(f"\nstream: {rate:.1f} messages/s over {span:.1f} s, largest gap {1e3 * max(gaps):.0f} ms; "
          f"the client that never read was dropped after {dropped_at:.1f} s; counters {counters}")
    assert rate >= 10.0 and max(gaps) < 0.5, (rate, max(gaps))
    # the deltas chain: after the whole history, every sample arrives (at most twice: the first delta may
    # repeat what the whole history had), in order, none missing
    got: list[int] = []
    for _, m in arrivals:
        h = m["history"]
        got += [q for q in range(h["seq_first"], h["seq_first"] + len(h["t_s"])) if not got or q > got[-1]]
    assert len(got) > 20 and got == list(range(got[0], got[-1] + 1))


# ------------------------------------------------------------------ Foxglove live


def test_foxglove_live_channels_parameter_and_services(paper):
    pytest.importorskip("foxglove", reason="the Foxglove live stream needs foxglove-sdk")
    from tests.foxglove_client import FoxgloveClient

    keys = Keys(paper.name)
    with Rig(paper, foxglove=True) as rig:
        async def scenario():
            async with aiohttp.ClientSession() as session:
                c = await FoxgloveClient.connect(session, rig.fox_url)
                assert await c.pump(5.0, lambda: len(c.channels) >= 3 and len(c.services) >= 2)
                topics = {ch["topic"]: ch for ch in c.channels.values()}
                assert topics["/fleet/poses"]["schemaName"] == "foxglove.PosesInFrame"
                assert topics["/fleet/scene"]["schemaName"] == "foxglove.SceneUpdate"
                assert topics["/fleet/errors"]["encoding"] == "json"
                assert {"parameters", "services", "time"} <= set(c.server_info["capabilities"])
                subs = {t: await c.subscribe(t) for t in topics}
                assert await c.pump(5.0, lambda: all(len(c.messages.get(s, [])) >= 3 for s in subs.values())
                                    and len(c.times) >= 3)
                t_log, payload = c.messages[subs["/fleet/errors"]][-1]
                err = json.loads(payload)
                assert {f["id"] for f in err["followers"]} == set(paper.follower_ids)
                # lockstep: log times and the broadcast time are simulated time
                assert t_log == round(err["time_s"] * 1e9) and abs(c.times[-1] - t_log) < 5e8
                assert abs(c.times[-1] / 1e9 - rig.step * paper.dt_s) < 1.0

                await c.set_parameters([{"name": "formation_spacing_m", "value": 0.1, "type": "float64"},
                                        {"name": "formation", "value": "column"}], "refuse")
                assert await c.pump(8.0, lambda: "refuse" in c.param_replies)
                got = {p["name"]: p.get("value") for p in c.param_replies["refuse"]}
                assert got["formation"] == "rectangle" and got["formation_reply"].startswith("refused:")
                assert "closer than d_s" in got["formation_reply"]
                await c.set_parameters([{"name": "formation_spacing_m", "value": 0.5, "type": "float64"},
                                        {"name": "formation", "value": "wedge"}], "accept")
                assert await c.pump(8.0, lambda: "accept" in c.param_replies)
                got = {p["name"]: p.get("value") for p in c.param_replies["accept"]}
                assert got["formation"] == "wedge" and got["formation_version"] == 1, got
                assert got["formation_reply"].startswith("accepted: 'wedge' version 1")

                replies = {}
                for name in ("/fleet/estop", "/fleet/resume"):
                    call = await c.call(name)
                    assert await c.pump(8.0, lambda: call in c.responses or call in c.failures)
                    assert call in c.responses, c.failures
                    replies[name] = json.loads(c.responses[call])
                return replies

        replies = asyncio.run(scenario())
    assert replies["/fleet/estop"]["success"] and replies["/fleet/estop"]["leader_latched"] is True
    assert replies["/fleet/resume"]["success"] and replies["/fleet/resume"]["leader_latched"] is False
    mine = rig.console_puts(rig.fleet_net, rig.leader_bus, rig.inject)
    assert {k for k, _ in mine} == {keys.estop} and len(mine) == 6


# ------------------------------------------------------------------ a secured fleet


@pytest.mark.integration
def test_the_console_joins_a_secured_fleet_as_the_operator(paper, tmp_path):
    """`fleet run --secure --console` (mutual TLS + the generated ACL; the harness starts `fleet console`
    with `--certs` and announces its URL): it sees who is up and their statuses, the poses (mocap network)
    and every robot's command (the operator identity's read grant on cmd/*); its formation request and its
    estop and resume reach the leader."""
    from deploy.harness import Harness, RunOptions, free_tcp_endpoint
    from tests.scenarios import steady_initial, write_initial

    initial = write_initial(tmp_path / "initial.json", steady_initial(paper))
    said: list[str] = []
    h = Harness(PAPER, RunOptions(mode="realtime", duration_s=300.0, seed=0, initial_path=initial, secure=True,
                                  fleet_endpoint=free_tcp_endpoint(), mocap_endpoint=free_tcp_endpoint(),
                                  progress=False, workdir=tmp_path / "work", console_http="127.0.0.1:0",
                                  announce=said.append))
    out: dict = {}
    runner = threading.Thread(target=lambda: out.setdefault("summary", h.run()), daemon=True)
    runner.start()
    try:
        wait_for(lambda: [x for x in said if x.startswith("console: ")], 90, "the console's URL announced")
        url = next(x for x in said if x.startswith("console: ")).removeprefix("console: ")
        assert url.startswith("http://127.0.0.1:"), said
        assert h.fleet_ep.startswith("tls/")

        def up():
            s = json.loads(http(url + "api/state")[1])
            return all(r["up"] and r["x_m"] is not None and r["cmd"] is not None for r in s["robots"]) and s

        wait_for(up, 180, "every process up, every pose and every robot's command seen, through the ACL")
        status, rep = post(url + "api/formation", {"name": "grid", "spacing_m": 0.1})  # a query of the leader
        assert status == 409 and "closer than d_s" in rep["reason"], rep
        status, rep = post(url + "api/estop", {})
        assert status == 200 and rep["leader_latched"] is True, rep
        wait_for(lambda: json.loads(http(url + "api/state")[1])["estop"]["agents_engaged"] == paper.follower_ids, 10,
                 "every agent's status showing the estop")
        status, rep = post(url + "api/resume", {})
        assert status == 200 and rep["leader_latched"] is False, rep
    finally:
        h.request_stop()
        runner.join(90)
    assert not runner.is_alive()
    codes = out["summary"]["exit_codes"]
    assert "console" in codes and all(code == 0 for code in codes.values()), codes


def test_the_cli_refuses_unsafe_options_before_joining_anything():
    from typer.testing import CliRunner

    from deploy.cli import app

    class Flat:  # the output without rich's boxes and line wrapping
        def __init__(self, r):
            self.exit_code, self.output = r.exit_code, " ".join(r.output.replace("│", " ").split())

    def invoke(*args):
        return Flat(CliRunner().invoke(app, ["console", str(PAPER), *args]))

    r = invoke("--http", "0.0.0.0:8765")
    assert r.exit_code == 2 and "needs --token" in r.output, r.output
    r = invoke("--foxglove", "--http", "10.1.2.3:0")  # a bare --foxglove takes its default, not the next option
    assert r.exit_code == 2 and "needs --token" in r.output, r.output
    r = invoke("--http", "127.0.0.1:0", "--foxglove", "0.0.0.0:9000")
    assert r.exit_code == 2 and "Foxglove server has no authentication" in r.output, r.output
    r = Flat(CliRunner().invoke(app, ["console", "--foxglove", "0.0.0.0:9000", str(PAPER)]))  # either side of FLEET
    assert r.exit_code == 2 and "Foxglove server has no authentication" in r.output, r.output
    r = invoke("127.0.0.1:9000")
    assert r.exit_code == 2 and "belongs after --foxglove" in r.output, r.output
    r = invoke("--http", "127.0.0.1:x")
    assert r.exit_code == 2 and "port" in r.output, r.output
    r = invoke("--certs", "/nonexistent")
    assert r.exit_code == 2 and "operator.pem" in r.output, r.output


def test_the_consoles_sessions_take_at_most_their_rate_of_commands_and_frames(paper):
    """Zenoh ingress downsampling (console.process.console_sessions), on real sessions through a router:
    200 commands/s per robot and 200 frames/s arrive as about 10 and 25 per second; other keys untouched."""
    from deploy.harness import free_tcp_endpoint
    from shared.zenoh_bus import client, fleet_session_config, open_bus, router

    keys = Keys(paper.name)
    ep = free_tcp_endpoint()
    fleet_cfg, mocap_cfg = cproc.console_sessions(paper, fleet_session_config(paper, ep, "fleet"),
                                                  fleet_session_config(paper, ep, "mocap"))
    with open_bus(router(ep)) as _r, open_bus(client(ep)) as pub, open_bus(fleet_cfg) as fb, open_bus(mocap_cfg) as mb:
        fb.subscribe(keys.cmd("*"))
        fb.subscribe(keys.status_all)
        mb.subscribe(keys.frames)
        fb.watch_alive(keys.alive_all)
        probe = pub.token(keys.alive("agent", 1))  # liveliness: a declaration both ways, proves the routes are up
        wait_for(lambda: any(e.kind == "alive" for e in fb.drain()), 10, "the console's session joined")
        probe.undeclare()
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2.0 and n < 1000:
            n += 1
            for rid in (1, 2):
                pub.put(keys.cmd(rid), b"{}")
            pub.put(keys.frames, b"{}")
            pub.put(keys.status_of("agent", 1), b"{}")
            time.sleep(0.005)
        span = time.monotonic() - t0
        time.sleep(0.3)
        got = collections.Counter(e.key for e in fb.drain() + mb.drain() if e.kind == "sample")
    per_s = {k: v / span for k, v in got.items()}
    assert n / span > 100, n / span  # the publisher did send fast
    for rid in (1, 2):
        assert 5 <= per_s[keys.cmd(rid)] <= 11, per_s
    assert 12 <= per_s[keys.frames] <= 26, per_s
    assert got[keys.status_of("agent", 1)] >= 0.9 * n, (got, n)  # statuses are not downsampled
