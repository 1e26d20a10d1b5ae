"""Network faults for the fault tests: a network namespace of our own with iptables rules in it,
and a small user-space TCP proxy that holds bytes for a fixed delay.

The kernel here has no netem (ZENOH-NOTES.md, "Network faults here"): loss is made with
iptables `-m statistic --mode random` DROP inside a namespace we create (its own loopback, so
nothing outside it is touched), and delay with `DelayProxy`, which sits between the fleet's
clients and its router.

    python -m tests.netfault proxy --listen 127.0.0.1:PORT --target 127.0.0.1:PORT \\
        [--up-delay 0.1] [--down-delay 0.0]

prints one JSON line {"listening": "127.0.0.1:PORT"} once it accepts connections, serves until
SIGTERM/SIGINT, then prints its counters as a JSON line {"connections", "bytes_up", "bytes_down"}.
"up" is client -> target (the router), "down" is target -> client.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

# ------------------------------------------------------------------ namespaces + iptables


def _run(argv: list[str], timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)


def netns_iptables_available() -> tuple[bool, str]:
    """(True, "") if a namespace can be made here and iptables (with -m statistic) works inside it."""
    if sys.platform != "linux":
        return False, f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return False, "network namespaces and iptables need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return False, f"no `{tool}` command (apt-get install -y iproute2 iptables)"
    ns = Namespace(f"fltprobe{os.getpid() % 100000}")
    try:
        ns.create()
        ns.iptables("-A", "INPUT", "-i", "lo", "-p", "tcp", "--dport", "9", "-m", "statistic", "--mode", "random",
                    "--probability", "0.2", "-j", "DROP")
    except NetFaultError as err:
        return False, str(err)
    finally:
        ns.destroy()
    return True, ""


class NetFaultError(RuntimeError):
    pass


class Namespace:
    """A network namespace of our own with its loopback up. Everything that runs inside it was started
    by us (through `argv`), so `destroy` may end what is left there (by PID) before deleting it."""

    def __init__(self, name: str):
        self.name = name
        self.created = False

    def create(self) -> "Namespace":
        r = _run(["ip", "netns", "add", self.name])
        if r.returncode != 0:
            raise NetFaultError(f"ip netns add {self.name}: {r.stderr.strip()}")
        self.created = True
        r = _run(["ip", "-n", self.name, "link", "set", "lo", "up"])
        if r.returncode != 0:
            self.destroy()
            raise NetFaultError(f"ip -n {self.name} link set lo up: {r.stderr.strip()}")
        return self

    def argv(self, argv: list[str]) -> list[str]:
        """`argv` run inside the namespace."""
        return ["ip", "netns", "exec", self.name, *argv]

    def iptables(self, *args: str) -> str:
        r = _run(self.argv(["iptables", "-w", "5", *args]))
        if r.returncode != 0:
            raise NetFaultError(f"iptables {' '.join(args)} (in {self.name}): {r.stderr.strip()}")
        return r.stdout

    def add_random_drop(self, port: int, probability: float, proto: str | tuple[str, ...] = ("tcp", "udp"),
                        directions: tuple[str, ...] = ("--dport", "--sport")) -> None:
        """Drop each packet of protocol(s) `proto` to (--dport) and from (--sport) `port` on the
        namespace's loopback with `probability` (by default TCP and UDP alike: a lossy radio drops
        whatever it carries). A rule without a target before each DROP counts every packet it sees
        (see `drop_counts`)."""
        p = f"{probability:.6f}"
        for pr in (proto,) if isinstance(proto, str) else proto:
            for direction in directions:
                match = ["INPUT", "-i", "lo", "-p", pr, direction, str(port)]
                self.iptables("-A", *match)  # counts
                self.iptables("-A", *match, "-m", "statistic", "--mode", "random", "--probability", p, "-j", "DROP")

    def drop_counts(self) -> tuple[int, int]:
        """(packets seen, packets dropped) by the rules of `add_random_drop` (both directions)."""
        out = self.iptables("-L", "INPUT", "-v", "-n", "-x")
        seen = dropped = 0
        for line in out.splitlines():
            parts = line.split()
            if not parts or not parts[0].isdigit():
                continue
            if "DROP" in parts:
                dropped += int(parts[0])
            else:
                seen += int(parts[0])
        return seen, dropped

    def tcp_counters(self) -> dict[str, int]:
        """The namespace's TCP counters of /proc/net/snmp (OutSegs, RetransSegs, ...)."""
        r = _run(self.argv(["cat", "/proc/net/snmp"]))
        rows = [line.split()[1:] for line in r.stdout.splitlines() if line.startswith("Tcp:")]
        if len(rows) < 2:
            return {}
        return {k: int(v) for k, v in zip(rows[0], rows[1]) if v.lstrip("-").isdigit()}

    def pids(self) -> list[int]:
        if not self.created:
            return []
        r = _run(["ip", "netns", "pids", self.name])
        return [int(p) for p in r.stdout.split() if p.strip().isdigit()]

    def destroy(self, grace_s: float = 5.0) -> list[int]:
        """End what still runs inside (ours: SIGTERM, then SIGKILL, by PID), delete the namespace.
        Returns the PIDs that were still there."""
        if not self.created:
            return []
        left = first = self.pids()
        for pid in left:
            _signal(pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while left and time.monotonic() < deadline:
            time.sleep(0.1)
            left = self.pids()
        for pid in left:
            _signal(pid, signal.SIGKILL)
        for _ in range(50):
            r = _run(["ip", "netns", "del", self.name])
            if r.returncode == 0 or self.name not in _run(["ip", "netns", "list"]).stdout.split():
                break
            time.sleep(0.1)
        self.created = False
        return first

    def __enter__(self) -> "Namespace":
        return self.create()

    def __exit__(self, *exc) -> None:
        self.destroy()


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


# ------------------------------------------------------------------ the delay proxy


def _parse_hostport(text: str) -> tuple[str, int]:
    text = text.split("/", 1)[-1]  # tcp/127.0.0.1:7447 -> 127.0.0.1:7447
    host, port = text.rsplit(":", 1)
    return host, int(port)


class _Leg:
    """One direction of one proxied connection: bytes read from `src`, held, written to `dst`."""

    __slots__ = ("src", "dst", "delay_s", "name", "held", "out", "eof", "closed")

    def __init__(self, src: socket.socket, dst: socket.socket, delay_s: float, name: str):
        self.src, self.dst, self.delay_s, self.name = src, dst, delay_s, name
        self.held: "collections.deque[tuple[float, bytes]]" = collections.deque()  # (due, data), in order
        self.out = bytearray()  # due, not yet accepted by the kernel
        self.eof = False  # src has ended
        self.closed = False


class DelayProxy:
    """Accept TCP connections on `listen`; for each, open one to `target` and copy bytes both ways,
    each chunk held `up_delay_s` (client -> target) or `down_delay_s` (target -> client) after it
    was read. One thread, one selector; order is kept. The proxy reads at once whatever arrives
    (the senders' TCP sees no extra delay, only their peers do)."""

    CHUNK = 65536

    def __init__(self, listen: str, target: str, up_delay_s: float = 0.1, down_delay_s: float = 0.0):
        self.listen_addr = _parse_hostport(listen)
        self.target_addr = _parse_hostport(target)
        self.up_delay_s, self.down_delay_s = float(up_delay_s), float(down_delay_s)
        self.stop = threading.Event()
        self.connections = 0
        self.bytes = {"up": 0, "down": 0}
        self.max_late_s = 0.0  # how much later than due a chunk was handed to the kernel, at worst
        self.server: socket.socket | None = None
        self.sel = selectors.DefaultSelector()
        self.legs: list[_Leg] = []

    def bind(self) -> str:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(self.listen_addr)
        s.listen(64)
        s.setblocking(False)
        self.server = s
        self.sel.register(s, selectors.EVENT_READ, None)
        host, port = s.getsockname()
        return f"{host}:{port}"

    def _accept(self) -> None:
        try:
            client_sock, _ = self.server.accept()
        except OSError:
            return
        try:
            upstream = socket.create_connection(self.target_addr, timeout=5.0)
        except OSError:
            client_sock.close()
            return
        for s in (client_sock, upstream):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connections += 1
        up = _Leg(client_sock, upstream, self.up_delay_s, "up")
        down = _Leg(upstream, client_sock, self.down_delay_s, "down")
        self.legs += [up, down]
        self.sel.register(client_sock, selectors.EVENT_READ, up)  # reading a socket feeds the leg leaving it
        self.sel.register(upstream, selectors.EVENT_READ, down)

    def _read(self, leg: _Leg, now: float) -> None:
        try:
            data = leg.src.recv(self.CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            leg.eof = True
            self._unregister(leg.src)
            return
        self.bytes[leg.name] += len(data)
        leg.held.append((now + leg.delay_s, data))

    def _unregister(self, sock: socket.socket) -> None:
        try:
            self.sel.unregister(sock)
        except (KeyError, ValueError):
            pass

    def _flush(self, leg: _Leg, now: float) -> None:
        while leg.held and leg.held[0][0] <= now:
            due, data = leg.held.popleft()
            self.max_late_s = max(self.max_late_s, now - due)
            leg.out += data
        if leg.out:
            try:
                n = leg.dst.send(leg.out)
                del leg.out[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._close(leg)
                return
        if leg.eof and not leg.held and not leg.out and not leg.closed:
            leg.closed = True
            try:
                leg.dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass

    def _close(self, leg: _Leg) -> None:
        for s in (leg.src, leg.dst):
            self._unregister(s)
            try:
                s.close()
            except OSError:
                pass
        leg.held.clear()
        leg.out.clear()
        leg.eof = leg.closed = True

    def serve(self) -> None:
        assert self.server is not None, "bind() first"
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                due = [leg.held[0][0] for leg in self.legs if leg.held]
                pending_out = any(leg.out for leg in self.legs)
                timeout = 0.0005 if pending_out else min([0.05] + [max(0.0, d - now) for d in due])
                for key, _ in self.sel.select(timeout):
                    if key.data is None:
                        self._accept()
                    else:
                        self._read(key.data, time.monotonic())
                now = time.monotonic()
                for leg in self.legs:
                    if leg.held or leg.out or (leg.eof and not leg.closed):
                        self._flush(leg, now)
                both_done = {id(leg.src) for leg in self.legs if leg.closed}
                self.legs = [leg for leg in self.legs if not (leg.closed and id(leg.dst) in both_done)]
        finally:
            self.close()

    def close(self) -> None:
        self.stop.set()
        socks = {id(s): s for leg in self.legs for s in (leg.src, leg.dst)}
        if self.server is not None:
            socks[id(self.server)] = self.server
        for s in socks.values():
            self._unregister(s)
            try:
                s.close()
            except OSError:
                pass
        self.legs = []


class ProxyProcess:
    """`python -m tests.netfault proxy ...` as a child process (started and ended by its PID)."""

    def __init__(self, listen: str, target: str, up_delay_s: float, down_delay_s: float = 0.0,
                 log_path=None, ready_timeout_s: float = 20.0):
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        argv = [sys.executable, "-m", "tests.netfault", "proxy", "--listen", listen, "--target", target,
                "--up-delay", repr(up_delay_s), "--down-delay", repr(down_delay_s)]
        self.stderr = open(log_path, "ab") if log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self.stderr, stdin=subprocess.DEVNULL,
                                     cwd=root, start_new_session=True)
        self.counters: dict | None = None
        line = _readline(self.proc, ready_timeout_s)
        if line is None or "listening" not in line:
            self.stop()
            raise NetFaultError(f"the delay proxy did not start (got {line!r})")
        self.listening = json.loads(line)["listening"]

    def stop(self, timeout_s: float = 10.0) -> dict | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        rest = self.proc.stdout.read().decode(errors="replace") if self.proc.stdout else ""
        for line in rest.splitlines():
            if line.startswith("{") and "connections" in line:
                self.counters = json.loads(line)
        if self.stderr is not subprocess.DEVNULL:
            self.stderr.close()
        return self.counters


def _readline(proc: subprocess.Popen, timeout_s: float) -> str | None:
    """One line of a child's stdout within `timeout_s` (None if it ended or took longer)."""
    out: list[str] = []

    def read() -> None:
        out.append(proc.stdout.readline().decode(errors="replace"))

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0].strip() if out else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.netfault")
    sub = p.add_subparsers(dest="cmd", required=True)
    px = sub.add_parser("proxy", help="a TCP proxy that holds bytes for a fixed delay")
    px.add_argument("--listen", required=True, help="HOST:PORT (port 0: any free one)")
    px.add_argument("--target", required=True, help="HOST:PORT of the server (e.g. the fleet router)")
    px.add_argument("--up-delay", type=float, default=0.1, help="s, client -> target")
    px.add_argument("--down-delay", type=float, default=0.0, help="s, target -> client")
    a = p.parse_args(argv)
    try:  # the proxy stands for the network: the processes under test should not starve it
        os.nice(-10)
    except OSError:
        pass
    proxy = DelayProxy(a.listen, a.target, a.up_delay, a.down_delay)
    signal.signal(signal.SIGTERM, lambda *_: proxy.stop.set())
    signal.signal(signal.SIGINT, lambda *_: proxy.stop.set())
    where = proxy.bind()
    print(json.dumps({"listening": where}), flush=True)
    proxy.serve()
    print(json.dumps({"connections": proxy.connections, "bytes_up": proxy.bytes["up"],
                      "bytes_down": proxy.bytes["down"], "max_late_ms": round(1e3 * proxy.max_late_s, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
