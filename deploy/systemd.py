"""What a remote host runs under systemd: one unit (`fleet-<fleet>-<process>.service`,
Restart=always but for the world: systemd is the supervisor) and one env file per process.
The interpreter is the host's venv (deploy.provision: `<dir>/venv/bin/python`) once provisioned."""

from __future__ import annotations

from shared.fleetfile import FleetFile

from deploy.plan import ProcSpec


def _systemd_quote(arg: str) -> str:
    arg = arg.replace("%", "%%").replace("$", "$$")
    if arg and all(ch not in arg for ch in " \t\"'\\;"):
        return arg
    return '"' + arg.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _exec_quote(exe: str) -> str:
    """The interpreter: a provisioned venv's under a user unit's home keeps its %h (systemd expands it)."""
    return "%h" + _systemd_quote(exe[2:]) if exe.startswith("%h/") else _systemd_quote(exe)


def unit_name(fleet: FleetFile, proc: ProcSpec) -> str:
    return f"fleet-{fleet.name}-{proc.name}.service"


def render_env(fleet: FleetFile, proc: ProcSpec, fleet_file: str) -> str:
    lines = [f"# fleet {fleet.name}: {proc.name} ({proc.role}) on {proc.host}",
             f"FLEET_NAME={fleet.name}", f"FLEET_ROLE={proc.role}", f"FLEET_FILE={fleet_file}"]
    for k, v in sorted(proc.env.items()):
        lines.append(f"{k}={v}")
    if proc.role == "agent" and fleet.robot(proc.robot).driver == "ros2":
        lines.append(f"ROS_DOMAIN_ID={fleet.deploy.ros2_domain_id}")
    return "\n".join(lines) + "\n"


def render_unit(fleet: FleetFile, proc: ProcSpec, *, python: str, workdir: str, fleet_file: str,
                scope: str = "user", user: str | None = None) -> str:
    argv = proc.argv(python, fleet_file)
    if not argv[0].startswith(("/", "%h/")):
        argv = ["/usr/bin/env", *argv]
    restart = "always" if proc.restart else "no"
    lines = [
        "[Unit]",
        f"Description=fleet {fleet.name}: {proc.name} ({proc.role})",
        "After=network-online.target",
        "Wants=network-online.target",
        "StartLimitIntervalSec=0",
        "",
        "[Service]",
        "Type=simple",
    ]
    if scope == "system" and user:
        lines.append(f"User={user}")
    lines += [
        f"WorkingDirectory={workdir}",
        f"EnvironmentFile={workdir}/{proc.name}.env",
        "ExecStart=" + " ".join(_exec_quote(argv[0]) if n == 0 else _systemd_quote(a) for n, a in enumerate(argv)),
        f"Restart={restart}",
        "RestartSec=2",
        *([f"LimitRTPRIO={fleet.deploy.rt_priority}"] if fleet.deploy.rt_priority is not None else []),
        "KillSignal=SIGTERM",
        "TimeoutStopSec=10",
        "",
        "[Install]",
        f"WantedBy={'default.target' if scope == 'user' else 'multi-user.target'}",
    ]
    return "\n".join(lines) + "\n"
