"""The ``safetaxi`` command line (typer).

Subcommands: ``simulate`` (the paper's comparison), ``campaign`` (randomized families), ``companion`` (the flight
program), ``hil run`` (the harness), ``hil replay`` / ``hil replay-lab`` (recordings), ``soc`` (the operation center), ``bench``
(committed benchmarks). Each imports its package lazily so
the flight install needs none of the others.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from safetaxi.threads import limit_blas_threads

app = typer.Typer(
    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, help="SAFE-TAXI: multi-UAS safe auto-taxiing."
)
bench_app = typer.Typer(help="Committed benchmarks (figures for the README).")
app.add_typer(bench_app, name="bench")
soc_app = typer.Typer(help="The Smart Operation Center: central planner, live console, approvals, audit trail.")
app.add_typer(soc_app, name="soc")
hil_app = typer.Typer(help="Hardware-in-the-loop: the exact companion program against emulated hardware.")
app.add_typer(hil_app, name="hil")
layout_app = typer.Typer(help="Airport layout files (GeoJSON of OpenStreetMap aeroway tagging): check, show.")
app.add_typer(layout_app, name="layout")
key_app = typer.Typer(help="MAVLink signing key files: new (MAVProxy-compatible), show, setup-fc (SETUP_SIGNING).")
app.add_typer(key_app, name="key")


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
    from safetaxi.core.closed_loop import METHODS
    from safetaxi.files.results import RunResult, table
    from safetaxi.files.scenario_file import FormatError, load_scenario

    from .simulate import run_methods

    methods = list(METHODS) if method == "all" else [method]
    if any(m not in METHODS for m in methods):
        _fail(f"--method must be one of {', '.join(METHODS)} or all, got {method!r}")
    try:
        sc = load_scenario(scenario)
    except FormatError as exc:
        _fail(str(exc))
    results = run_methods(sc, methods, progress=sys.stderr.isatty())
    rows = [RunResult.from_sim(r) for r in results]
    if as_json:
        for row in rows:
            typer.echo(json.dumps(row.to_json()))
    else:
        typer.echo(table(rows))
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


@soc_app.callback(invoke_without_command=True)
def soc(
    ctx: typer.Context,
    config: Optional[Path] = typer.Option(None, "--config", help="SOC TOML configuration (see soc/config.py)"),
) -> None:
    """Run the SOC: MAVLink endpoint for every aircraft, planner, web console, audit database."""
    if ctx.invoked_subcommand is not None:
        return
    if config is None:
        _fail("--config FILE is required (see soc/config.py for the format)")
    from soc.app import run_soc

    raise typer.Exit(run_soc(config))


@soc_app.command("export-audit")
def soc_export_audit(
    db: Path = typer.Option(..., "--db", help="the SOC's audit database (SQLite)"),
    fmt: str = typer.Option("csv", "--format", help="csv | json"),
    out: Optional[Path] = typer.Option(None, "--out", help="output file (default: stdout)"),
) -> None:
    """Write the audit trail as CSV or JSON."""
    from soc.db import AuditFileError, export_audit

    if fmt not in ("csv", "json"):
        _fail(f"--format must be csv or json, got {fmt!r}")
    try:
        n = export_audit(db, fmt, None if out is None else out)
    except AuditFileError as exc:
        _fail(str(exc))
    typer.echo(f"{n} audit rows", err=True)


@soc_app.command("add-user")
def soc_add_user(
    accounts: Path = typer.Option(..., "--accounts", help="the SOC's accounts file (JSON, argon2 hashes)"),
    username: str = typer.Option(..., "--user"),
    role: str = typer.Option("operator", help="operator | viewer"),
    password: str = typer.Option(..., prompt=True, hide_input=True, confirmation_prompt=True),
) -> None:
    """Create or replace a local operator / viewer account."""
    from safetaxi.files.accounts import add_account

    try:
        add_account(accounts, username, role, password)
    except ValueError as exc:
        _fail(str(exc))
    typer.echo(f"account {username!r} ({role}) saved in {accounts}")


@app.command()
def campaign(
    out: Path = typer.Option(Path("out/campaign"), help="directory for results.jsonl, the report and failing/"),
    families: str = typer.Option("all", help="comma-separated families (single, dense8, bidirectional, chain, "
                                             "intrail, late_priority, walkers, lab_floor, small_airfield) or all"),
    n: int = typer.Option(20, "--n", help="scenarios per family (seeds first_seed .. first_seed + n - 1)"),
    methods: str = typer.Option("safetaxi,wait-and-go", help="comma-separated methods or all"),
    first_seed: int = typer.Option(0, min=0, help="the first seed"),
    workers: int = typer.Option(0, min=0, help="worker processes (0 = one per core; through hil, one per two cores)"),
    resume: bool = typer.Option(False, help="keep the cases already in OUT/results.jsonl, run the rest"),
    separation: Optional[str] = typer.Option(None, help="the planner's separation for every case: geometry "
                                                         "(the project default) or delta_t_safe (the paper's eq. (timeslots))"),
    through: str = typer.Option("sim", help="sim: simulate; hil: the HIL harness in lockstep (the companion "
                                            "processes), each outcome compared with simulate's"),
    faults: str = typer.Option("", help="comma-separated fault files (fixtures/faults/*.toml), each case run "
                                        "under each (needs --through hil)"),
    ray: Optional[str] = typer.Option(None, help="run on a Ray cluster: auto, HOST:PORT or ray://HOST:10001 "
                                                 "(the [cluster] extra)"),
) -> None:
    """Randomized scenarios from named families, each method on each, through simulate or the HIL
    harness, on all cores or a Ray cluster; writes a report (Markdown, JSON, JUnit XML, figures) as
    results arrive, the failing scenarios as scenario files and, through HIL, the failing runs'
    recordings. Exit 1 when a target fails."""
    from .campaign import run as run_campaign

    try:
        code = run_campaign(families, n, methods, out, first_seed=first_seed, workers=workers or None,
                            resume=resume, progress=sys.stderr.isatty(), separation=separation, through=through,
                            faults=[Path(x.strip()) for x in faults.split(",") if x.strip()], ray=ray)
    except ValueError as exc:
        _fail(str(exc))
    raise typer.Exit(code)


@hil_app.command("run")
def hil_run(
    scenario: Path = typer.Argument(..., help="scenario TOML file"),
    faults: Optional[Path] = typer.Option(None, help="fault file (fixtures/faults/*.toml)"),
    speed: str = typer.Option("lockstep", help="lockstep | a real-time factor (1 = wall-clock speed)"),
    record: Optional[Path] = typer.Option(None, help="write an MCAP recording of the run"),
    record_flight_logs: bool = typer.Option(True, help="merge the companions' flight logs into the recording "
                                                       "(--no-record-flight-logs: a smaller file that replays the same)"),
    junit: Optional[Path] = typer.Option(None, help="write a JUnit XML report"),
    method: str = typer.Option("safetaxi", help="safetaxi | wait-and-go | naive"),
    as_json: bool = typer.Option(False, "--json", help="the result as one JSON object"),
    soc: str = typer.Option("scripted", help="scripted (the harness's operator) | real (the SOC process and its console)"),
    auto_approve: bool = typer.Option(False, "--auto-approve",
                                      help="--soc real: the SOC approves every clearance itself (unattended runs)"),
    web_port: int = typer.Option(0, help="--soc real: the console's port (0 = any free port)"),
    soc_accounts: Optional[Path] = typer.Option(None, help="--soc real: your SOC accounts file (the harness then only watches)"),
    mocap_hz: float = typer.Option(100.0, help="the emulated QTM camera frequency, 100 .. 1000 Hz (e.g. 240)"),
    foxglove_port: Optional[int] = typer.Option(None, help="serve a live Foxglove WebSocket view on this port "
                                                          "(127.0.0.1; 0 = any free port; use with --speed 1)"),
) -> None:
    """Run a scenario through companions, emulators and FMU plants; non-zero exit when a pass criterion fails.

    With --soc real the console's address is printed first; approve the clearances there (use --speed 1
    to watch in real time) or pass --auto-approve. The results table is printed at the end."""
    from hil.cli import hil_run as run

    raise typer.Exit(run(str(scenario), None if faults is None else str(faults), speed,
                         None if record is None else str(record), None if junit is None else str(junit),
                         as_json, method, soc=soc, auto_approve=auto_approve, web_port=web_port,
                         soc_accounts=None if soc_accounts is None else str(soc_accounts), mocap_hz=mocap_hz,
                         foxglove_port=foxglove_port, record_flight_logs=record_flight_logs))


@hil_app.command("replay")
def hil_replay(
    recording: Path = typer.Argument(..., help="an MCAP recording made by 'safetaxi hil run --record'"),
    tolerance_us: int = typer.Option(2, "--tolerance-us", help="largest per-channel PPM deviation accepted, us"),
    as_json: bool = typer.Option(False, "--json", help="the report as one JSON object"),
) -> None:
    """Feed a recording's inputs into the exact companion (open loop) and compare its PPM outputs; exit 0 within
    tolerance, 1 diverged, 2 bad file."""
    from hil.replay import hil_replay as run

    raise typer.Exit(run(str(recording), tolerance_us, as_json))


@hil_app.command("replay-lab")
def hil_replay_lab(
    recording: Path = typer.Argument(..., help="a lab rosbag2 MCAP with PoseStamped mocap topics"),
    body: Optional[str] = typer.Option(None, help="own aircraft body (default: the first pose topic's body)"),
    topic: Optional[list[str]] = typer.Option(None, help="PoseStamped topic (repeatable; default all)"),
    as_json: bool = typer.Option(False, "--json", help="the report as one JSON object"),
) -> None:
    """Stream a lab mocap recording through the QTM emulator into the companion process; report what it made of it."""
    from hil.replay_lab import hil_replay_lab as run

    raise typer.Exit(run(str(recording), body, topic or None, as_json))


@bench_app.callback(invoke_without_command=True)
def bench(
    ctx: typer.Context,
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
) -> None:
    """The core benchmark: every MPC solve of the paper scenario, and the planner."""
    if ctx.invoked_subcommand is not None:
        return
    from safetaxi.bench.core import run

    report = run()
    typer.echo(json.dumps(report, indent=2) if as_json else report["text"])


@bench_app.command("mpc")
def bench_mpc(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    plot: Optional[Path] = typer.Option(Path("out/bench"), help="directory for the scaling plot (PNG)"),
) -> None:
    """The real-time D-CBF MPC: ours vs CasADi Opti + IPOPT defaults and fatrop, and the scaling table."""
    from safetaxi.bench.mpc import run, scaling_plot

    report = run()
    if plot is not None:
        report["plot"] = str(scaling_plot(report, plot))
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


@bench_app.command("companion")
def bench_companion(as_json: bool = typer.Option(False, "--json", help="machine-readable output")) -> None:
    """The companion process: mocap-in to actuator-out latency, CPU, RSS, start-up."""
    from safetaxi.bench.companion import run

    report = run()
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


@bench_app.command("soc")
def bench_soc(as_json: bool = typer.Option(False, "--json", help="machine-readable output")) -> None:
    """The SOC under 50 aircraft of signed telemetry at 10 Hz: processing time, loss, console rate."""
    from safetaxi.bench.soc import run

    report = run()
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


@bench_app.command("hil")
def bench_hil(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    runs: int = typer.Option(3, min=1, help="lockstep runs of the paper scenario"),
    realtime: bool = typer.Option(True, help="also the ~60 s real-time run"),
) -> None:
    """The full HIL stack: lockstep speed (target >= 3x real time) and a 60 s real-time run's missed deadlines."""
    from safetaxi.bench.hil import run

    report = run(runs=runs, realtime=realtime)
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)


