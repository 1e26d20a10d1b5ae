"""`fleet deploy`: the plan, the remote commands (--dry-run), the local target (supervisor, pid
files, restart of a crashed agent, down), and a multi-host deployment on network namespaces
made for the test (hosts with their own addresses, Zenoh over them, `ip netns exec` in place
of ssh), witnessed by liveliness and command streams seen from another namespace.

Own ports on loopback, multicast off; namespaces are the test's own and are deleted in
`finally`; processes are ended by their pid only.
"""

from __future__ import annotations

import json
import os
import queue
import shlex
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from deploy.cli import app
from deploy.harness import free_tcp_endpoint
from deploy.launcher import Launcher, wait_alive
from deploy.plan import DeployError, make_plan
from deploy.spawn import pid_alive, read_pid
from deploy.supervisor import host_down, host_status
from deploy.systemd import render_unit
from deploy.transports import NetnsTransport, SshTransport
from deploy.certs import make_certs
from shared.fleetfile import FleetFileError, load_fleet, parse_fleet
from shared.security import tls_client
from tests.netns import NetnsLab, netns_available
from tests.system import require_or_skip

ROOT = Path(__file__).resolve().parents[1]
FLEETS = ROOT / "deploy" / "fleets"
MIXED_ROS2 = FLEETS / "mixed_ros2.toml"
PAPER = FLEETS / "paper.toml"


def _local_fleet(tmp_path: Path, src: Path = PAPER) -> Path:
    """A copy of a fleet file with its own loopback ports."""
    text = src.read_text()
    assert "[network]" not in text
    text += (f'\n[network]\nfleet_endpoint = "{free_tcp_endpoint()}"\nmocap_endpoint = "{free_tcp_endpoint()}"\n')
    out = tmp_path / src.name
    out.write_text(text)
    return out


def _fleet_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=str(ROOT))


# ================================================================ plan (unit)


def test_plan_places_processes_and_routers():
    plan = make_plan(MIXED_ROS2)
    by = {p.name: p for p in plan.procs}
    assert not plan.with_world  # real robots: no world unless asked
    assert set(by) == {"router-fleet", "bridge", "leader", "agent1", "agent2", "agent3", "agent4"}
    assert "router-mocap" not in by  # the bridge reads the VICON itself: no mocap network
    assert by["router-fleet"].host == by["leader"].host == "10.42.0.1"
    assert by["router-fleet"].args[-3:] == ["udp/10.42.0.1:7447", "--watch", "fleet/mixed_ros2/alive/**"]
    assert [by[f"agent{i}"].host for i in (1, 2, 3, 4)] == ["10.42.0.11", "10.42.0.12", "10.42.0.13", "10.42.0.14"]
    assert "--mocap-system" in by["bridge"].args and "vicon" in by["bridge"].args
    assert plan.hosts()[0] == "10.42.0.1"  # the router's host starts first
    assert not plan.local
    # with the world (simulation of the same fleet): the world and a mocap router join, on the bridge's host
    sim = make_plan(MIXED_ROS2, with_world=True)
    names = {p.name: p for p in sim.procs}
    assert names["world"].host == names["router-mocap"].host == "10.42.0.1" and not names["world"].restart
    assert "--mocap-endpoint" in names["bridge"].args
    # a laptop: every robot simulated and local -> the world is on by default
    local = make_plan(PAPER)
    assert local.with_world and local.local
    assert sorted(local.expected_tokens()) == sorted(
        [f"fleet/paper/alive/{r}/0" for r in ("world", "bridge", "leader")] +
        [f"fleet/paper/alive/agent/{i}" for i in range(1, 6)])


def test_plan_rejects_loopback_endpoint_across_hosts():
    data = tomllib.loads(MIXED_ROS2.read_text())
    data["network"]["fleet_endpoint"] = "tcp/127.0.0.1:7447"
    with pytest.raises(DeployError, match="loopback"):
        make_plan(MIXED_ROS2, parse_fleet(data))
    # the mocap network may stay on loopback when everything that uses it is on one host
    data = tomllib.loads(MIXED_ROS2.read_text())
    data["network"]["mocap_endpoint"] = "tcp/127.0.0.1:7448"
    plan = make_plan(MIXED_ROS2, parse_fleet(data), with_world=True)
    assert {p.host for p in plan.procs if p.role in ("world", "bridge") or p.name == "router-mocap"} == {"10.42.0.1"}


