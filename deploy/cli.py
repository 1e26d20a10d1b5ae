"""The `fleet` command line. It only parses and calls; the work lives in the packages."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from shared.fleetfile import FleetFile, FleetFileError, load_fleet

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Formation control of a robot fleet over Zenoh.")

FleetArg = typer.Argument(..., help="fleet file (TOML)", exists=False)


def _load(path: Path) -> FleetFile:
    try:
        return load_fleet(path)
    except FleetFileError as err:
        typer.echo(str(err), err=True)
        raise typer.Exit(2)


@app.command()
def check(fleet: Path = FleetArg) -> None:
    """Validate a fleet file and print each follower's group (A senses the leader, B does not)."""
    f = _load(fleet)
    typer.echo(f"{fleet}: fleet {f.name!r} is valid: {len(f.robots)} followers, rate {f.rate_hz} Hz")
    for rid in f.follower_ids:
        r = f.robot(rid)
        nbrs = ", ".join(str(j) for j in sorted(f.in_neighbours(rid)))
        dx, dy = f.active_offsets()[rid]
        typer.echo(f"  robot {rid:>4}  group {f.group(rid)}  {r.platform:<22} senses [{nbrs}]  d_i0 = ({dx:+.3f}, {dy:+.3f}) m")


@app.command()
def schema() -> None:
    """Print the fleet file's JSON Schema."""
    typer.echo(json.dumps(FleetFile.model_json_schema(), indent=2))


@app.command()
def simulate(
    fleet: Path = FleetArg,
    duration: float = typer.Option(300.0, "--duration", help="simulated seconds"),
    seed: int = typer.Option(0, "--seed"),
    initial: Optional[Path] = typer.Option(None, "--initial", help="initial-state JSON"),
    summary: Optional[Path] = typer.Option(None, "--summary", help="write the summary JSON here"),
    plots: Optional[Path] = typer.Option(None, "--plots", help="write PNG plots into this folder"),
    controller: str = typer.Option("paper", "--controller", help="paper | baseline"),
    avoidance: Optional[bool] = typer.Option(None, "--avoidance/--no-avoidance", help="override the fleet file"),
    noise_m: float = typer.Option(0.0, "--noise-m", help="position noise std, m"),
    delay_s: float = typer.Option(0.0, "--delay-s", help="delay on neighbours' estimates, s"),
    loss: float = typer.Option(0.0, "--loss", help="loss probability of neighbours' estimates (hold last)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Run the in-process reference simulator (the paper's sampled semantics)."""
    from sim.simulate_main import run_simulate

    f = _load(fleet)
    if controller not in ("paper", "baseline"):
        raise typer.BadParameter("must be 'paper' or 'baseline'", param_hint="--controller")
    code = run_simulate(
        f, duration_s=duration, seed=seed, initial_path=initial, summary_path=summary, plots_dir=plots,
        controller=controller, avoidance=avoidance, noise_m=noise_m, delay_s=delay_s, loss=loss, progress=not quiet,
    )
    raise typer.Exit(code)


if __name__ == "__main__":
    app()