@bench_app.command("fuzz")
def bench_fuzz(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    examples: int = typer.Option(500, min=1, max=1_000_000, help="inputs per target"),
    seed: int = typer.Option(0, min=0, help="hypothesis seed (the same seed: the same inputs)"),
    target: Optional[list[str]] = typer.Option(None, help="only these targets (repeatable)"),
) -> None:
    """The fuzz campaign (hypothesis): MAVLink into the SOC and the companion, PPM, QTM, the web API and every
    file format; exit 1 when a property failed."""
    from safetaxi.bench.fuzz import TARGETS, run

    chosen = tuple(target or TARGETS)
    if any(t not in TARGETS for t in chosen):
        _fail(f"--target must be one of {', '.join(TARGETS)}, got {', '.join(chosen)}")
    report = run(examples=examples, seed=seed, targets=chosen)
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)
    raise typer.Exit(1 if report["failures"] else 0)


@bench_app.command("layout")
def bench_layout(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    repeats: int = typer.Option(3, min=1, max=100, help="timed repeats of each measurement"),
) -> None:
    """Routing and resolving on an airport layout: 50 aircraft on 30 junctions (target <= 100 ms), a re-plan
    after one aircraft's delay (target <= 20 ms); exit 1 when a target is missed."""
    from safetaxi.bench.layout import run

    report = run(repeats)
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)
    raise typer.Exit(0 if report["ok"] else 1)