def test_systemd_unit_rendering():
    plan = make_plan(MIXED_ROS2)
    agent = next(p for p in plan.procs if p.name == "agent2")
    unit = render_unit(plan.fleet, agent, python="python3", workdir="%h/fleet/mixed_ros2", fleet_file="fleet.toml")
    lines = dict(ln.split("=", 1) for ln in unit.splitlines() if "=" in ln)
    # the robot's own entry point (agent/ and shared/ only: Python 3.10 is enough), not deploy.cli
    assert lines["ExecStart"] == ("/usr/bin/env python3 -m agent fleet.toml --robot 2 --mode realtime "
                                  "--fleet-endpoint udp/10.42.0.1:7447")
    # provisioned: the host's venv, under the user's home (%h kept for systemd to expand)
    venv = render_unit(plan.fleet, agent, python="%h/fleet/mixed_ros2/venv/bin/python", workdir="%h/fleet/mixed_ros2",
                       fleet_file="fleet.toml")
    assert "\nExecStart=%h/fleet/mixed_ros2/venv/bin/python -m agent fleet.toml --robot 2 " in venv
    assert lines["Restart"] == "always" and lines["WorkingDirectory"] == "%h/fleet/mixed_ros2"
    assert lines["EnvironmentFile"] == "%h/fleet/mixed_ros2/agent2.env"
    world = next(p for p in make_plan(MIXED_ROS2, with_world=True).procs if p.name == "world")
    assert "Restart=no" in render_unit(plan.fleet, world, python="/opt/venv/bin/python", workdir="/srv/f",
                                       fleet_file="fleet.toml", scope="system", user="ubuntu")


def test_rt_priority_reaches_every_fleet_process_and_its_unit():
    """[deploy] rt_priority: FLEET_RT_PRIORITY in the env of the leader, bridge, world and agents (each applies
    it itself, shared.proc.set_rt_priority), LimitRTPRIO in their systemd units; nothing without it."""
    from deploy.systemd import render_env

    plain = make_plan(MIXED_ROS2, with_world=True)
    assert all("FLEET_RT_PRIORITY" not in p.env for p in plain.procs)
    assert all("LimitRTPRIO" not in render_unit(plain.fleet, p, python="python3", workdir="/srv/f",
                                                fleet_file="fleet.toml") for p in plain.procs)
    data = tomllib.loads(MIXED_ROS2.read_text())
    data.setdefault("deploy", {})["rt_priority"] = 20
    plan = make_plan(MIXED_ROS2, parse_fleet(data), with_world=True)
    for p in plan.procs:
        if p.role == "router":
            continue
        assert p.env["FLEET_RT_PRIORITY"] == "20", p.name
        assert "\nFLEET_RT_PRIORITY=20\n" in render_env(plan.fleet, p, "fleet.toml"), p.name
        unit = render_unit(plan.fleet, p, python="python3", workdir="/srv/f", fleet_file="fleet.toml",
                           scope="system", user="ubuntu")
        assert "\nLimitRTPRIO=20\n" in unit, p.name
    for bad in (0, 100, "high"):
        data["deploy"]["rt_priority"] = bad
        with pytest.raises(FleetFileError, match="rt_priority"):
            parse_fleet(data)


