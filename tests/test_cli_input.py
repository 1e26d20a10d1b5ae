"""Bad input on the command line (issue 14, item 6): every command, every flag that takes a value.

The rule (docs/cli-input.md): exit code 2; nothing on stdout; on stderr one line that names the flag
or the file and says what is wrong (`fleet run: Invalid value for --duration: -5.0: must be > 0`),
never a traceback; a fleet file's own validation message is the one exception: its first line names
the file, one line per error follows (docs/invalid-fleet-files.md). And nothing is started or left
behind: no process, no Zenoh session, no file or folder (the case's output paths, the harness's temp
workdir, the world's drawn initial state).

The table runs through typer's CliRunner (in-process: every subprocess and every Zenoh session opened
is recorded); a few end-to-end cases run `fleet run` and the robot's `python -m agent` as processes.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from deploy.cli import app
from deploy.cli_common import MCAP_MAGIC

from tests.scenarios import PAPER, ROOT

MIXED_ROS2 = ROOT / "deploy" / "fleets" / "mixed_ros2.toml"
NAME = f"cli_input_{os.getpid()}"  # the test fleet's name: what the harness and the world would put in /tmp
RUN = "run {fleet}"
SIM = "simulate {fleet} --duration 1 --quiet"
AGENT = "agent {fleet} --robot 1"
WORLD = "world {fleet}"
BRIDGE = "bridge {fleet}"
UP = f"deploy up {MIXED_ROS2} --dry-run --state-dir {{out}}/state"
UP_LOCAL = "deploy up {fleet} --state-dir {out}/state"
DOWN = "deploy down {fleet} --state-dir {out}/state"
CERTS = "deploy certs {fleet} --out {out}/certs"
OP = "--fleet {fleet} --endpoint tcp/127.0.0.1:9"

# (command line, what the one line must name); {fleet}, {d} (the input files), {out} (a fresh folder
# that must not appear), {busy} (a port something listens on) are filled in per case
CASES = [
    # -- fleet files (the message as docs/invalid-fleet-files.md shows it)
    ("check {d}/missing.toml", "{d}/missing.toml"),
    ("check {d}/adir", "{d}/adir"),
    ("check {d}/invalid.toml", "{d}/invalid.toml"),
    ("simulate {d}/invalid.toml", "{d}/invalid.toml"),
    ("run {d}/missing.toml", "{d}/missing.toml"),
    # -- typer's own usage errors, shown the same way
    (f"{SIM} --duration abc", "--duration"),
    ("agent {fleet}", "--robot"),
    (f"{RUN} --no-such-flag", "--no-such-flag"),
    (f"{SIM} --seed x", "--seed"),
    # -- fleet simulate
    (f"{SIM} --duration 0", "--duration"),
    (f"{SIM} --duration -5", "--duration"),
    (f"{SIM} --duration nan", "--duration"),
    (f"{SIM} --duration inf", "--duration"),
    (f"{SIM} --seed -1", "--seed"),
    (f"{SIM} --initial {{d}}/missing.json", "--initial"),
    (f"{SIM} --initial {{d}}/adir", "--initial"),
    (f"{SIM} --initial {{d}}/bad.json", "--initial"),
    (f"{SIM} --initial {{d}}/partial.json", "--initial"),
    (f"{SIM} --summary {{d}}/adir", "--summary"),
    (f"{SIM} --summary {{d}}/afile/summary.json", "--summary"),
    (f"{SIM} --plots {{d}}/afile", "--plots"),
    (f"{SIM} --plots {{d}}/afile/plots", "--plots"),
    (f"{SIM} --controller pid", "--controller"),
    (f"{SIM} --noise-m -0.1", "--noise-m"),
    (f"{SIM} --noise-m nan", "--noise-m"),
    (f"{SIM} --delay-s -1", "--delay-s"),
    (f"{SIM} --delay-s inf", "--delay-s"),
    (f"{SIM} --loss 1", "--loss"),
    (f"{SIM} --loss -0.1", "--loss"),
    (f"{SIM} --loss nan", "--loss"),
    # -- fleet run
    (f"{RUN} --duration -5", "--duration"),
    (f"{RUN} --duration 0", "--duration"),
    (f"{RUN} --duration nan", "--duration"),
    (f"{RUN} --seed -1", "--seed"),
    (f"{RUN} --mode fast", "--mode"),
    (f"{RUN} --zenoh-mode router", "--zenoh-mode"),
    (f"{RUN} --initial {{d}}/missing.json", "--initial"),
    (f"{RUN} --initial {{d}}/partial.json", "--initial"),
    (f"{RUN} --initial {{d}}/bad.json", "--initial"),
    (f"{RUN} --summary {{d}}/afile/summary.json", "--summary"),
    (f"{RUN} --summary {{d}}/adir", "--summary"),
    (f"{RUN} --record {{out}}/no/such/dir/run.mcap", "--record"),
    (f"{RUN} --record {{d}}/adir", "--record"),
    (f"{RUN} --plots {{d}}/afile", "--plots"),
    (f"{RUN} --workdir {{d}}/afile", "--workdir"),
    (f"{RUN} --workdir {{d}}/afile/work", "--workdir"),
    (f"{RUN} --fleet-endpoint garbage", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1:99999", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1:0", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1:x", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/::1:7447", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint serial/ttyUSB0", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint http/127.0.0.1:7447", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tls/127.0.0.1:7447", "--fleet-endpoint"),
    (f"{RUN} --secure --fleet-endpoint ws/127.0.0.1:7447", "--fleet-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1:{{busy}}", "--fleet-endpoint"),
    (f"{RUN} --mocap-endpoint garbage", "--mocap-endpoint"),
    (f"{RUN} --mocap-endpoint tcp/127.0.0.1:{{busy}}", "--mocap-endpoint"),
    (f"{RUN} --mocap-endpoint tls/127.0.0.1:7447", "--mocap-endpoint"),
    (f"{RUN} --fleet-endpoint tcp/127.0.0.1:47447 --mocap-endpoint tcp/127.0.0.1:47447", "--mocap-endpoint"),
    (f"{RUN} --world bullet", "--world"),
    (f"{RUN} --accel-limit 2", "--accel-limit"),
    (f"{RUN} --world mujoco --accel-limit 0", "--accel-limit"),
    (f"{RUN} --world mujoco --accel-limit -1", "--accel-limit"),
    (f"{RUN} --world mujoco --accel-limit nan", "--accel-limit"),
    (f"{RUN} --rt-priority 0", "--rt-priority"),
    (f"{RUN} --rt-priority 100", "--rt-priority"),
    (f"{RUN} --rt-priority high", "--rt-priority"),
    (f"{RUN} --fleet-endpoint tcp/192.0.2.1:7447", "--fleet-endpoint"),  # (TEST-NET-1: not this machine's)
    # -- fleet agent
    ("agent {fleet} --robot 99", "--robot"),
    ("agent {fleet} --robot 0", "--robot"),
    (f"{AGENT} --mode fast", "--mode"),
    (f"{AGENT} --fleet-endpoint garbage", "--fleet-endpoint"),
    (f"{AGENT} --fleet-endpoint udp/host", "--fleet-endpoint"),
    (f"{AGENT} --initial {{d}}/missing.json", "--initial"),
    (f"{AGENT} --initial {{d}}/bad.json", "--initial"),
    (f"{AGENT} --initial {{d}}/badentry.json", "--initial"),
    (f"{AGENT} --seed -1", "--seed"),
    (f"{AGENT} --stats {{d}}/afile/stats.json", "--stats"),
    (f"{AGENT} --stats {{d}}/adir", "--stats"),
    (f"{AGENT} --stats {{out}}/no/stats.json", "--stats"),
    (f"{AGENT} --zenoh-mode router", "--zenoh-mode"),
    (f"{AGENT} --tls-dir {{d}}/certs", "--tls-dir"),
    (f"{AGENT} --tls-dir {{d}}/missing", "--tls-dir"),
    (f"{AGENT} --identity robot-1", "--identity"),
    # -- fleet leader
    ("leader {fleet} --mode fast", "--mode"),
    ("leader {fleet} --fleet-endpoint tcp/host", "--fleet-endpoint"),
    ("leader {fleet} --stats {d}/adir", "--stats"),
    ("leader {fleet} --tls-dir {d}/certs", "--tls-dir"),
    ("leader {fleet} --identity leader", "--identity"),
    ("leader {fleet} --zenoh-mode router", "--zenoh-mode"),
    # -- fleet bridge
    (f"{BRIDGE} --mocap-endpoint garbage", "--mocap-endpoint"),
    (f"{BRIDGE} --fleet-endpoint quic/127.0.0.1:70000", "--fleet-endpoint"),
    (f"{BRIDGE} --replay {{d}}/missing.mcap", "--replay"),
    (f"{BRIDGE} --replay {{d}}/notmcap.mcap", "--replay"),
    (f"{BRIDGE} --replay {{d}}/corrupt.mcap", "--replay"),
    (f"{BRIDGE} --replay-speed -1", "--replay-speed"),
    (f"{BRIDGE} --replay-speed nan", "--replay-speed"),
    (f"{BRIDGE} --stats {{d}}/afile/x.json", "--stats"),
    (f"{BRIDGE} --tls-dir {{d}}/certs", "--tls-dir"),
    (f"{BRIDGE} --mocap-system vicon --mocap-host ''", "--mocap-host"),
    (f"{BRIDGE} --identity bridge", "--identity"),
    (f"{BRIDGE} --zenoh-mode router", "--zenoh-mode"),
    # -- fleet world
    (f"{WORLD} --duration 0", "--duration"),
    (f"{WORLD} --duration -inf", "--duration"),
    (f"{WORLD} --seed -3", "--seed"),
    (f"{WORLD} --mode fast", "--mode"),
    (f"{WORLD} --zenoh-mode router", "--zenoh-mode"),
    (f"{WORLD} --frame-rate 0", "--frame-rate"),
    (f"{WORLD} --frame-rate -100", "--frame-rate"),
    (f"{WORLD} --noise-mm -1", "--noise-mm"),
    (f"{WORLD} --noise-mm nan", "--noise-mm"),
    (f"{WORLD} --dropout 1.5", "--dropout"),
    (f"{WORLD} --dropout -0.1", "--dropout"),
    (f"{WORLD} --dropout nan", "--dropout"),
    (f"{WORLD} --cmd-timeout 0", "--cmd-timeout"),
    (f"{WORLD} --ready-timeout -1", "--ready-timeout"),
    (f"{WORLD} --occlude 1:2", "--occlude"),
    (f"{WORLD} --occlude 9:1:1", "--occlude"),
    (f"{WORLD} --occlude 1:1:-1", "--occlude"),
    (f"{WORLD} --occlude 1:nan:1", "--occlude"),
    (f"{WORLD} --swap 1:2:0", "--swap"),
    (f"{WORLD} --swap 1:1:0:3", "--swap"),
    (f"{WORLD} --swap 1:99:0:3", "--swap"),
    (f"{WORLD} --swap 1:2:0:0", "--swap"),
    (f"{WORLD} --wait-for 1,x", "--wait-for"),
    (f"{WORLD} --wait-for 1,99", "--wait-for"),
    (f"{WORLD} --truth {{d}}/afile/truth.npz", "--truth"),
    (f"{WORLD} --stats {{d}}/adir", "--stats"),
    (f"{WORLD} --initial {{d}}/partial.json", "--initial"),
    (f"{WORLD} --initial {{d}}/nopose.json", "--initial"),
    (f"{WORLD} --fleet-endpoint garbage", "--fleet-endpoint"),
    (f"{WORLD} --mocap-endpoint tcp/", "--mocap-endpoint"),
    (f"{WORLD} --tls-dir {{d}}/certs", "--tls-dir"),
    (f"{WORLD} --identity world", "--identity"),
    (f"{WORLD} --engine bullet", "--engine"),
    (f"{WORLD} --accel-limit 2", "--accel-limit"),
    (f"{WORLD} --engine mujoco --accel-limit 0", "--accel-limit"),
    (f"{WORLD} --engine mujoco --accel-limit nan", "--accel-limit"),
    # -- fleet router
    ("router --listen garbage", "--listen"),
    ("router --listen tcp/127.0.0.1:99999", "--listen"),
    ("router --listen tcp/127.0.0.1:0 --connect tcp/127.0.0.1:0", "--connect"),
    ("router --listen tcp/127.0.0.1:0 --watch a//b", "--watch"),
    ("router --listen tcp/127.0.0.1:0 --tls-dir {d}/certs", "--tls-dir"),
    ("router --listen tcp/127.0.0.1:0 --acl-fleet {d}/missing.toml", "--acl-fleet"),
    # -- fleet report
    ("report {d}/missing.mcap", "{d}/missing.mcap"),
    ("report {d}/adir", "{d}/adir"),
    ("report {d}/notmcap.mcap", "{d}/notmcap.mcap"),
    ("report {d}/corrupt.mcap", "{d}/corrupt.mcap"),
    ("report {d}/corrupt.mcap --plots {d}/afile", "--plots"),
    ("report {d}/corrupt.mcap --summary {d}/adir", "--summary"),
    # -- the operator commands (an offsets file that is not one is bad input; an unknown shape is the
    #    leader's refusal, exit 1, tests/test_operator.py)
    (f"formation set {{d}}/bad.json {OP}", "{d}/bad.json"),
    (f"formation set {{d}}/offsets_bad.json {OP}", "{d}/offsets_bad.json"),
    (f"formation set {{d}}/missing.json {OP}", "{d}/missing.json"),
    (f"formation set wedge {OP} --spacing 0", "--spacing"),
    (f"formation set wedge {OP} --spacing -1", "--spacing"),
    (f"formation set wedge {OP} --spacing nan", "--spacing"),
    (f"formation set line {OP} --timeout 0", "--timeout"),
    ("formation set line --fleet {fleet} --endpoint garbage", "--endpoint"),
    (f"formation set line {OP} --certs {{d}}/certs", "--certs"),
    ("formation set line --fleet {d}/missing.toml", "--fleet"),
    (f"formation show {OP} --timeout -1", "--timeout"),
    (f"formation show {OP} --certs {{d}}/adir", "--certs"),
    ("formation show --fleet {d}/adir", "--fleet"),
    ("formation show --fleet {fleet} --endpoint tcp/host", "--endpoint"),
    (f"status {OP} --listen 0", "--listen"),
    (f"status {OP} --refresh -1", "--refresh"),
    ("status --fleet {fleet} --endpoint foo/127.0.0.1:7447", "--endpoint"),
    ("status --fleet {d}/invalid.toml", "--fleet"),
    (f"status {OP} --certs {{d}}/afile", "--certs"),
    (f"estop {OP} --timeout nan", "--timeout"),
    ("estop --fleet {fleet} --endpoint tcp/127.0.0.1:99999", "--endpoint"),
    (f"estop {OP} --certs {{d}}/certs", "--certs"),
    ("estop --fleet {d}/invalid.toml", "--fleet"),
    (f"resume {OP} --timeout 0", "--timeout"),
    ("resume --fleet {fleet} --endpoint ws/127.0.0.1", "--endpoint"),
    ("resume --fleet {d}/missing.toml", "--fleet"),
    ("resume --fleet {fleet} --certs {d}/missing", "--certs"),
    # -- fleet console
    ("console {fleet} --endpoint garbage", "--endpoint"),
    ("console {fleet} --mocap-endpoint tcp/", "--mocap-endpoint"),
    ("console {fleet} --http 127.0.0.1:x", "--http"),
    ("console {fleet} --http 127.0.0.1:70000", "--http"),
    ("console {fleet} --http 0.0.0.0:8765", "--http"),
    ("console {fleet} --foxglove 0.0.0.0:9000", "--foxglove"),
    ("console {fleet} --certs {d}/certs", "--certs"),
    ("console {fleet} --zenoh-mode router", "--zenoh-mode"),
    ("console {d}/missing.toml", "{d}/missing.toml"),
    # -- fleet deploy up (a remote plan, dry run: the checks come before the wheel is built)
    (f"{UP} --ready-timeout -1", "--ready-timeout"),
    (f"{UP} --seed -1", "--seed"),
    (f"{UP} --world-duration 0", "--world-duration"),
    (f"{UP} --grace -1", "--grace"),
    (f"{UP} --grace nan", "--grace"),
    (f"{UP} --max-clock-offset-ms nan", "--max-clock-offset-ms"),
    (f"{UP} --max-clock-offset-ms -1", "--max-clock-offset-ms"),
    (f"{UP} --wheel {{d}}/missing.whl", "--wheel"),
    (f"{UP} --wheel {{d}}/afile", "--wheel"),
    (f"{UP} --wheelhouse {{d}}/missing", "--wheelhouse"),
    (f"{UP} --wheelhouse {{d}}/wheels", "--wheelhouse"),
    (f"{UP} --tls-dir {{d}}/missing", "--tls-dir"),
    (f"{UP} --target elsewhere", "--target"),
    (f"{UP} --runner cron", "--runner"),
    (f"{UP} --exec telnet", "--exec"),
    (f"{UP} --exec netns --netns nonsense", "--netns"),
    (f"{UP} --host-python nonsense", "--host-python"),
    (f"{UP} --exec netns --netns 10.42.0.11=ns1 --wait-from 10.9.9.9", "--wait-from"),
    (f"deploy up {MIXED_ROS2} --dry-run --state-dir {{d}}/afile", "--state-dir"),
    (f"{UP_LOCAL} --ready-timeout 0", "--ready-timeout"),  # a local plan, for real: it starts nothing
    (f"{UP_LOCAL} --world-duration -1", "--world-duration"),
    # -- fleet deploy down, status, certs
    (f"{DOWN} --grace nan", "--grace"),
    (f"{DOWN} --target elsewhere", "--target"),
    (f"{DOWN} --runner cron", "--runner"),
    (f"{DOWN} --exec telnet", "--exec"),
    (f"{DOWN} --exec netns --netns nonsense", "--netns"),
    ("deploy down {fleet} --state-dir {d}/afile", "--state-dir"),
    ("deploy status {fleet} --state-dir {out}/state --runner cron", "--runner"),
    ("deploy status {fleet} --state-dir {d}/afile", "--state-dir"),
    ("deploy status {fleet} --state-dir {out}/state --target elsewhere", "--target"),
    ("deploy status {fleet} --state-dir {out}/state --exec telnet", "--exec"),
    ("deploy status {fleet} --state-dir {out}/state --exec netns --netns nonsense", "--netns"),
    ("deploy certs {fleet} --out {d}/afile", "--out"),
    (f"{CERTS} --acl {{out}}/no/acl.json", "--acl"),
    (f"{CERTS} --acl {{d}}/adir", "--acl"),
    (f"{CERTS} --host ''", "--host"),
    (f"{CERTS} --host 'a b'", "--host"),
    (f"{CERTS} --valid-days 0", "--valid-days"),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """The input files the cases point at, in one folder (compared before and after every case)."""
    d = tmp_path_factory.mktemp("inputs")
    (d / "fleet.toml").write_text(PAPER.read_text().replace('name = "paper"', f'name = "{NAME}"', 1))
    (d / "afile").write_text("a file, not a folder\n")
    (d / "adir").mkdir()
    (d / "certs").mkdir()  # no certificates in it
    (d / "wheels").mkdir()  # no wheels in it
    (d / "bad.json").write_text("{")
    (d / "partial.json").write_text('{"robots": {"1": {"x": 1.0}}}')  # no y, theta
    (d / "nopose.json").write_text('{"robots": {}}')  # fine for `fleet run`, not for the world
    (d / "badentry.json").write_text('{"robots": {"1": {"varsigma": "a"}}}')
    (d / "offsets_bad.json").write_text('{"offsets": [1, 2]}')
    (d / "notmcap.mcap").write_text("not a recording\n")
    (d / "corrupt.mcap").write_bytes(MCAP_MAGIC + b"\x01\xff\xff\xff\xff garbage" * 10)
    (d / "invalid.toml").write_text('name = "x"\n')  # no [[robots]]
    return d


@pytest.fixture(scope="module")
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def _tree(d: Path) -> dict[str, tuple]:
    return {str(p.relative_to(d)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns) for p in d.rglob("*")}


def _tmp_leftovers() -> set[str]:
    """What a harness (mkdtemp `fleet-NAME-…`) or a world (`/tmp/fleet-NAME-initial-SEED.json`) leaves in /tmp."""
    import tempfile

    return {str(p) for base in {Path("/tmp"), Path(tempfile.gettempdir())} for p in base.glob(f"fleet-{NAME}-*")}


@pytest.fixture
def started(monkeypatch) -> list:
    """Every subprocess and every Zenoh session the case opens (there must be none)."""
    import zenoh

    seen: list = []
    popen_init, zenoh_open = subprocess.Popen.__init__, zenoh.open

    def _popen(self, *a, **kw):
        seen.append(("process", a[0] if a else kw.get("args")))
        popen_init(self, *a, **kw)

    def _open(*a, **kw):
        seen.append(("zenoh session", a))
        return zenoh_open(*a, **kw)

    monkeypatch.setattr(subprocess.Popen, "__init__", _popen)
    monkeypatch.setattr(zenoh, "open", _open)
    return seen


def assert_bad_input(exit_code: int, stdout: str, stderr: str, names: str) -> None:
    """The rule: exit code 2, nothing on stdout, one line on stderr naming the flag or file, no traceback
    (a fleet file's validation message: its first line names the file, then one line per error)."""
    lines = stderr.rstrip("\n").splitlines()
    assert "Traceback" not in stdout + stderr, stderr
    assert exit_code == 2, (exit_code, stdout, stderr)
    assert stdout == "", stdout
    assert lines and names in lines[0], stderr
    assert len(lines) == 1 or lines[0].endswith("invalid fleet file"), stderr
    assert all(line.strip() for line in lines), stderr


@pytest.mark.parametrize("argv,names", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_starts_nothing(argv, names, inputs, busy_port, started, tmp_path, caplog):
    import logging
    import shlex

    fill = {"fleet": inputs / "fleet.toml", "d": inputs, "out": tmp_path / "out", "busy": busy_port}
    before, tmp_before = _tree(inputs), _tmp_leftovers()
    r = CliRunner().invoke(app, shlex.split(argv.format(**fill)), prog_name="fleet")
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert_bad_input(r.exit_code, r.stdout, r.stderr, names.format(**fill))
    assert r.stderr.startswith(("fleet ", str(inputs))), r.stderr
    assert not started, started
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text  # (on stderr, outside pytest)
    assert not (tmp_path / "out").exists(), list((tmp_path / "out").rglob("*"))
    assert _tree(inputs) == before
    assert _tmp_leftovers() == tmp_before


# options the table has no bad value for, and why
NO_BAD_VALUE = {
    ("console", "--token"): "any string (empty: no token, refused off 127.0.0.1)",
    ("bridge", "--mocap-system"): "a libmotioncapture system's name: the bridge finds out when it connects (exit 1)",
    **{(f"deploy {c}", "--ssh-user"): "ssh's user name" for c in ("up", "down", "status")},
}


def _commands() -> dict:
    import typer.main

    def leaves(cmd, path=()):
        subs = getattr(cmd, "commands", None)
        if not subs:
            return {" ".join(path): cmd}
        return {k: v for n, c in subs.items() for k, v in leaves(c, path + (n,)).items()}

    return leaves(typer.main.get_command(app))


def test_the_table_covers_every_command_and_option():
    """Every command, and every option of it that takes a value, has a bad-input case (its flag is what
    the message must name): a new option fails here until it is checked and has its case."""
    commands = _commands()
    tested = {(c, names) for argv, names in CASES for c in commands if argv == c or argv.startswith(c + " ")}
    assert {c for c, _ in tested} == set(commands) - {"schema"}  # (`fleet schema` takes no input)
    options = {(c, max(p.opts, key=len)) for c, cmd in commands.items() for p in cmd.params
               if p.param_type_name == "option" and not p.is_flag}
    assert options - tested - set(NO_BAD_VALUE) == set()
    assert set(NO_BAD_VALUE) <= options


def test_a_read_only_folder_is_not_writable(inputs, tmp_path):
    """An output path in a folder that cannot be written is bad input. Root writes into any chmod-ed
    folder, so as root (CI) the unwritable folder is one under /proc, where nobody can create files."""
    if os.geteuid() == 0:
        ro = Path("/proc/fleet-read-only")
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
    try:
        for argv, flag in ((["simulate", str(inputs / "fleet.toml"), "--summary", str(ro / "s.json")], "--summary"),
                           (["run", str(inputs / "fleet.toml"), "--workdir", str(ro / "work")], "--workdir")):
            r = CliRunner().invoke(app, argv, prog_name="fleet")
            assert_bad_input(r.exit_code, r.stdout, r.stderr, flag)
        if os.geteuid() != 0:  # root reads any file: an unreadable one exists only for other users
            (inputs / "afile").chmod(0o200)
            r = CliRunner().invoke(app, ["check", str(inputs / "afile")], prog_name="fleet")
            assert r.exit_code == 2 and "Traceback" not in r.output
    finally:
        if os.geteuid() != 0:
            ro.chmod(0o700)
            (inputs / "afile").chmod(0o600)


# ------------------------------------------------------------------ end to end: real processes


def _fleet(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=120,
                          cwd=str(cwd))


def _processes_of(fleet_path: Path) -> list:
    """Every process whose command line names the fleet file (every child of `fleet run` does)."""
    import psutil

    mine = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if p.pid != os.getpid() and any(str(fleet_path) in a for a in p.info["cmdline"] or []):
                mine.append(p)
        except psutil.Error:
            pass
    return mine


@pytest.mark.parametrize("flag,value,names", [
    ("--duration", "-5", "--duration"),
    ("--fleet-endpoint", "garbage", "--fleet-endpoint"),
    ("--initial", "{d}/partial.json", "--initial"),
    ("--record", "{out}/no/such/dir/run.mcap", "--record"),
])
def test_fleet_run_with_bad_input_starts_no_process(flag, value, names, inputs, tmp_path):
    """The processes themselves: no world, no router, no workdir (the harness makes it first, every child
    writes its log there), no temp dir."""
    fill = {"d": inputs, "out": tmp_path / "out"}
    fleet, tmp_before = inputs / "fleet.toml", _tmp_leftovers()
    r = _fleet("run", str(fleet), "--workdir", str(tmp_path / "work"), "--quiet", flag, value.format(**fill),
               cwd=tmp_path)
    assert_bad_input(r.returncode, r.stdout, r.stderr, names)
    if flag == "--duration":  # and without --workdir: no temp dir either
        r = _fleet("run", str(fleet), "--quiet", flag, value.format(**fill), cwd=tmp_path)
        assert_bad_input(r.returncode, r.stdout, r.stderr, names)
    assert _tmp_leftovers() == tmp_before and not _processes_of(fleet)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no workdir, no output, nothing in the cwd


# ------------------------------------------------------------------ the robot's entry point: python -m agent


@pytest.mark.parametrize("args,names", [
    (["--robot", "99"], "--robot"),
    (["--robot", "1", "--fleet-endpoint", "garbage"], "--fleet-endpoint"),
    (["--robot", "1", "--fleet-endpoint", "tcp/127.0.0.1:99999"], "--fleet-endpoint"),
    (["--robot", "1", "--fleet-endpoint", "unixpipe/x"], "--fleet-endpoint"),
    (["--robot", "1", "--seed", "-1"], "--seed"),
    (["--robot", "1", "--initial", "{d}/missing.json"], "--initial"),
    (["--robot", "1", "--initial", "{d}/bad.json"], "--initial"),
    (["--robot", "1", "--initial", "{d}/badentry.json"], "--initial"),
    (["--robot", "1", "--stats", "{d}/afile/stats.json"], "--stats"),
    (["--robot", "1", "--stats", "{d}/adir"], "--stats"),
    (["--robot", "1", "--tls-dir", "{d}/certs"], "--tls-dir"),
    (["--robot", "1", "--identity", "robot-1"], "--identity"),
    (["--robot", "1", "--mode", "fast"], "--mode"),
])
def test_the_robots_entry_point_rejects_bad_input_like_fleet_agent(args, names, inputs, started, capsys):
    """`python -m agent` (argparse): usage and `error: argument --FLAG: ...` on stderr, exit code 2, before
    any session opens; the same checks as `fleet agent`'s (the table above)."""
    from agent.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main([str(inputs / "fleet.toml"), *[a.format(d=inputs) for a in args]])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err, err
    assert f"error: argument {names}" in err.splitlines()[-1], err
    assert not started, started


@pytest.mark.parametrize("value", ["0", "100", "high", "-5"])
def test_a_bad_rt_priority_in_the_environment_is_exit_2_naming_it(value, inputs, started, capsys, monkeypatch):
    from agent.__main__ import main

    monkeypatch.setenv("FLEET_RT_PRIORITY", value)
    with pytest.raises(SystemExit) as exc:
        main([str(inputs / "fleet.toml"), "--robot", "1"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err, err
    assert f"FLEET_RT_PRIORITY={value!r}: must be an integer from 1 to 99" in err.splitlines()[-1], err
    assert not started, started


def test_the_robots_entry_point_as_a_process(inputs, tmp_path):
    r = subprocess.run([sys.executable, "-m", "agent", str(inputs / "fleet.toml"), "--robot", "1",
                        "--fleet-endpoint", "tcp/"], capture_output=True, text=True, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.splitlines()[-1] == ("python -m agent: error: argument --fleet-endpoint: 'tcp/': expected "
                                         "PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"), r.stderr


def test_the_deployed_routers_entry_point_rejects_bad_input(inputs, started, capsys):
    from deploy.router import main

    for argv, flag in ((["--listen", "garbage"], "--listen"), (["--listen", "tcp/127.0.0.1:0", "--watch", "a//b"],
                       "--watch"), (["--listen", "tcp/127.0.0.1:0", "--tls-dir", str(inputs / "certs")], "--tls-dir"),
                       (["--listen", "tcp/127.0.0.1:0", "--acl-fleet", str(inputs / "invalid.toml")], "--acl-fleet")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and f"error: argument {flag}" in err, err
    assert not started, started


# ------------------------------------------------------------------ the validators' own rules


@pytest.mark.parametrize("endpoint,listen,ok", [
    ("tcp/127.0.0.1:7447", False, True), ("tcp/localhost:7447", False, True), ("tcp/[::1]:7447", False, True),
    ("udp/10.0.0.1:7447?rel=1#x=y", False, True), ("tls/robot-1.lab:7447", False, True),
    ("quic/10.0.0.1:7447", False, True), ("ws/127.0.0.1:8000", False, True),
    ("unixsock-stream//tmp/fleet.sock", False, True), ("tcp/0.0.0.0:0", True, True),
    ("garbage", False, False), ("tcp/", False, False), ("tcp/host", False, False), ("tcp/:7447", False, False),
    ("tcp/127.0.0.1:99999", False, False), ("tcp/127.0.0.1:0", False, False), ("tcp/127.0.0.1:-1", False, False),
    ("tcp/[zz]:1", False, False), ("tcp/a b:1", False, False), ("serial/ttyUSB0", False, False),
    ("unixpipe/x", False, False), ("vsock/1:2", False, False), ("TCP/127.0.0.1:7447", False, False),
])
def test_check_endpoint_accepts_what_zenoh_opens(endpoint, listen, ok):
    from shared.endpoints import check_endpoint

    if ok:
        assert check_endpoint(endpoint, listen=listen) == endpoint
    else:
        with pytest.raises(ValueError, match=r"^'"):
            check_endpoint(endpoint, listen=listen)


def test_check_writable_makes_nothing(tmp_path):
    from shared.proc import check_writable

    (tmp_path / "f").write_text("")
    assert check_writable(tmp_path / "new.json") == tmp_path / "new.json"
    assert check_writable(tmp_path / "f")  # overwritten
    assert check_writable(tmp_path / "a" / "b" / "s.json", make_parents=True)
    assert check_writable(tmp_path / "a" / "b", folder=True)
    for path, kw, match in ((tmp_path / "a" / "s.json", {}, "no such folder"), (tmp_path, {}, "is a folder"),
                            (tmp_path / "f", {"folder": True}, "is a file"),
                            (tmp_path / "f" / "x", {"make_parents": True}, "is a file, not a folder")):
        with pytest.raises(ValueError, match=match):
            check_writable(path, **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_the_protocols_checked_are_the_ones_this_zenoh_opens(tmp_path):
    """ZENOH_PROTOCOLS against the installed Zenoh: a router listens on each plain one (tls/ and quic/ need
    certificates: tests/test_security.py), and refuses the link protocols its build lacks."""
    from shared.endpoints import ZENOH_PROTOCOLS
    from shared.zenoh_bus import BusUnreachable, open_bus, router

    plain = {"tcp": "tcp/127.0.0.1:0", "udp": "udp/127.0.0.1:0", "ws": "ws/127.0.0.1:0",
             "unixsock-stream": f"unixsock-stream/{tmp_path / 'z.sock'}"}
    assert set(plain) | {"tls", "quic"} == set(ZENOH_PROTOCOLS)
    for ep in plain.values():
        open_bus(router(ep)).close()
    for ep in ("unixpipe/fleet", "serial/ttyS99", "vsock/VMADDR_CID_LOCAL:7447"):
        with pytest.raises(BusUnreachable, match="not supported"):
            open_bus(router(ep))


# ------------------------------------------------------------------ a network that is not there


@pytest.mark.parametrize("argv", [["-m", "agent", "{fleet}", "--robot", "1", "--fleet-endpoint", "{ep}"],
                                  ["-m", "deploy.cli", "leader", "{fleet}", "--fleet-endpoint", "{ep}"]],
                         ids=["python -m agent", "fleet leader"])
def test_no_router_at_the_endpoint_is_one_line_and_exit_code_3(argv):
    """Valid input, but nothing listens at the fleet endpoint: after Zenoh's connect timeout (10 s) one line
    naming the endpoint, exit code 3, never a traceback."""
    import socket
    import subprocess
    import sys

    from tests.scenarios import PAPER, ROOT

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    args = [a.format(fleet=PAPER, ep=ep) for a in argv]
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60, cwd=str(ROOT))
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert len(lines) == 1 and ep in lines[0], r.stderr
