"""The ``safetaxi`` command line (typer).

Subcommands: ``simulate`` (the paper's comparison), ``companion`` (the flight
program), ``bench`` (committed benchmarks). Each imports its package lazily so
the flight install needs none of the others.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, help="SAFE-TAXI: multi-UAS safe auto-taxiing."
)
bench_app = typer.Typer(help="Committed benchmarks (figures for the README).")
app.add_typer(bench_app, name="bench")


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@app.command()
def simulate(
    scenario: Path = typer.Argument(..., help="scenario TOML file"),
    method: str = typer.Option("all", help="safetaxi | wait-and-go | naive | all"),
    as_json: bool = typer.Option(False, "--json", help="one JSON object per method, one per line"),
    plot: Optional[Path] = typer.Option(None, help="write PNG figures into this directory"),
) -> None:
    """Closed-loop simulation of a scenario with one or all methods."""
    from companion.safetaxi.closed_loop import METHODS
    from companion.safetaxi.scenario import ScenarioError
    from companion.scenario_file import load_scenario

    from .simulate import run_methods, table

    methods = list(METHODS) if method == "all" else [method]
    if any(m not in METHODS for m in methods):
        _fail(f"--method must be one of {', '.join(METHODS)} or all, got {method!r}")
    try:
        sc = load_scenario(scenario)
    except ScenarioError as exc:
        _fail(str(exc))
    results = run_methods(sc, methods, progress=sys.stderr.isatty())
    if as_json:
        for r in results:
            typer.echo(json.dumps(r.summary()))
    else:
        typer.echo(table(results))
    if plot is not None:
        from .plots import write_plots

        for path in write_plots(sc, results, plot):
            typer.echo(f"wrote {path}", err=True)


@app.command()
def companion(
    config: Path = typer.Option(..., "--config", help="the aircraft's companion TOML configuration"),
    check: bool = typer.Option(False, "--check", help="validate the configuration and exit"),
) -> None:
    """The companion program (one per aircraft): the same entry point as ``python -m companion``."""
    from companion.__main__ import main as companion_main

    raise typer.Exit(companion_main(["--config", str(config)] + (["--check"] if check else [])))


@bench_app.callback(invoke_without_command=True)
def bench(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
) -> None:
    """The core benchmark: every MPC solve of the paper scenario, and the planner."""
    if ctx.invoked_subcommand is not None:
        return
    from .bench_core import run

    report = run()
    typer.echo(json.dumps(report, indent=2) if as_json else report["text"])


@bench_app.command("mpc")
def bench_mpc(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    plot: Optional[Path] = typer.Option(Path("out/bench"), help="directory for the scaling plot (PNG)"),
) -> None:
    """The real-time D-CBF MPC: ours vs CasADi Opti + IPOPT defaults and fatrop, and the scaling table."""
    from .bench_mpc import run, scaling_plot

    report = run()
    if plot is not None:
        report["plot"] = str(scaling_plot(report, plot))
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


@bench_app.command("companion")
def bench_companion(as_json: bool = typer.Option(False, "--json", help="machine-readable output")) -> None:
    """The companion process: mocap-in to actuator-out latency, CPU, RSS, start-up."""
    from .bench_companion import run

    report = run()
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