def test_dry_run_prints_the_remote_commands_and_runs_nothing(tmp_path):
    state = tmp_path / "state"
    runner = CliRunner()
    res = runner.invoke(app, ["deploy", "up", str(MIXED_ROS2), "--dry-run", "--state-dir", str(state)])
    assert res.exit_code == 0, res.output
    cmds = [ln for ln in res.output.splitlines() if ln and not ln.startswith("#")]
    assert cmds and all(shlex.split(c)[0] in ("ssh", "scp") for c in cmds), cmds
    plan = make_plan(MIXED_ROS2)
    for host in plan.hosts():
        units = " ".join(f"fleet-mixed_ros2-{p.name}.service" for p in plan.on(host))
        assert f"ssh -o BatchMode=yes -o ConnectTimeout=10 ubuntu@{host} 'systemctl --user enable --now {units}'" in cmds
        assert f"ssh -o BatchMode=yes -o ConnectTimeout=10 ubuntu@{host} 'mkdir -p fleet/mixed_ros2 .config/systemd/user'" \
            in cmds
        assert any(c.startswith("scp ") and c.endswith(f"ubuntu@{host}:fleet/mixed_ros2/fleet.toml") for c in cmds)
    # every scp'd file exists (rendered locally: the printed commands are the exact ones)
    for c in cmds:
        argv = shlex.split(c)
        if argv[0] == "scp":
            assert Path(argv[-2]).is_file(), argv
    assert not (state / "deployment.json").exists()  # nothing was deployed
    res = runner.invoke(app, ["deploy", "down", str(MIXED_ROS2), "--dry-run", "--state-dir", str(state)])
    assert res.exit_code == 0 and "systemctl --user disable --now fleet-mixed_ros2-agent1.service" in res.output
    res = runner.invoke(app, ["deploy", "status", str(MIXED_ROS2), "--dry-run", "--state-dir", str(state)])
    assert res.exit_code == 0 and "systemctl --user is-active fleet-mixed_ros2-router-fleet.service" in res.output
    # the pid-file supervisor over ssh instead of systemd ([deploy] python as it is, not provisioned)
    res = runner.invoke(app, ["deploy", "up", str(MIXED_ROS2), "--dry-run", "--runner", "supervisor", "--state-dir",
                              str(state), "--no-provision"])
    assert res.exit_code == 0, res.output
    assert ("ssh -o BatchMode=yes -o ConnectTimeout=10 ubuntu@10.42.0.11 'nohup python3 -m deploy.launcher supervise "
            "fleet/mixed_ros2/spec.json >> fleet/mixed_ros2/supervisor.log 2>&1 < /dev/null &'") in res.output
    assert "pip install" not in res.output and "-m venv" not in res.output
    # provisioned (the default): the host's venv runs the supervisor
    res = runner.invoke(app, ["deploy", "up", str(MIXED_ROS2), "--dry-run", "--runner", "supervisor", "--state-dir",
                              str(state)])
    assert res.exit_code == 0, res.output
    assert ("ssh -o BatchMode=yes -o ConnectTimeout=10 ubuntu@10.42.0.11 'nohup fleet/mixed_ros2/venv/bin/python -m "
            "deploy.launcher supervise fleet/mixed_ros2/spec.json >> fleet/mixed_ros2/supervisor.log 2>&1 < /dev/null "
            "&'") in res.output


def test_transports_wrap_commands():
    assert SshTransport("ubuntu").wrap("10.0.0.5", ["echo", "a b"]) == [
        "ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10", "ubuntu@10.0.0.5", "echo 'a b'"]
    assert SshTransport().copy_argv("fe80::1", "/x", "y")[-1] == "[fe80::1]:y"
    assert NetnsTransport({"10.9.0.2": "ns2"}).wrap("10.9.0.2", ["true"]) == ["ip", "netns", "exec", "ns2", "true"]
    with pytest.raises(DeployError):
        NetnsTransport({}).wrap("10.9.0.3", ["true"])


