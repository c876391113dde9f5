"""The companion's TOML configuration -> :class:`CompanionConfig`.

Any problem raises :class:`ConfigError` with one line naming the file, the
key and the problem (``nv1.toml: links.soc: bad MAVLink link URL ...``); the
entry point prints it and exits 2. Unknown sections and keys are errors too
(a typo must not silently fall back to a default). Relative paths are
relative to the config file's directory.

Complete example (every key; those marked * are required)::

    [aircraft]
    id = "nv1"                     # * name used in logs and STATUSTEXT
    system_id = 1                  # * MAVLink system id of this aircraft, 1..255
    length = 0.5                   # * m, main gear to tail wheel (kinematic L)
    radius = 0.25                  # * m, footprint radius for runtime assurance
    speed = 0.4                    # m/s operating taxi speed (timing law)
    accel = 0.5                    # m/s^2 timing-law acceleration
    goal_tolerance = 0.3           # m: "arrived" within this of the last waypoint
    peers = ["nv2"]                # bodies of [obstacles] that are other aircraft: avoided like
                                   # every tracked body, but not reported to the SOC as
                                   # ADSB_VEHICLE (each aircraft reports itself)

    [links]
    fc = "udpout:127.0.0.1:14551"  # flight controller; "" = none (FC watch off)
    soc = "udpout:127.0.0.1:14560" # * the SOC / GCS
    mocap = "qtm://127.0.0.1:22223?body=nv1"   # * QTM RT server, own body
    actuators = "ppm:/dev/ttyACM0?baud=57600"  # * or mavlink-rc:, dronecan:...
    fc_system_id = 1               # the autopilot's system id (component 1)
    soc_system_id = 250            # the SOC's system id (commands, approvals)

    [signing]
    key_file = "nv1.key"           # * 32 raw bytes, 64 hex chars or a passphrase
    state_file = "nv1-signing.json"  # * persisted signing timestamps

    [geo]                          # * geodetic origin of the ENU (mocap) frame
    lat = 40.4237
    lon = -86.9212
    alt = 180.0                    # m, ellipsoidal height of the origin
    scale = 1.0                    # geodetic metres per mocap metre

    [map]                          # clearance check: every waypoint inside
    east_min = -10.0
    east_max = 10.0
    north_min = -10.0
    north_max = 10.0

    [clock]
    source = "monotonic"           # or "lockstep://127.0.0.1:17000"

    [controller]                   # MpcParams overrides (safetaxi.core.mpc)
    dt = 0.1
    horizon = 15
    d_safe = 0.35
    v_max = 1.0
    capacity = 8                   # obstacle slots of the solver
    deadline_s = 0.05              # solver budget per step (wall s)

    [failsafe]
    mocap_timeout_s = 0.3
    fc_timeout_s = 1.5
    soc_timeout_s = 3.0
    ra_horizon_s = 1.0             # runtime-assurance look-ahead
    ra_margin_m = 0.05             # added to both radii
    solver_fail_limit = 3          # consecutive brake fallbacks -> failsafe
    step_deadline_s = 0.1          # a control step longer than this -> failsafe

    [taxi]
    request_interval_s = 5.0       # clearance request repeat
    approval_validity_s = 60.0     # used when the SOC's ACK gives 0

    [telemetry]
    rate_hz = 10.0                 # >= 5
    odometry_hz = 30.0
    obstacle_hz = 2.0              # ADSB_VEHICLE per tracked obstacle (not a peer) with a fresh track

    [obstacles]                    # tracked bodies other than our own -> radius m
    nv2 = 0.25
    box1 = 0.3

    [calibration]                  # companion.calibration
    throttle_offset = 0.0526
    gain_v = 0.2857
    gain_a = 0.179
    rudder_travel_rad = 0.5235987755982988
    rudder_sign = 1

    [log]
    dir = "log"                    # * flight log directory
    max_bytes = 100000000          # rotate the flight log at this size
    level = "info"                 # Python logging level of the text log
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from safetaxi.constants import SOC_SYSTEM_ID
from safetaxi.wire.mavlink.telemetry import adsb_icao
from safetaxi.wire.lockstep import parse_lockstep_url
from safetaxi.wire.mavlink.clearance import GeoReference, MapBounds
from safetaxi.wire.mavlink.signing import KeyFileError, load_key
from safetaxi.wire.mavlink.url import LinkUrl, parse_link_url
from .mocap import MocapUrl, parse_mocap_url
from safetaxi.core.mpc import MpcParams


class ConfigError(Exception):
    """A bad configuration: ``file``, ``key`` (dotted) and ``problem``."""

    def __init__(self, file: str | os.PathLike[str], key: str | None, problem: str) -> None:
        self.file, self.key, self.problem = str(file), key, problem
        where = f"{self.file}: {key}" if key else self.file
        super().__init__(f"{where}: {problem}")


# ------------------------------------------------------------------ pieces
@dataclass(frozen=True)
class AircraftConfig:
    id: str
    system_id: int
    length: float
    radius: float
    speed: float = 0.4
    accel: float = 0.5
    goal_tolerance: float = 0.3
    peers: tuple[str, ...] = ()


@dataclass(frozen=True)
class LinksConfig:
    fc: LinkUrl | None
    soc: LinkUrl
    mocap: MocapUrl
    actuators: str
    fc_system_id: int = 1
    soc_system_id: int = SOC_SYSTEM_ID
    fc_url: str = ""
    soc_url: str = ""


@dataclass(frozen=True)
class SigningConfig:
    key_file: Path
    state_file: Path
    key: bytes = field(repr=False, default=b"")


@dataclass(frozen=True)
class ClockConfig:
    source: str = "monotonic"
    lockstep_host: str | None = None
    lockstep_port: int | None = None

    @property
    def lockstep(self) -> bool:
        return self.lockstep_port is not None


@dataclass(frozen=True)
class ControllerConfig:
    params: MpcParams
    capacity: int = 8
    deadline_s: float | None = 0.05


@dataclass(frozen=True)
class FailsafeConfig:
    mocap_timeout_s: float = 0.3
    fc_timeout_s: float = 1.5
    soc_timeout_s: float = 3.0
    ra_horizon_s: float = 1.0
    ra_margin_m: float = 0.05
    solver_fail_limit: int = 3
    step_deadline_s: float = 0.1


@dataclass(frozen=True)
class TaxiConfig:
    request_interval_s: float = 5.0
    approval_validity_s: float = 60.0


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = 10.0
    odometry_hz: float = 30.0
    obstacle_hz: float = 2.0


@dataclass(frozen=True)
class CalibrationConfig:
    throttle_offset: float = 0.0526
    gain_v: float = 0.2857
    gain_a: float = 0.179
    rudder_travel_rad: float = math.pi / 6
    rudder_sign: int = 1


@dataclass(frozen=True)
class LogConfig:
    dir: Path
    max_bytes: int = 100_000_000
    level: str = "info"


@dataclass(frozen=True)
class CompanionConfig:
    path: Path
    aircraft: AircraftConfig
    links: LinksConfig
    signing: SigningConfig
    geo: GeoReference
    map: MapBounds | None
    clock: ClockConfig
    controller: ControllerConfig
    failsafe: FailsafeConfig
    taxi: TaxiConfig
    telemetry: TelemetryConfig
    obstacles: dict[str, float]
    calibration: CalibrationConfig
    log: LogConfig


# ------------------------------------------------------------------ reader
_SECTIONS = ("aircraft", "links", "signing", "geo", "map", "clock", "controller", "failsafe",
             "taxi", "telemetry", "obstacles", "calibration", "log")
_REQUIRED_SECTIONS = ("aircraft", "links", "signing", "geo", "log")
_MPC_KEYS = {f.name: f for f in fields(MpcParams)}


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str | None, problem: str) -> ConfigError:
        return ConfigError(self.path, key, problem)

    def section(self, doc: Mapping[str, Any], name: str, allowed: set[str] | None) -> dict[str, Any]:
        if name in _REQUIRED_SECTIONS and name not in doc:
            raise self.fail(name, f"missing section [{name}]")
        sec = doc.get(name, {})
        if not isinstance(sec, dict):
            raise self.fail(name, f"must be a table [{name}], got {type(sec).__name__}")
        if allowed is not None:
            for k in sec:
                if k not in allowed:
                    raise self.fail(f"{name}.{k}", f"unknown key (known: {', '.join(sorted(allowed))})")
        return sec

    def number(self, sec: Mapping[str, Any], sect: str, key: str, default: Any = ..., *,
               low: float | None = None, high: float | None = None, low_open: bool = False,
               integer: bool = False) -> Any:
        k = f"{sect}.{key}"
        if key not in sec:
            if default is ...:
                raise self.fail(k, "missing (required)")
            return default
        v = sec[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(k, f"must be a number, got {type(v).__name__} {v!r}")
        if integer and not isinstance(v, int):
            raise self.fail(k, f"must be an integer, got {v!r}")
        if not math.isfinite(v):
            raise self.fail(k, f"must be finite, got {v!r}")
        if low is not None and (v <= low if low_open else v < low):
            raise self.fail(k, f"{v!r} out of range: must be {'>' if low_open else '>='} {low}")
        if high is not None and v > high:
            raise self.fail(k, f"{v!r} out of range: must be <= {high}")
        return int(v) if integer else float(v)

    def string(self, sec: Mapping[str, Any], sect: str, key: str, default: Any = ...) -> Any:
        k = f"{sect}.{key}"
        if key not in sec:
            if default is ...:
                raise self.fail(k, "missing (required)")
            return default
        v = sec[key]
        if not isinstance(v, str):
            raise self.fail(k, f"must be a string, got {type(v).__name__} {v!r}")
        return v

    def path_of(self, sec: Mapping[str, Any], sect: str, key: str) -> Path:
        v = self.string(sec, sect, key).strip()
        if not v:
            raise self.fail(f"{sect}.{key}", "empty path")
        p = Path(os.path.expanduser(v))
        return p if p.is_absolute() else (self.path.parent / p)


def _actuator_url_problem(url: str) -> str | None:
    """None if the actuator URL parses (the backend re-checks the rest when opening)."""
    scheme, sep, rest = url.partition(":")
    scheme = scheme.lower()
    if not sep or scheme not in ("ppm", "mavlink-rc", "dronecan", "null"):
        return f"{url!r}: unsupported actuator URL (use ppm:/dev/ttyX?baud=N, mavlink-rc:, dronecan:... or null:)"
    try:
        if scheme == "ppm":
            from .actuators.ppm import parse_ppm_url

            opts = parse_ppm_url(url)
            if not str(opts["device"]).startswith("/"):
                return f"{url!r}: ppm needs an absolute device path, e.g. ppm:/dev/ttyACM0?baud=57600"
        elif scheme == "dronecan" and not rest:
            return f"{url!r}: dronecan needs an interface, e.g. dronecan:virtual:0?node=10"
        elif scheme == "null" and rest.strip("/"):
            return f"{url!r}: 'null:' takes no arguments"
    except ValueError as exc:
        return str(exc)
    return None


def _names(r: _Reader, sec: Mapping[str, Any], sect: str, key: str) -> tuple[str, ...]:
    v = sec.get(key, [])
    if not isinstance(v, list) or not all(isinstance(x, str) and x.strip() for x in v):
        raise r.fail(f"{sect}.{key}", f"must be a list of non-empty names, got {v!r}")
    if len(set(v)) != len(v):
        raise r.fail(f"{sect}.{key}", f"lists a name twice: {v!r}")
    return tuple(v)


def load_config(path: str | os.PathLike[str], *, load_keys: bool = True) -> CompanionConfig:
    """Read and validate a config file; :class:`ConfigError` on any problem."""
    p = Path(path)
    r = _Reader(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise r.fail(None, "config file does not exist") from None
    except IsADirectoryError:
        raise r.fail(None, "is a directory, not a config file") from None
    except OSError as exc:
        raise r.fail(None, f"cannot be read: {exc.strerror}") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise r.fail(None, "is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise r.fail(None, f"TOML syntax error: {exc}") from None
    return parse_config(doc, p, load_keys=load_keys)


def parse_config(doc: Mapping[str, Any], path: str | os.PathLike[str] = "<config>", *,
                 load_keys: bool = True) -> CompanionConfig:
    p = Path(path)
    r = _Reader(p)
    for name in doc:
        if name not in _SECTIONS:
            raise r.fail(name, f"unknown section (known: {', '.join(_SECTIONS)})")

    # [aircraft]
    s = r.section(doc, "aircraft", {f.name for f in fields(AircraftConfig)})
    aid = r.string(s, "aircraft", "id").strip()
    if not aid:
        raise r.fail("aircraft.id", "empty")
    aircraft = AircraftConfig(
        id=aid,
        system_id=r.number(s, "aircraft", "system_id", integer=True, low=1, high=255),
        length=r.number(s, "aircraft", "length", low=0, low_open=True, high=10),
        radius=r.number(s, "aircraft", "radius", low=0, low_open=True, high=10),
        speed=r.number(s, "aircraft", "speed", 0.4, low=0, low_open=True, high=5),
        accel=r.number(s, "aircraft", "accel", 0.5, low=0, low_open=True, high=10),
        goal_tolerance=r.number(s, "aircraft", "goal_tolerance", 0.3, low=0, low_open=True),
        peers=_names(r, s, "aircraft", "peers"),
    )

    # [links]
    s = r.section(doc, "links", {"fc", "soc", "mocap", "actuators", "fc_system_id", "soc_system_id"})
    fc_url = r.string(s, "links", "fc", "").strip()
    fc = None
    if fc_url:
        try:
            fc = parse_link_url(fc_url)
        except ValueError as exc:
            raise r.fail("links.fc", str(exc)) from None
    soc_url = r.string(s, "links", "soc").strip()
    try:
        soc = parse_link_url(soc_url)
    except ValueError as exc:
        raise r.fail("links.soc", str(exc)) from None
    try:
        mocap = parse_mocap_url(r.string(s, "links", "mocap").strip())
    except ValueError as exc:
        raise r.fail("links.mocap", str(exc)) from None
    act = r.string(s, "links", "actuators").strip()
    problem = _actuator_url_problem(act)
    if problem:
        raise r.fail("links.actuators", problem)
    if act.startswith("mavlink-rc") and fc is None:
        raise r.fail("links.actuators", "mavlink-rc needs a flight controller link (links.fc)")
    fc_sys = r.number(s, "links", "fc_system_id", 1, integer=True, low=1, high=255)
    soc_sys = r.number(s, "links", "soc_system_id", 250, integer=True, low=1, high=255)
    if soc_sys == aircraft.system_id:
        raise r.fail("links.soc_system_id", f"{soc_sys} is this aircraft's own system id")
    links = LinksConfig(fc, soc, mocap, act, fc_sys, soc_sys, fc_url, soc_url)

    # [signing]
    s = r.section(doc, "signing", {"key_file", "state_file"})
    key_file = r.path_of(s, "signing", "key_file")
    state_file = r.path_of(s, "signing", "state_file")
    key = b""
    if load_keys:
        try:
            key = load_key(key_file)
        except KeyFileError as exc:
            raise r.fail("signing.key_file", str(exc)) from None
    if state_file.exists() and state_file.is_dir():
        raise r.fail("signing.state_file", f"{state_file} is a directory")
    signing = SigningConfig(key_file, state_file, key)

    # [geo]
    s = r.section(doc, "geo", {"lat", "lon", "alt", "scale"})
    lat = r.number(s, "geo", "lat", low=-89.999999, high=89.999999)
    lon = r.number(s, "geo", "lon", low=-180, high=180)
    alt = r.number(s, "geo", "alt", 0.0, low=-500, high=10000)
    scale = r.number(s, "geo", "scale", 1.0, low=0, low_open=True, high=1e6)
    geo = GeoReference(lat, lon, alt, scale)

    # [map]
    bounds = None
    if "map" in doc:
        s = r.section(doc, "map", {"east_min", "east_max", "north_min", "north_max"})
        vals = [r.number(s, "map", k) for k in ("east_min", "east_max", "north_min", "north_max")]
        if not vals[0] < vals[1]:
            raise r.fail("map.east_max", f"{vals[1]} must be greater than east_min {vals[0]}")
        if not vals[2] < vals[3]:
            raise r.fail("map.north_max", f"{vals[3]} must be greater than north_min {vals[2]}")
        bounds = MapBounds(*vals)

    # [clock]
    s = r.section(doc, "clock", {"source"})
    src = r.string(s, "clock", "source", "monotonic").strip()
    if src == "monotonic":
        clock = ClockConfig(src)
    elif src.startswith("lockstep://"):
        try:
            host, port = parse_lockstep_url(src)
        except ValueError as exc:
            raise r.fail("clock.source", str(exc)) from None
        clock = ClockConfig(src, host, port)
    else:
        raise r.fail("clock.source", f"{src!r}: expected \"monotonic\" or \"lockstep://HOST:PORT\"")

    # [controller]
    s = r.section(doc, "controller", set(_MPC_KEYS) | {"capacity", "deadline_s"})
    overrides: dict[str, Any] = {}
    for k, v in s.items():
        if k in ("capacity", "deadline_s"):
            continue
        f = _MPC_KEYS[k]
        default = getattr(MpcParams(), k)
        if isinstance(default, tuple) or k in ("q", "r", "p"):
            if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                  and math.isfinite(x) and x >= 0 for x in v):
                raise r.fail(f"controller.{k}", f"must be a list of non-negative numbers, got {v!r}")
            want = len(default) if default is not None else 4
            if len(v) != want:
                raise r.fail(f"controller.{k}", f"needs {want} values, got {len(v)}")
            overrides[k] = tuple(float(x) for x in v)
        elif k in ("horizon", "max_iter"):
            overrides[k] = r.number(s, "controller", k, integer=True, low=1, high=200)
        elif k == "deadline_s" or f.name == "deadline_s":
            pass
        else:
            overrides[k] = r.number(s, "controller", k, low=0 if k == "v_min" else 0.0,
                                    low_open=k not in ("v_min",))
    params = replace(MpcParams(), **overrides)
    if params.v_min >= params.v_max:
        raise r.fail("controller.v_max", f"{params.v_max} must be greater than v_min {params.v_min}")
    if params.gamma > 1:
        raise r.fail("controller.gamma", f"{params.gamma} out of range (0, 1]")
    if params.phi_max >= math.pi / 2:
        raise r.fail("controller.phi_max", f"{params.phi_max} rad must be < pi/2")
    capacity = r.number(s, "controller", "capacity", 8, integer=True, low=0, high=64)
    deadline = r.number(s, "controller", "deadline_s", 0.05, low=0, low_open=True, high=10)
    controller = ControllerConfig(params, capacity, deadline)

    # [failsafe]
    s = r.section(doc, "failsafe", {f.name for f in fields(FailsafeConfig)})
    fs = FailsafeConfig(
        mocap_timeout_s=r.number(s, "failsafe", "mocap_timeout_s", 0.3, low=0, low_open=True),
        fc_timeout_s=r.number(s, "failsafe", "fc_timeout_s", 1.5, low=0, low_open=True),
        soc_timeout_s=r.number(s, "failsafe", "soc_timeout_s", 3.0, low=0, low_open=True),
        ra_horizon_s=r.number(s, "failsafe", "ra_horizon_s", 1.0, low=0, low_open=True, high=30),
        ra_margin_m=r.number(s, "failsafe", "ra_margin_m", 0.05, low=0),
        solver_fail_limit=r.number(s, "failsafe", "solver_fail_limit", 3, integer=True, low=1),
        step_deadline_s=r.number(s, "failsafe", "step_deadline_s", 0.1, low=0, low_open=True),
    )

    # [taxi]
    s = r.section(doc, "taxi", {f.name for f in fields(TaxiConfig)})
    taxi = TaxiConfig(
        request_interval_s=r.number(s, "taxi", "request_interval_s", 5.0, low=0, low_open=True),
        approval_validity_s=r.number(s, "taxi", "approval_validity_s", 60.0, low=0, low_open=True),
    )

    # [telemetry]
    s = r.section(doc, "telemetry", {"rate_hz", "odometry_hz", "obstacle_hz"})
    tel = TelemetryConfig(
        rate_hz=r.number(s, "telemetry", "rate_hz", 10.0, low=5.0, high=200),
        odometry_hz=r.number(s, "telemetry", "odometry_hz", 30.0, low=0, low_open=True, high=500),
        obstacle_hz=r.number(s, "telemetry", "obstacle_hz", 2.0, low=0, low_open=True, high=50),
    )

    # [obstacles]
    s = r.section(doc, "obstacles", None)
    obstacles: dict[str, float] = {}
    for name in s:
        obstacles[name] = r.number(s, "obstacles", name, low=0, low_open=True, high=100)
    if mocap.body in obstacles:
        raise r.fail(f"obstacles.{mocap.body}", "is our own body (links.mocap ?body=)")
    for name in aircraft.peers:
        if name not in obstacles:
            raise r.fail("aircraft.peers", f"{name!r} is not a tracked body (add it to [obstacles])")
    by_icao: dict[int, str] = {}
    for name in obstacles:
        if name in aircraft.peers:
            continue
        other = by_icao.setdefault(adsb_icao(name), name)
        if other != name:
            # the SOC tells the reported bodies apart by this address
            raise r.fail(f"obstacles.{name}", f"has the same ADS-B address as {other!r} "
                                              "(links.adsb_icao): rename one of them")

    # [calibration]
    s = r.section(doc, "calibration", {f.name for f in fields(CalibrationConfig)})
    cal = CalibrationConfig(
        throttle_offset=r.number(s, "calibration", "throttle_offset", 0.0526, low=0, high=1),
        gain_v=r.number(s, "calibration", "gain_v", 0.2857, low=0),
        gain_a=r.number(s, "calibration", "gain_a", 0.179, low=0),
        rudder_travel_rad=r.number(s, "calibration", "rudder_travel_rad", math.pi / 6,
                                   low=0, low_open=True, high=math.pi / 2),
        rudder_sign=r.number(s, "calibration", "rudder_sign", 1, integer=True),
    )
    if cal.rudder_sign not in (-1, 1):
        raise r.fail("calibration.rudder_sign", f"{cal.rudder_sign} must be 1 or -1")

    # [log]
    s = r.section(doc, "log", {f.name for f in fields(LogConfig)})
    level = r.string(s, "log", "level", "info").lower()
    if level not in ("debug", "info", "warning", "error"):
        raise r.fail("log.level", f"{level!r}: use debug, info, warning or error")
    log = LogConfig(r.path_of(s, "log", "dir"),
                    r.number(s, "log", "max_bytes", 100_000_000, integer=True, low=10_000), level)
    if log.dir.exists() and not log.dir.is_dir():
        raise r.fail("log.dir", f"{log.dir} exists and is not a directory")

    return CompanionConfig(p, aircraft, links, signing, geo, bounds, clock, controller, fs, taxi,
                           tel, obstacles, cal, log)


__all__ = [
    "ConfigError", "CompanionConfig", "AircraftConfig", "LinksConfig", "MocapUrl", "SigningConfig",
    "ClockConfig", "ControllerConfig", "FailsafeConfig", "TaxiConfig", "TelemetryConfig",
    "CalibrationConfig", "LogConfig", "load_config", "parse_config",
]
