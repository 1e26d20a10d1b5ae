"""`fleet console` in a real browser: Playwright drives Debian's chromium against a realtime paper
fleet (deploy/fleets/paper.toml through the harness, on free loopback ports), and a WebSocket client
speaking `foxglove.sdk.v1` uses the Foxglove live stream.

- the page shows all 6 robots at the positions `/api/state` gives, within 5 cm;
- a refused formation shows the leader's reason; choosing `line` and applying shows accepted with
  the version, and the fleet reaches the line (every follower within the convergence tolerance);
- estop makes every robot's command zero within 0.5 s (seen on cmd/<id> by a subscriber of this
  test), and the page shows it; a screenshot is saved and its path printed; resume restores motion;
- Foxglove: the channels, the `formation` parameter answered by the leader, the estop and resume services.

Without chromium (or Playwright) the test skips, saying why; with FLEET_REQUIRE_SYSTEM_TESTS=1 it fails.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from console import ops as op
from shared.fleetfile import load_fleet
from shared.geometry import TOLERANCE_M
from shared.keys import Keys
from shared.messages import Command, decode

from tests.scenarios import PAPER, ROOT, steady_initial, write_initial

pytestmark = pytest.mark.integration

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
POSITION_TOLERANCE_M = 0.05
LINE_SWITCH_AFTER_S = 12.0  # fleet time before the switch to `line` (see the test)
FRESH_S = 0.5  # the page's state at most this much older than /api/state's, for the position check
ESTOP_LIMIT_S = 0.5


def chromium_path() -> str | None:
    for p in (shutil.which("chromium"), "/usr/bin/chromium"):
        if p and Path(p).exists():
            return p
    return None


def _missing(what: str) -> None:
    if os.environ.get("FLEET_REQUIRE_SYSTEM_TESTS") == "1":
        pytest.fail(f"{what} (FLEET_REQUIRE_SYSTEM_TESTS=1: the browser test is required)")
    pytest.skip(what)


@pytest.fixture(scope="module")
def chromium() -> str:
    path = chromium_path()
    if path is None:
        _missing("no chromium here (apt-get install -y chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _missing("Playwright for Python is not installed (pip install -e '.[test]')")
    try:
        import aiohttp  # noqa: F401
        import foxglove  # noqa: F401
    except ImportError as err:
        _missing(f"the console's dependencies are missing: {err} (pip install -e '.[test]')")
    return path


@dataclass
class Live:
    fleet: object
    keys: Keys
    url: str
    fox_url: str
    fleet_ep: str
    out_dir: Path
    cmds: dict = field(default_factory=dict)

    def state(self) -> dict:
        with urllib.request.urlopen(self.url + "api/state", timeout=10) as r:
            return json.loads(r.read())


def wait_until(pred, timeout_s: float, what: str, poll_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = pred()
        if last:
            return last
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {last!r})")


@pytest.fixture(scope="module")
def live(chromium, tmp_path_factory):
    """A realtime paper fleet (harness in a thread, every role its own process) and `fleet console`
    (a process of its own, started as `python -m deploy.cli console …`), both ended by PID."""
    from deploy.harness import Harness, RunOptions, free_tcp_endpoint

    tmp = tmp_path_factory.mktemp("console-live")
    fleet = load_fleet(PAPER)
    keys = Keys(fleet.name)
    fleet_ep, mocap_ep = free_tcp_endpoint(), free_tcp_endpoint()
    initial = write_initial(tmp / "initial.json", steady_initial(fleet))
    h = Harness(PAPER, RunOptions(mode="realtime", duration_s=600.0, seed=0, initial_path=initial,
                                  fleet_endpoint=fleet_ep, mocap_endpoint=mocap_ep, progress=False,
                                  workdir=tmp / "work"))
    out: dict = {}

    def run():
        try:
            out["summary"] = h.run()
        except BaseException as err:  # noqa: BLE001 - re-raised below
            out["error"] = err

    runner = threading.Thread(target=run, name="harness", daemon=True)
    runner.start()
    log = open(tmp / "console.log", "wb")
    con = subprocess.Popen([sys.executable, "-m", "deploy.cli", "console", str(PAPER), "--endpoint", fleet_ep,
                            "--mocap-endpoint", mocap_ep, "--http", "127.0.0.1:0", "--foxglove", "127.0.0.1:0"],
                           stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, cwd=str(ROOT), text=True,
                           env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: "queue.Queue[str]" = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x.rstrip("\n")) for x in con.stdout], daemon=True).start()
    try:
        url = lines.get(timeout=60)
        fox = lines.get(timeout=10)
        assert url.startswith("http://127.0.0.1:") and url.endswith("/"), url
        assert fox.startswith("foxglove ws://127.0.0.1:"), fox
        lv = Live(fleet, keys, url, fox.split(" ", 1)[1], fleet_ep, tmp)

        def all_up_and_moving():
            s = lv.state()
            rs = s["robots"]
            return (len(rs) == 6 and all(r["up"] and r["x_m"] is not None for r in rs)
                    and all(r["cmd"] and not r["zero_reason"] and r["cmd"]["v_mps"] != 0.0 for r in rs)) and s

        wait_until(all_up_and_moving, 180, "every robot up, seen by the console and moving", poll_s=0.5)
        yield lv
    finally:
        if con.poll() is None:
            con.send_signal(signal.SIGTERM)  # by its PID
        try:
            con.wait(20)
        except subprocess.TimeoutExpired:
            con.kill()
            con.wait(5)
        log.close()
        world = next((c for c in h.children if c.name == "world"), None)
        if world is not None and world.proc is not None and world.proc.poll() is None:
            world.proc.send_signal(signal.SIGTERM)  # the checks are done: end the run (the world, by its PID)
        runner.join(90)
    assert con.returncode == 0, (con.returncode, (tmp / "console.log").read_text()[-3000:])
    assert not runner.is_alive()
    if "error" in out:
        raise out["error"]
    assert all(code == 0 for code in out["summary"]["exit_codes"].values()), out["summary"]["exit_codes"]


class CommandWatch:
    """Every command on cmd/* as this test's own Zenoh client hears it (monotonic receive times)."""

    def __init__(self, fleet, endpoint: str):
        self.fleet, self.keys = fleet, Keys(fleet.name)
        self.cmds: dict[int, list[tuple[float, Command]]] = {i: [] for i in [0] + fleet.follower_ids}
        self._cm = op.fleet_session(fleet, endpoint, connect_timeout_s=10.0)
        self.bus = None

    def __enter__(self):
        self.bus = self._cm.__enter__()
        self.bus.subscribe(self.keys.cmd("*"))
        return self

    def pump(self, seconds: float, until=None) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            ev = self.bus.next_event(0.05)
            for e in ([ev] if ev else []) + self.bus.drain():
                m = decode(Command, e.payload)
                if isinstance(m, Command) and m.robot in self.cmds:
                    self.cmds[m.robot].append((e.t_s, m))
            if until is not None and until():
                return True
        return bool(until and until())

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)


def page_robots(page) -> tuple[float, dict[int, tuple[float, float]]]:
    """(wall time of the state the map shows, {robot: (x, y)} as its elements carry them)."""
    t, got = page.evaluate("""() => [Number(document.getElementById('map').getAttribute('data-wall-time-s')),
        Array.from(document.querySelectorAll('#robots [data-robot-id]')).map(e =>
        [Number(e.dataset.robotId), Number(e.getAttribute('data-x-m')), Number(e.getAttribute('data-y-m'))])]""")
    return t, {int(i): (x, y) for i, x, y in got}


def test_the_console_in_a_real_browser(live, chromium):
    from playwright.sync_api import sync_playwright

    figures: dict = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1440, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            # (the refusal's HTTP 409 is what the page expects, and Chromium logs every 4xx answer)
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" and "status of 409" not in m.text
                    else None)
            page.goto(live.url)
            page.wait_for_function("document.querySelectorAll('#robots [data-robot-id]').length === 6", timeout=20000)
            assert page.locator("#estop").is_visible() and page.locator("#resume").is_visible()
            assert page.inner_text("#mode") == "realtime"

            # 1. every robot where /api/state says, within 5 cm: the page and the API side by side, the map
            # showing a state at most FRESH_S older than the API's (the page draws at 5 Hz; the robots move)
            worst, skews, fresh = 0.0, [], 0
            for _ in range(40):
                t_page, shown = page_robots(page)
                s = live.state()
                assert set(shown) == {0, 1, 2, 3, 4, 5}
                skew = s["time"]["wall_time_s"] - t_page
                skews.append(skew)
                if skew <= FRESH_S:
                    fresh += 1
                    for r in s["robots"]:
                        x, y = shown[r["id"]]
                        worst = max(worst, ((x - r["x_m"]) ** 2 + (y - r["y_m"]) ** 2) ** 0.5)
                if fresh >= 8:
                    break
                time.sleep(0.13)
            figures["position_agreement_m"] = worst
            figures["page_state_age_s"] = (min(skews), max(skews))
            assert fresh >= 8, skews  # the page keeps up with the stream
            assert worst <= POSITION_TOLERANCE_M, worst
            options = page.eval_on_selector_all("#formation-select option", "os => os.map(o => o.value)")
            assert set(options) == {"rectangle", "line", "wedge", "column", "grid", "circle"}, options
            assert page.input_value("#formation-select") == "rectangle"

            # 2. a refused formation shows the leader's reason
            status = page.locator("#formation-status")
            page.select_option("#formation-select", "grid")
            page.fill("#formation-spacing", "0.1")
            t0 = time.monotonic()
            page.click("#formation-apply")
            page.wait_for_selector("#formation-status[data-accepted='false']", timeout=10000)
            figures["refused_shown_s"] = time.monotonic() - t0
            text = status.inner_text()
            assert text.startswith("refused:") and "closer than d_s" in text, text
            assert live.state()["formation"]["version"] == 0  # nothing changed

            # 3. `line` accepted, with its version; the fleet reaches it
            page.select_option("#formation-select", "line")
            assert page.locator("#formation-spacing").is_disabled()  # a fleet-file shape has no spacing
            # the switch once the observers settled from the start's (ŝ, ĉ) a little off (steady_initial): the
            # reference simulator from this start reaches the line (all < 0.2 m) 22-27 s after a switch at 10-60 s,
            # but 140 s after one at 5 s (fleet time); unwaited, the click came early enough to take 225-229 s
            wait_until(lambda: (live.state()["time"]["time_s"] or 0.0) >= LINE_SWITCH_AFTER_S, 60,
                       f"the fleet's time past {LINE_SWITCH_AFTER_S:g} s", poll_s=0.2)
            t0 = time.monotonic()
            page.click("#formation-apply")
            page.wait_for_selector("#formation-status[data-accepted='true']", timeout=10000)
            figures["accepted_shown_s"] = time.monotonic() - t0
            text = status.inner_text()
            version = int(page.get_attribute("#formation-status", "data-version"))
            assert version == 1 and text.startswith("accepted: 'line' version 1, activates at step "), text

            def reached():
                s = live.state()
                f = s["formation"]
                errs = [r["formation_error_m"] for r in s["robots"] if r["role"] == "follower"]
                return (f["name"] == "line" and f["version"] == version and None not in errs
                        and max(errs) < TOLERANCE_M) and s

            t0 = time.monotonic()
            s = wait_until(reached, 240, "the fleet in the line", poll_s=0.5)
            figures["line_reached_s"] = time.monotonic() - t0
            figures["line_worst_error_m"] = max(r["formation_error_m"] for r in s["robots"] if r["role"] == "follower")
            lead = next(r for r in s["robots"] if r["role"] == "leader")
            r5 = next(r for r in s["robots"] if r["id"] == 5)
            assert r5["slot_m"] == pytest.approx([lead["x_m"] + 3.0, lead["y_m"]], abs=0.05)
            page.wait_for_function("document.querySelector('#formation-active').textContent.includes(\"'line' version 1\")",
                                   timeout=5000)

            # 4. estop: every robot's command zero within 0.5 s, and the page shows it
            ids = [0] + live.fleet.follower_ids
            with CommandWatch(live.fleet, live.fleet_ep) as watch:
                watch.pump(1.0)
                # the moment of the click, as the page sees it (wall clock, the same clock as this process's on
                # one machine): Playwright's own way to the button (actionability checks, the driver) is not
                # the console's latency
                page.evaluate("""() => document.getElementById('estop').addEventListener('click',
                    () => { window.__estopClickWall = Date.now() / 1000; }, {capture: true, once: true})""")
                t_before = time.monotonic()
                page.click("#estop")
                clicked_wall = page.evaluate("window.__estopClickWall")
                t_click = time.monotonic() - (time.time() - clicked_wall)  # the click on this process's monotonic clock
                figures["playwright_click_s"] = t_click - t_before
                page.wait_for_selector("#estop-state[data-engaged='true'][data-all-zero='true']", timeout=5000)
                figures["estop_page_shows_s"] = time.monotonic() - t_click
                page.wait_for_function(
                    "Array.from(document.querySelectorAll('#robot-table tbody tr')).every(r => "
                    "r.dataset.zeroReason === 'estop' && r.dataset.cmdZero === 'true')", timeout=5000)
                figures["estop_table_shows_s"] = time.monotonic() - t_click
                watch.pump(1.0)
                latency = {}
                for i in ids:
                    after = [(t, c) for t, c in watch.cmds[i] if t >= t_click]
                    first = next(k for k, (t, c) in enumerate(after) if c.v_mps == 0.0 and c.omega_radps == 0.0)
                    latency[i] = after[first][0] - t_click
                    held = after[first:]
                    assert len(held) > 20 and all(c.v_mps == 0.0 and c.omega_radps == 0.0 for _, c in held), i
                figures["estop_to_zero_s"] = latency
                assert max(latency.values()) < ESTOP_LIMIT_S, latency
                assert page.evaluate("document.body.classList.contains('estopped')")
                assert page.inner_text("#estop-state").startswith("ESTOP ENGAGED")
                shot = live.out_dir / "console.png"
                page.screenshot(path=str(shot), full_page=True)
                print(f"\nscreenshot of the console (estop engaged, fleet in line): {shot}")

                # 5. resume: motion again
                t_go = time.monotonic()
                page.click("#resume")
                assert watch.pump(5.0, lambda: all(any(t > t_go and c.v_mps != 0.0 for t, c in watch.cmds[i])
                                                   for i in ids)), "no motion after resume"
                page.wait_for_selector("#estop-state[data-engaged='false']", timeout=5000)
            assert not errors, errors
        finally:
            browser.close()
    lat = figures["estop_to_zero_s"]
    age = figures["page_state_age_s"]
    print(f"console figures: page vs /api/state worst {100 * figures['position_agreement_m']:.1f} cm (the page's state "
          f"{1e3 * age[0]:.0f}-{1e3 * age[1]:.0f} ms older); refused shown "
          f"in {figures['refused_shown_s']:.2f} s; accepted shown in {figures['accepted_shown_s']:.2f} s; line reached "
          f"{figures['line_reached_s']:.0f} s later (worst error {figures['line_worst_error_m']:.3f} m); estop click -> "
          f"zero command (ms) { {i: round(1e3 * v) for i, v in lat.items()} } (Playwright took "
          f"{1e3 * figures['playwright_click_s']:.0f} ms to click); page shows it in "
          f"{1e3 * figures['estop_page_shows_s']:.0f} ms (table {1e3 * figures['estop_table_shows_s']:.0f} ms)")


def test_foxglove_live_on_a_real_fleet(live):
    import asyncio

    import aiohttp

    from tests.foxglove_client import FoxgloveClient

    async def scenario():
        async with aiohttp.ClientSession() as session:
            c = await FoxgloveClient.connect(session, live.fox_url)
            assert await c.pump(5.0, lambda: len(c.channels) >= 3 and len(c.services) >= 2)
            topics = {ch["topic"]: ch for ch in c.channels.values()}
            assert {"/fleet/poses", "/fleet/scene", "/fleet/errors"} <= set(topics)
            assert topics["/fleet/poses"]["schemaName"] == "foxglove.PosesInFrame"
            assert topics["/fleet/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert {"/fleet/estop", "/fleet/resume"} <= set(c.services)
            subs = {t: await c.subscribe(t) for t in topics}
            assert await c.pump(5.0, lambda: all(len(c.messages.get(s, [])) >= 5 for s in subs.values()))
            t_log, payload = c.messages[subs["/fleet/errors"]][-1]
            assert abs(t_log / 1e9 - time.time()) < 5.0  # realtime: wall-clock log times
            assert len(json.loads(payload)["followers"]) == 5

            await c.get_parameters(["formation"], "get")
            assert await c.pump(5.0, lambda: "get" in c.param_replies)
            before = {p["name"]: p.get("value") for p in c.param_replies["get"]}
            assert before["formation"] == live.state()["formation"]["name"]
            await c.set_parameters([{"name": "formation", "value": "rectangle"}], "set")
            assert await c.pump(10.0, lambda: "set" in c.param_replies)
            got = {p["name"]: p.get("value") for p in c.param_replies["set"]}
            assert got["formation"] == "rectangle" and got["formation_reply"].startswith("accepted: 'rectangle'"), got
            await c.set_parameters([{"name": "formation", "value": "blob"}], "bad")
            assert await c.pump(10.0, lambda: "bad" in c.param_replies)
            bad = {p["name"]: p.get("value") for p in c.param_replies["bad"]}
            assert bad["formation"] == "rectangle" and "refused" in bad["formation_reply"], bad

            out = {}
            for name in ("/fleet/estop", "/fleet/resume"):
                call = await c.call(name)
                assert await c.pump(10.0, lambda: call in c.responses or call in c.failures)
                assert call in c.responses, c.failures
                out[name] = json.loads(c.responses[call])
                if name == "/fleet/estop":
                    assert await c.pump(5.0, lambda: live.state()["estop"]["all_commands_zero"]), "not stopped"
            return got, out

    got, out = asyncio.run(scenario())
    assert out["/fleet/estop"]["success"] and out["/fleet/estop"]["leader_agrees"] is True, out
    assert out["/fleet/resume"]["success"] and out["/fleet/resume"]["leader_agrees"] is True, out
    print(f"\nfoxglove: formation -> {got['formation_reply']}; estop -> {out['/fleet/estop']['message']}; "
          f"resume -> {out['/fleet/resume']['message']}")