def test_dry_run_with_tls_gives_each_host_only_its_own_keys(tmp_path):
    certs = make_certs(load_fleet(MIXED_ROS2), tmp_path / "certs", hosts=("10.42.0.1",))
    res = CliRunner().invoke(app, ["deploy", "up", str(MIXED_ROS2), "--dry-run", "--tls-dir", str(certs),
                                   "--state-dir", str(tmp_path / "state")])
    assert res.exit_code == 0, res.output
    cmds = [shlex.split(c) for c in res.output.splitlines() if c and not c.startswith("#")]
    sent: dict[str, set[str]] = {}
    for argv in cmds:
        if argv[0] == "scp" and "/certs/" in argv[-1]:
            host, path = argv[-1].split("@", 1)[1].split(":", 1)
            sent.setdefault(host, set()).add(path.rsplit("/", 1)[-1])
    assert sent["10.42.0.11"] == {"ca.pem", "robot-1.pem", "robot-1.key"}
    assert sent["10.42.0.14"] == {"ca.pem", "robot-4.pem", "robot-4.key"}
    assert sent["10.42.0.1"] == {"ca.pem", "router.pem", "router.key", "bridge.pem", "bridge.key", "leader.pem",
                                 "leader.key"}
    assert ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10", "ubuntu@10.42.0.11",
            "chmod 600 fleet/mixed_ros2/certs/robot-1.key"] in cmds
    unit = (tmp_path / "state" / "rendered" / "10.42.0.11" / "fleet-mixed_ros2-agent1.service").read_text()
    assert "--fleet-endpoint quic/10.42.0.1:7447 --tls-dir certs" in unit  # udp/ with TLS
    router = (tmp_path / "state" / "rendered" / "10.42.0.1" / "fleet-mixed_ros2-router-fleet.service").read_text()
    assert "--listen quic/10.42.0.1:7447" in router and "--acl-fleet fleet.toml" in router


# ============================================================ local target


