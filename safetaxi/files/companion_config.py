"""The companion's TOML configuration <-> :class:`CompanionConfig` (format: ``docs/formats.md``).

The dataclasses below are the schema (:mod:`safetaxi.files.toml_schema`): their
defaults are the defaults, their metadata the bounds; ``[controller]`` is
``safetaxi.core.mpc.MpcParams`` (but ``deadline_s``, the solver budget here
being the companion's own) plus ``capacity``. :func:`load_config` reads and
checks a file completely -- it is what ``companion --check`` runs and what
the companion starts from, so a config start-up would refuse is refused
here (exit 2), start-up itself only opens devices and ports. Relative paths
are relative to the config file's directory. The harness writes configs
with ``safetaxi.files.toml_write.dumps`` (:func:`lab_config` builds the
loopback ones).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Mapping

from safetaxi.constants import SOC_SYSTEM_ID
from safetaxi.core.mpc import MpcParams
from safetaxi.wire.actuator_url import ActuatorUrl, parse_actuator_url
from safetaxi.wire.lockstep import parse_lockstep_url
from safetaxi.wire.mavlink.clearance import GeoReference, MapBounds
from safetaxi.wire.mavlink.signing import KeyFileError, SigningStateError, SigningStateStore, load_key
from safetaxi.wire.mavlink.telemetry import adsb_icao
from safetaxi.wire.mavlink.url import LinkUrl, parse_link_url
from safetaxi.wire.mocap_url import MocapUrl, parse_mocap_url

from .scenario_file import controller_problems
from .toml_schema import Format, FormatError, read_toml

_SYSID = {"ge": 1, "le": 255}


def _clock_source(text: str) -> str:
    if text != "monotonic":
        if not text.startswith("lockstep://"):
            raise ValueError(f"{text!r}: expected \"monotonic\" or \"lockstep://HOST:PORT\"")
        parse_lockstep_url(text)
    return text


# ------------------------------------------------------------------ tables
@dataclass(frozen=True, kw_only=True)
class AircraftConfig:
    id: str = field(metadata={"name": True, "doc": "name used in logs and STATUSTEXT"})
    system_id: int = field(metadata={**_SYSID, "doc": "MAVLink system id of this aircraft"})
    length: float = field(metadata={"gt": 0, "le": 10, "unit": "m", "doc": "main gear to tail wheel (kinematic L)"})
    radius: float = field(metadata={"gt": 0, "le": 10, "unit": "m", "doc": "footprint radius (the others keep r + d_safe from it)"})
    speed: float = field(default=0.4, metadata={"gt": 0, "le": 5, "unit": "m/s",
                                                "doc": "operating taxi speed (timing law)"})
    accel: float = field(default=0.5, metadata={"gt": 0, "le": 10, "unit": "m/s^2", "doc": "timing-law acceleration"})
    goal_tolerance: float = field(default=0.3, metadata={"gt": 0, "le": 10, "unit": "m",
                                                         "doc": "arrived within this of the last waypoint"})
    peers: tuple[str, ...] = field(default=(), metadata={
        "name": True, "unique": True, "max_len": 256,
        "doc": "bodies of [obstacles] that are other aircraft: avoided like every tracked body, but not "
               "reported to the SOC as ADSB_VEHICLE (each aircraft reports itself)"})


@dataclass(frozen=True, kw_only=True)
class LinksConfig:
    soc: LinkUrl = field(metadata={"parse": parse_link_url, "doc": "the SOC / GCS (MAVLink link URL)"})
    mocap: MocapUrl = field(metadata={"parse": parse_mocap_url, "doc": "QTM RT server and own body, qtm://HOST:PORT?body=NAME"})
    actuators: ActuatorUrl = field(metadata={
        "parse": parse_actuator_url, "doc": "ppm:/dev/ttyX?baud=N, mavlink-rc:?..., dronecan:IFACE:CHANNEL?node=N or null:"})
    fc: LinkUrl | None = field(default=None, metadata={
        "parse": parse_link_url,
        "doc": "the autopilot, component 1 of this aircraft's system id (MAVLink link URL); \"\" or absent: none"})
    gcs: tuple[LinkUrl, ...] = field(default=(), metadata={
        "parse": parse_link_url, "what": "a MAVLink link URL (a string)", "max_len": 8,
        "doc": "ground stations beside the SOC (QGroundControl, MAVProxy), e.g. [\"udpout:192.168.1.50:14550\"]: "
               "routed like the SOC link, signed with the aircraft's key"})
    soc_system_id: int = field(default=SOC_SYSTEM_ID, metadata={
        **_SYSID, "doc": "the SOC's system id (commands, approvals)"})


@dataclass(frozen=True, kw_only=True)
class SigningConfig:
    key_file: Path = field(metadata={"doc": "the MAVLink signing key: 32 raw bytes, 64 hex chars or a passphrase"})
    state_file: Path = field(metadata={"doc": "persisted signing timestamps (JSON)"})
    key: bytes = field(default=b"", repr=False, metadata={"toml": None})


@dataclass(frozen=True)
class ClockConfig:
    source: str = field(default="monotonic", metadata={
        "parse": _clock_source, "doc": "\"monotonic\" or \"lockstep://HOST:PORT\" (the HIL harness's clock)"})
    lockstep_host: str | None = field(default=None, init=False)
    lockstep_port: int | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if self.source != "monotonic":
            host, port = parse_lockstep_url(self.source)
            object.__setattr__(self, "lockstep_host", host)
            object.__setattr__(self, "lockstep_port", port)

    @property
    def lockstep(self) -> bool:
        return self.lockstep_port is not None


@dataclass(frozen=True)
class ControllerConfig:
    params: MpcParams = field(default_factory=MpcParams, metadata={"toml": "", "exclude": ("deadline_s",)})
    capacity: int = field(default=8, metadata={"ge": 0, "le": 64, "doc": "obstacle slots of the solver"})
    deadline_s: float = field(default=0.05, metadata={"gt": 0, "le": 10, "unit": "s",
                                                      "doc": "solver budget per step (wall clock)"})


@dataclass(frozen=True)
class FailsafeConfig:
    mocap_timeout_s: float = field(default=0.3, metadata={"gt": 0, "le": 60, "unit": "s",
                                                          "doc": "no own pose for this long -> failsafe"})
    fc_timeout_s: float = field(default=1.5, metadata={"gt": 0, "le": 60, "unit": "s",
                                                       "doc": "no FC HEARTBEAT for this long -> failsafe"})
    soc_timeout_s: float = field(default=3.0, metadata={"gt": 0, "le": 600, "unit": "s",
                                                        "doc": "no SOC HEARTBEAT for this long -> failsafe"})
    ra_horizon_s: float = field(default=1.2, metadata={"gt": 0, "le": 30, "unit": "s",
                                                       "doc": "safety net look-ahead (at least v_max / beta_max)"})
    ra_margin_m: float = field(default=0.0, metadata={"ge": 0, "le": 10, "unit": "m",
                                                      "doc": "safety net: added to r_j + d_safe"})
    ra_latency_s: float = field(default=0.15, metadata={
        "ge": 0, "le": 1, "unit": "s",
        "doc": "safety net: how long after its state a command acts (mocap age, estimator, actuator link, "
               "motor lag); the last command acts meanwhile"})
    solver_fail_limit: int = field(default=3, metadata={"ge": 1, "le": 1000,
                                                        "doc": "consecutive brake fallbacks -> failsafe "
                                                               "(not one at rest on an infeasible solve: a wait)"})
    step_deadline_s: float = field(default=0.1, metadata={"gt": 0, "le": 10, "unit": "s",
                                                          "doc": "a control step longer than this -> failsafe"})
    mocap_recover_frames: int = field(default=0, metadata={
        "ge": 0, "le": 10_000,
        "doc": "a mocap_stale failsafe ends by itself after this many consecutive good own-body frames while the "
               "aircraft is at rest (then it goes on with its approved clearance); 0 = only an operator's RESUME"})


@dataclass(frozen=True)
class TaxiConfig:
    request_interval_s: float = field(default=5.0, metadata={"gt": 0, "le": 3600, "unit": "s",
                                                             "doc": "clearance request repeat"})
    approval_validity_s: float = field(default=60.0, metadata={"gt": 0, "le": 86_400, "unit": "s",
                                                               "doc": "used when the SOC's ACK gives 0"})


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = field(default=10.0, metadata={"ge": 5, "le": 200, "unit": "Hz",
                                                   "doc": "HEARTBEAT, position, attitude, state to the SOC"})
    odometry_hz: float = field(default=30.0, metadata={"gt": 0, "le": 500, "unit": "Hz", "doc": "ODOMETRY to the FC"})
    obstacle_hz: float = field(default=2.0, metadata={
        "gt": 0, "le": 50, "unit": "Hz", "doc": "ADSB_VEHICLE per tracked obstacle (not a peer) with a fresh track"})


@dataclass(frozen=True)
class CalibrationConfig:
    """``[calibration]`` (``companion.calibration.Calibration`` takes its defaults from here)."""

    throttle_offset: float = field(default=0.0526, metadata={"ge": 0, "le": 1,
                                                             "doc": "throttle that just holds the aircraft still"})
    gain_v: float = field(default=0.2857, metadata={"ge": 0, "le": 100, "doc": "throttle per m/s"})
    gain_a: float = field(default=0.179, metadata={"ge": 0, "le": 100, "doc": "throttle per m/s^2"})
    rudder_travel_rad: float = field(default=math.pi / 6, metadata={
        "gt": 0, "le": math.pi / 2, "unit": "rad", "doc": "steering angle at full rudder"})
    rudder_sign: int = field(default=1, metadata={"choices": (1, -1), "doc": "1, or -1 for a reversed rudder"})


@dataclass(frozen=True, kw_only=True)
class LogConfig:
    dir: Path = field(metadata={"doc": "flight log directory"})
    max_bytes: int = field(default=100_000_000, metadata={"ge": 10_000, "le": 10**12, "unit": "bytes",
                                                          "doc": "rotate the flight log at this size"})
    level: str = field(default="info", metadata={"choices": ("debug", "info", "warning", "error"), "lower": True,
                                                 "doc": "Python logging level of the text log"})


@dataclass(frozen=True, kw_only=True)
class CompanionConfig:
    aircraft: AircraftConfig
    links: LinksConfig
    signing: SigningConfig
    geo: GeoReference = field(metadata={"doc": "geodetic origin of the ENU (mocap) frame"})
    map: MapBounds | None = field(default=None, metadata={
        "doc": "clearance check: every waypoint inside this box (ENU m); absent: no box"})
    clock: ClockConfig = field(default_factory=ClockConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    taxi: TaxiConfig = field(default_factory=TaxiConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    obstacles: dict[str, float] = field(default_factory=dict, metadata={
        "gt": 0, "le": 100, "max_len": 256, "unit": "m",
        "doc": "tracked bodies other than our own -> radius: name = radius"})
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    log: LogConfig
    path: Path = field(default=Path("<config>"), metadata={"toml": None})


# ------------------------------------------------------------------ cross-field checks
def bounds_problems(b: Any) -> Iterator[tuple[str, str]]:
    """A map box (the companion's [map], an airport's [bounds])."""
    if not b.east_min < b.east_max:
        yield "east_max", f"{b.east_max} must be greater than east_min {b.east_min}"
    if not b.north_min < b.north_max:
        yield "north_max", f"{b.north_max} must be greater than north_min {b.north_min}"


def _link_endpoint(u: LinkUrl) -> tuple[str, ...]:
    """What two links may not share: a serial device, or a local (listening) or remote UDP/TCP port."""
    if u.scheme == "serial":
        return ("serial", str(u.device))
    return (u.scheme, str(u.host), str(u.port))


def _problems(c: Any) -> Iterator[tuple[str, str]]:
    a, links = c.aircraft, c.links
    seen: dict[tuple[str, ...], str] = {}
    named = [("links.fc", links.fc), ("links.soc", links.soc)] + [(f"links.gcs[{i}]", u)
                                                                  for i, u in enumerate(links.gcs)]
    for key, u in named:
        if u is None:
            continue
        other = seen.setdefault(_link_endpoint(u), key)
        if other != key:  # start-up could not open both (or would send one peer's traffic to the other)
            yield key, f"{u} is the same endpoint as {other}"
    if links.actuators.scheme == "mavlink-rc" and links.fc is None:
        yield "links.actuators", "mavlink-rc needs a flight controller link (links.fc)"
    if links.soc_system_id == a.system_id:
        yield "links.soc_system_id", f"{links.soc_system_id} is this aircraft's own system id"
    if links.mocap.body in c.obstacles:
        yield f"obstacles.{links.mocap.body}", "is our own body (links.mocap ?body=)"
    for name in a.peers:
        if name not in c.obstacles:
            yield "aircraft.peers", f"{name!r} is not a tracked body (add it to [obstacles])"
    by_icao: dict[int, str] = {}
    for name in c.obstacles:
        if name in a.peers:
            continue
        other = by_icao.setdefault(adsb_icao(name), name)
        if other != name:  # the SOC tells the reported bodies apart by this address
            yield f"obstacles.{name}", (f"has the same ADS-B address as {other!r} "
                                        "(links.adsb_icao): rename one of them")


COMPANION = Format(CompanionConfig, {MpcParams: controller_problems, MapBounds: bounds_problems,
                                     CompanionConfig: _problems})


# ------------------------------------------------------------------ reading
def parse_config(doc: Mapping[str, Any], path: str | os.PathLike[str] = "<config>", *,
                 load_keys: bool = True) -> CompanionConfig:
    """A config document (a dict) -> :class:`CompanionConfig`: the schema, the cross-field checks,
    and what the files named must be (the key loads, a signing state file is readable, no
    directory where a file goes)."""
    p = Path(path)
    cfg = replace(COMPANION.parse(doc, p), path=p)
    if load_keys:
        try:
            key = load_key(cfg.signing.key_file)
        except KeyFileError as exc:
            raise FormatError(p, "signing.key_file", str(exc)) from None
        cfg = replace(cfg, signing=replace(cfg.signing, key=key))
    if cfg.signing.state_file.is_dir():
        raise FormatError(p, "signing.state_file", f"{cfg.signing.state_file} is a directory")
    try:
        SigningStateStore(cfg.signing.state_file).check()
    except SigningStateError as exc:
        raise FormatError(p, "signing.state_file", str(exc)) from None
    if cfg.log.dir.exists() and not cfg.log.dir.is_dir():
        raise FormatError(p, "log.dir", f"{cfg.log.dir} exists and is not a directory")
    # start-up writes the restart marker and the signing state beside the state file, and the
    # flight log into log.dir: a directory it cannot create or write is refused here, not there
    for key, d in (("signing.state_file", cfg.signing.state_file.parent), ("log.dir", cfg.log.dir)):
        problem = _unwritable(d)
        if problem:
            raise FormatError(p, key, problem)
    return cfg


def _unwritable(d: Path) -> str:
    """Why start-up could not create or write directory ``d`` ("" if it can)."""
    probe = d
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return f"{d}: {probe} is not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{d}: {probe} is not writable by this user"
    return ""


def load_config(path: str | os.PathLike[str], *, load_keys: bool = True) -> CompanionConfig:
    """Read and check a config file; :class:`FormatError` naming file, key and problem."""
    return parse_config(read_toml(path), path, load_keys=load_keys)


# ------------------------------------------------------------------ writing
def lab_config(*, aircraft: AircraftConfig, fc_port: int | None, soc_port: int, qtm_port: int, ppm_device: str,
               clock: str, key_file: str | os.PathLike[str], obstacles: Mapping[str, float], geo: GeoReference,
               map: MapBounds | None, **changes: Any) -> CompanionConfig:
    """The one builder of the companions the harness and the process tests start: every peer on
    127.0.0.1 (FC and SOC links ``udpout``, the QTM server, the PPM converter's pty at 57600 baud),
    the signing state and the flight log beside the config; ``fc_port`` None: no FC link;
    ``ppm_device`` empty: the ``null:`` actuators (a run that only watches the companion).
    ``changes``: any other :class:`CompanionConfig` field (controller, failsafe, log...)."""
    links = LinksConfig(
        fc=parse_link_url(f"udpout:127.0.0.1:{fc_port}") if fc_port else None,
        soc=parse_link_url(f"udpout:127.0.0.1:{soc_port}"),
        mocap=parse_mocap_url(f"qtm://127.0.0.1:{qtm_port}?body={aircraft.id}"),
        actuators=parse_actuator_url(f"ppm:{ppm_device}?baud=57600" if ppm_device else "null:"),
        soc_system_id=SOC_SYSTEM_ID)
    base: dict[str, Any] = dict(
        aircraft=aircraft, links=links, geo=geo, map=map, clock=ClockConfig(clock), obstacles=dict(obstacles),
        signing=SigningConfig(key_file=Path(key_file), state_file=Path("state/signing.json")),
        log=LogConfig(dir=Path("log")))
    return CompanionConfig(**{**base, **changes})


__all__ = ["FormatError", "CompanionConfig", "AircraftConfig", "LinksConfig", "SigningConfig", "ClockConfig",
           "ControllerConfig", "FailsafeConfig", "TaxiConfig", "TelemetryConfig", "CalibrationConfig", "LogConfig",
           "COMPANION", "bounds_problems", "load_config", "parse_config", "lab_config"]
