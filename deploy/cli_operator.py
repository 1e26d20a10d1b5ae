"""Operator commands: `fleet formation set|show`, `fleet status`, `fleet estop`, `fleet resume`."""

from __future__ import annotations

import typer

formation_app = typer.Typer(no_args_is_help=True, help="Show or change the formation live.")


def register(app: typer.Typer) -> None:
    app.add_typer(formation_app, name="formation")