def _wait(pred, timeout_s: float, step_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    return pred()


@pytest.mark.integration
def test_local_deploy_up_status_restart_down(tmp_path):
    fleet_path = _local_fleet(tmp_path)
    state = tmp_path / "state"
    fleet = tomllib.loads(fleet_path.read_text())
    endpoint = fleet["network"]["fleet_endpoint"]
    try:
        t0 = time.monotonic()
        res = _fleet_cli("deploy", "up", str(fleet_path), "--state-dir", str(state), "--ready-timeout", "60")
        up_s = time.monotonic() - t0
        assert res.returncode == 0, res.stdout + res.stderr
        assert "all 8 processes alive" in res.stdout, res.stdout
        assert "world: on" in res.stderr  # a simulated fleet on a laptop runs its world by default
        st = host_status(state)
        assert st["supervisor_running"]
        names = {"router-fleet", "router-mocap", "world", "bridge", "leader"} | {f"agent{i}" for i in range(1, 6)}
        assert set(st["procs"]) == names and all(e["running"] for e in st["procs"].values()), st
        for n in names:
            assert (state / f"{n}.log").exists() and (state / f"{n}.pid").exists()
        # up again while up: refused
        again = _fleet_cli("deploy", "up", str(fleet_path), "--state-dir", str(state), "--no-wait")
        assert again.returncode == 1 and "already up" in again.stderr

        # a crashed agent is restarted by the supervisor and comes back on the fleet network
        pid, ct = read_pid(state / "agent2.pid")
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        restarted = _wait(lambda: (e := host_status(state)["procs"]["agent2"])["running"] and e["pid"] != pid
                          and e["restarts"] == 1 and e, 15)
        assert restarted, host_status(state)["procs"]["agent2"]
        back = wait_alive(endpoint, ["fleet/paper/alive/agent/2"], 30)
        assert not back["missing"], back
        restart_s = time.monotonic() - t_kill
        res = _fleet_cli("deploy", "status", str(fleet_path), "--state-dir", str(state), "--json")
        assert res.returncode == 0, res.stdout + res.stderr
        st = json.loads(res.stdout)
        assert st["agent2"]["restarts"] == 1 and st["agent2"]["last_exit"] == -signal.SIGKILL
        assert all(e["alive"] for n, e in st.items() if "alive" in e), st
        pids = {n: read_pid(state / f"{n}.pid") for n in names}
        # even with its supervisor gone (killed), `down` finds and stops every process by its pid file
        sup = read_pid(state / "supervisor.pid")
        os.kill(sup[0], signal.SIGKILL)
        assert _wait(lambda: not pid_alive(*sup), 5)
        assert all(pid_alive(*p) for p in pids.values())

        t0 = time.monotonic()
        res = _fleet_cli("deploy", "down", str(fleet_path), "--state-dir", str(state))
        down_s = time.monotonic() - t0
        assert res.returncode == 0, res.stdout + res.stderr
        assert all(not pid_alive(*p) for p in pids.values())
        assert not list(state.glob("*.pid"))
        res = _fleet_cli("deploy", "status", str(fleet_path), "--state-dir", str(state), "--no-live")
        assert res.returncode == 1  # nothing runs
        print(f"local: up -> all alive {up_s:.1f} s (CLI wall time), crashed agent back alive {restart_s:.1f} s, "
              f"down {down_s:.1f} s")
    finally:
        host_down(state, grace_s=5.0)


@pytest.mark.integration
def test_local_deploy_with_tls(tmp_path):
    """The same local deployment on mutual TLS with the access-control list: everyone comes up,
    seen by the operator's certificate; a client without one sees nothing."""
    fleet_path = _local_fleet(tmp_path)
    certs = make_certs(load_fleet(fleet_path), tmp_path / "certs")
    state = tmp_path / "state"
    try:
        res = _fleet_cli("deploy", "up", str(fleet_path), "--state-dir", str(state), "--tls-dir", str(certs),
                         "--ready-timeout", "60")
        assert res.returncode == 0, res.stdout + res.stderr
        assert "all 8 processes alive" in res.stdout
        ep = "tls/" + tomllib.loads(fleet_path.read_text())["network"]["fleet_endpoint"].split("/", 1)[1]
        seen = wait_alive(ep, [], 2.0, prefix="fleet/paper", tls=tls_client(certs, "operator"))
        assert len(seen["alive"]) == 8, seen
        plain = wait_alive(ep.replace("tls/", "tcp/"), [], 2.0, prefix="fleet/paper")
        assert not plain["alive"]
        assert oct((state / "certs" / "robot-1.key").stat().st_mode & 0o777) == "0o600"
    finally:
        host_down(state, grace_s=5.0)


# ============================================================ several hosts (netns)

LAB_FLEET = """
name = "netlab"
rate_hz = 50.0

[leader]
trajectory = "circle"
v_r = 0.04
omega_r = 0.15

[avoidance]
d_s = 0.3

[[robots]]
id = 1
platform = "turtlebot3_burger"
host = "{r1}"
driver = "ros2"
ros_namespace = "tb3_1"
ros_key_format = "rmw_zenoh"
ros_cmd_vel = "twist"   # explicit (the jazzy default is TwistStamped): the witness below counts Twist_

[[robots]]
id = 2
platform = "turtlebot3_waffle_pi"
host = "{r2}"
driver = "ros2"
ros_namespace = "tb3_2"
ros_key_format = "bridge_ros2dds"

[[robots]]
id = 3
platform = "unicycle"
v_max_mps = 0.3
omega_max_radps = 2.0
host = "{r3}"

[[robots]]
id = 4
platform = "turtlebot3_burger"
host = "{r3}"

[graph]
edges = [[0, 1], [0, 2], [1, 3], [2, 4], [3, 4]]

[formations]
active = "wedge"

[formations.shapes.wedge]
1 = [-0.4, 0.4]
2 = [-0.4, -0.4]
3 = [-0.8, 0.8]
4 = [-0.8, -0.8]

[network]
fleet_endpoint = "{proto}/{base}:7447"
mocap_endpoint = "tcp/{base}:7448"

[deploy]
leader_host = "{base}"
bridge_host = "{base}"
"""


class _Observer:
    """`python -m tests.netns observe` inside a namespace: its JSON lines, read by a thread."""

    def __init__(self, argv: list[str]):
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.lines: "queue.Queue[dict]" = queue.Queue()
        self.all: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            try:
                self.lines.put(json.loads(line))
            except ValueError:
                pass

    def until(self, pred, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                m = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.all.append(m)
            if pred(m):
                return m
        return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def netns_state(tmp_path_factory):
    """One state dir for the module's netns deployments: the hosts' venvs made by the first are reused
    (skipped: they hold the same wheel) by the next."""
    return tmp_path_factory.mktemp("netns-state")


@pytest.fixture(scope="session")
def provisioning():
    """This project's wheel and a wheelhouse of its dependencies (tests/wheelhouse.py: made once per machine);
    None when no wheelhouse can be made (no registry, nothing cached): the deployment runs unprovisioned."""
    from deploy.provision import Provisioning
    from tests.wheelhouse import WheelhouseError, project_wheel, wheelhouse

    try:
        return Provisioning(project_wheel(), wheelhouse())
    except WheelhouseError as err:
        print(f"NOT PROVISIONED: no wheelhouse: {err}")
        return None


@pytest.mark.integration
@pytest.mark.parametrize("proto", ["tcp", "udp"])  # udp: the fleet network on reliable UDP + datagrams (radio)
def test_deploy_on_network_namespaces(tmp_path, proto, netns_state, provisioning):
    ok, why = netns_available()
    require_or_skip(ok, f"network namespaces unavailable: {why}")
    addr = {"base": "10.213.0.1", "r1": "10.213.0.11", "r2": "10.213.0.12", "r3": "10.213.0.13", "obs": "10.213.0.100"}
    fleet_path = tmp_path / "netlab.toml"
    fleet_path.write_text(LAB_FLEET.format(proto=proto, **addr))
    lab = NetnsLab(addr)
    lau = obs = None
    state = netns_state / "state"
    try:
        lab.create()
        plan = make_plan(fleet_path, with_world=True, world_duration_s=120.0)
        # every host probed (Python, machine, clock within 50 ms) and given a venv from the wheel (--wheelhouse)
        lau = Launcher(plan, target="remote", state_dir=state, transport=NetnsTransport(lab.by_address()),
                       runner="supervisor", grace_s=5.0, provision=provisioning, clock_limit_ms=50.0)
        had_venv = {h: (state / "hosts" / h / "venv" / "fleet-wheel.sha256").exists() for h in plan.hosts()}
        ep = plan.fleet.network.fleet_endpoint
        ros_keys = ["0/tb3_1/cmd_vel/**", "tb3_2/cmd_vel"]
        py = [sys.executable, "-m", "tests.netns", "observe", "--endpoint", ep, "--alive", "fleet/netlab/alive/**",
              "--key", "fleet/netlab/cmd/*", *[a for k in ros_keys for a in ("--key", k)], "--duration", "90"]
        t_up = time.time()
        lau.up()
        provision_s = time.time() - t_up
        rep = lau.host_report
        assert set(rep) == set(plan.hosts()), rep
        for h, r in rep.items():
            assert abs(r["clock_offset_ms"]) < 5.0 and r["clock_uncertainty_ms"] < 5.0, (h, r)  # one kernel clock
            if provisioning is not None:
                assert r["provisioned"] == "up to date" if had_venv[h] else isinstance(r["provisioned"], float), r
        # readiness from another host (the observer's namespace), through `ip netns exec`
        ready = lau.wait(60, wait_from=addr["obs"])
        assert not ready["missing"], json.dumps(ready)
        up_to_alive = time.time() - t_up
        # every process runs in its host's namespace, on its host's venv's interpreter
        st = lau.status()
        for p in plan.procs:
            assert st[p.name]["running"], (p.name, st[p.name])
            ns = subprocess.run(["ip", "netns", "identify", str(st[p.name]["pid"])], capture_output=True,
                                text=True).stdout.strip()
            assert ns == lab.by_address()[p.host], (p.name, ns)
            argv0 = Path(f"/proc/{st[p.name]['pid']}/cmdline").read_bytes().split(b"\0")[0].decode()
            if provisioning is not None:
                assert argv0 == str(state / "hosts" / p.host / "venv" / "bin" / "python"), (p.name, argv0)
            assert abs(st[p.name]["clock_offset_ms"]) < 5.0, st[p.name]
        res = _fleet_cli("deploy", "status", str(fleet_path), "--state-dir", str(state), "--no-live")
        assert res.returncode == 0, res.stdout + res.stderr
        clocks = [ln for ln in res.stdout.splitlines() if ln.startswith("clock of ")]
        assert len(clocks) == len(plan.hosts()) and all(" ms ± " in ln for ln in clocks), res.stdout

        # a witness on another host: liveliness of everyone, commands flowing (cmd/<robot> and the Twists)
        obs = _Observer(lab.exec_argv("obs", py))
        expected = set(plan.expected_tokens())
        seen: set[str] = set()
        assert obs.until(lambda m: m["kind"] == "alive" and (seen.add(m["key"]) or expected <= seen), 20), seen
        first = obs.until(lambda m: m["kind"] == "counts", 5)
        later = obs.until(lambda m: m["kind"] == "counts" and m["t"] >= first["t"] + 3.0, 10)
        assert first and later
        span = later["t"] - first["t"]
        rates = {k: (later["counts"].get(k, 0) - first["counts"].get(k, 0)) / span for k in later["counts"]}
        # 50 Hz commands, seen from another host over ~3 s between two of the observer's reports. > 40 Hz had
        # no slack: on a loaded 2-core machine starved agents tick late and the observer's report times
        # jitter (38.5 Hz was seen). > 30 Hz still fails a stream at half the rate.
        min_rate = 30.0
        for rid in (1, 2, 3, 4):
            assert rates.get(f"fleet/netlab/cmd/{rid}", 0) > min_rate, rates
        tw1 = [r for k, r in rates.items() if k.startswith("0/tb3_1/cmd_vel/geometry_msgs::msg::dds_::Twist_/")]
        assert tw1 and tw1[0] > min_rate, rates
        assert rates.get("tb3_2/cmd_vel", 0) > min_rate, rates

        # a crashed agent on its host is restarted by that host's supervisor; the witness sees it come back
        a3 = st["agent3"]["pid"]
        os.kill(a3, signal.SIGKILL)
        t_kill = time.time()
        key3 = "fleet/netlab/alive/agent/3"
        assert obs.until(lambda m: m["kind"] == "gone" and m["key"] == key3, 10)
        back = obs.until(lambda m: m["kind"] == "alive" and m["key"] == key3, 30)
        assert back, "agent 3 did not come back"
        restart_s = back["t"] - t_kill
        st = lau.status()
        assert st["agent3"]["restarts"] == 1 and st["agent3"]["pid"] != a3 and st["agent3"]["running"]

        # down: everything stops, the witness sees every token go
        t_down = time.time()
        lau.down()
        gone: set[str] = set()
        obs.until(lambda m: m["kind"] == "gone" and (gone.add(m["key"]) or expected <= gone), 20)
        assert expected <= gone, expected - gone
        down_s = time.time() - t_down
        assert all(not e["running"] for e in lau.status().values())
        left = [p for p in lab.pids() if p != obs.proc.pid]  # `ip netns exec` execs: the observer is one pid
        assert not left, f"still running in the lab: {left}"
        prov = {h: r.get("provisioned", "not provisioned") for h, r in rep.items()}
        print(f"netns ({ep}): provisioning (probe, venv, pip from the wheelhouse) {provision_s:.1f} s: {prov}; "
              f"clocks {[ln.removeprefix('clock of ') for ln in clocks]}")
        print(f"netns ({ep}): {len(plan.procs)} processes on {len(plan.hosts())} hosts: up -> all alive (seen from another "
              f"namespace) {up_to_alive:.1f} s; cmd rates {sorted((k, round(v, 1)) for k, v in rates.items())}; "
              f"crashed agent back {restart_s:.1f} s; down -> all tokens gone {down_s:.1f} s")
    finally:
        if obs is not None:
            obs.stop()
        if lau is not None:
            try:
                lau.down()
            except Exception as err:
                print(f"teardown: down: {err}")
        lab.destroy()
