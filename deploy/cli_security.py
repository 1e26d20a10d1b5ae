"""`fleet deploy certs FLEET`: a CA and a certificate per robot, leader, bridge, world and operator."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def certs(
    fleet: Path = typer.Argument(..., help="fleet file (TOML)"),
    out: Path = typer.Option(Path("certs"), "--out", help="folder for ca.pem and <identity>.pem/.key"),
    host: list[str] = typer.Option(["127.0.0.1", "localhost"], "--host",
                                   help="addresses/names the router is reached at (repeatable)"),
    acl: Optional[Path] = typer.Option(None, "--acl", help="also write the router's access-control JSON here"),
) -> None:
    """Make the fleet's certificates (mutual TLS; the common name is the ACL identity)."""
    from deploy.cli import _load
    from shared.security import fleet_acl, identities, make_certs

    f = _load(fleet)
    d = make_certs(f, out, hosts=tuple(host))
    typer.echo(f"{d}: CA and {len(identities(f))} identities: {', '.join(identities(f))}")
    if acl:
        acl.write_text(json.dumps(fleet_acl(f), indent=1))
        typer.echo(f"{acl}: access-control list for the router (default deny)")


def register(deploy_app: typer.Typer) -> None:
    deploy_app.command("certs")(certs)
