"""`fleet deploy up|down|status|certs`: one agent per robot where the fleet file places it."""

from __future__ import annotations

import typer

deploy_app = typer.Typer(no_args_is_help=True, help="Launch and stop a fleet's processes on their hosts.")


def register(app: typer.Typer) -> None:
    app.add_typer(deploy_app, name="deploy")