@bench_app.command("telemetry")
def bench_telemetry(
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    seconds: float = typer.Option(20.0, min=2.0, help="counting time per configuration"),
) -> None:
    """The companion's telemetry and ODOMETRY rates against the configured ones (pass: within 2 %)."""
    from safetaxi.bench.telemetry import run

    report = run(seconds)
    text = report.pop("text")
    typer.echo(json.dumps(report, indent=2) if as_json else text)
    raise typer.Exit(0 if report["ok"] else 1)


def _load_layout(path: Path):
    from safetaxi.core.taxiway_graph import TaxiwayGraph
    from safetaxi.files.airport_geojson import LayoutFileError, load_layout
    from safetaxi.files.toml_schema import FormatError

    try:
        s = load_layout(path)
    except LayoutFileError as exc:
        for key, problem in exc.problems:
            typer.echo(f"error: {path}: {key + ': ' if key else ''}{problem}", err=True)
        raise typer.Exit(2)
    except FormatError as exc:
        _fail(str(exc))
    return s, TaxiwayGraph(s.airfield)


@layout_app.command("check")
def layout_check(path: Path = typer.Argument(..., help="a GeoJSON layout file")) -> None:
    """Validate a layout (tags, geometry, dangling ends, crossings, widths); exit 2 with every problem."""
    from .layout import summary

    s, graph = _load_layout(path)
    typer.echo(summary(s, graph))
    typer.echo("ok")


@layout_app.command("show")
def layout_show(
    path: Path = typer.Argument(..., help="a GeoJSON layout file"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="draw it to scale into this PNG file"),
    radius: float = typer.Option(0.25, min=0.01, max=50.0, help="aircraft radius (m, ENU) for the junction zones"),
    d_safe: float = typer.Option(0.35, min=0.01, max=100.0, help="d_safe (m) for the junction zones"),
) -> None:
    """The layout's stands, holding positions, junctions (with their conflict zones) and one-way taxiways."""
    from safetaxi.core.coordination import CoordinationParams

    from .layout import details, plot as draw, summary

    s, graph = _load_layout(path)
    sep = CoordinationParams(d_safe=d_safe).separation_m(radius, radius)
    typer.echo(summary(s, graph))
    typer.echo(details(graph, radius, sep))
    if plot is not None:
        try:
            typer.echo(f"wrote {draw(graph, plot, radius, sep)}", err=True)
        except ImportError:
            _fail("--plot needs matplotlib (pip install 'safetaxi[sim]')")
        except OSError as exc:
            _fail(f"{plot}: cannot write: {exc.strerror}")


@key_app.command("new")
def key_new(path: Path = typer.Argument(..., help="the key file to write (mode 600; never overwritten)")) -> None:
    """Write a random passphrase key file that MAVProxy takes too (ASCII, no spaces)."""
    from .keys import new_passphrase_file

    try:
        new_passphrase_file(path)
    except FileExistsError:
        _fail(f"{path}: exists (not overwritten)")
    typer.echo(f"wrote {path}")


@key_app.command("show")
def key_show(path: Path = typer.Argument(..., help="a signing key file"),
             device: str = typer.Option("udpin:0.0.0.0:14550", help="MAVProxy's --master, for its signing.keys line"),
             ) -> None:
    """The key of a key file and how MAVProxy and ArduPilot take it."""
    from safetaxi.wire.mavlink.signing import KeyFileError

    from .keys import describe

    try:
        typer.echo(describe(path, device))
    except KeyFileError as exc:
        _fail(str(exc))


@key_app.command("setup-fc")
def key_setup_fc(config: Path = typer.Option(..., "--config", help="the companion's config: its FC link and key"),
                 current_key: Optional[Path] = typer.Option(None, help="the key the autopilot signs with now"),
                 timeout: float = typer.Option(10.0, help="seconds to wait for its signed HEARTBEAT")) -> None:
    """Put the aircraft's key on its autopilot (SETUP_SIGNING over the FC link; stop the companion first)."""
    from safetaxi.files.companion_config import FormatError, load_config
    from safetaxi.wire.mavlink.signing import KeyFileError, load_key

    from .keys import setup_fc

    try:
        cfg = load_config(config)
        old = load_key(current_key) if current_key is not None else None
    except (FormatError, KeyFileError) as exc:
        _fail(str(exc))
    if cfg.links.fc is None:
        _fail(f"{config}: links.fc: no flight controller link")
    try:
        typer.echo(setup_fc(str(cfg.links.fc), cfg.aircraft.system_id, cfg.signing.key, current_key=old,
                            timeout_s=timeout))
    except (RuntimeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)


def main() -> None:
    """The console entry point: the BLAS thread limit first (nothing here has imported numpy yet)."""
    limit_blas_threads()
    app()
