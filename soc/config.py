"""The SOC's TOML configuration -> :class:`SocConfig`.

Any problem raises :class:`ConfigError` naming the file, the key and the
problem (one line; the entry point prints it and exits 2). Unknown sections
and keys are errors. Relative paths are relative to the config file's
directory.

Complete example (``*`` = required)::

    [soc]
    system_id = 250                # MAVLink system id of the SOC (component 190)

    [mavlink]
    endpoint = "udpin://0.0.0.0:14560"   # * one endpoint for every aircraft
    link_timeout_s = 3.0           # no message for this long -> lost-link alert
    heartbeat_hz = 1.0             # SOC HEARTBEAT to every known aircraft
    obstacle_timeout_s = 2.0       # a tracked obstacle (ADSB_VEHICLE) no aircraft reported
                                   # for this long leaves the console
    gcs = ["udpout://127.0.0.1:14550"]   # stock GCSs beside the SOC (QGroundControl, MAVProxy:
                                   # `mavproxy.py --master=udpin:0.0.0.0:14550`), udpout only;
                                   # default none. Each gets every MAVLink packet the SOC accepted
                                   # from an aircraft, unchanged (still signed: a GCS without the
                                   # keys reads signed MAVLink 2, it cannot verify it) and the
                                   # SOC's own HEARTBEAT (MAV_TYPE_GCS, system_id / 190,
                                   # unsigned) at heartbeat_hz. Nothing from a GCS is read:
                                   # GCS commands to the aircraft do not go through the SOC.

    [signing]
    state_file = "soc-signing.json"  # * persisted signing timestamps (per aircraft)

    [[aircraft]]                   # * one per aircraft
    id = "nv1"                     # * the route name in the map source
    system_id = 1                  # * the companion's MAVLink system id
    key_file = "nv1.key"           # * its signing key (same formats as the companion)

    [geo]                          # * geodetic origin of the ENU (mocap) frame, like the companion's
    lat = 40.4237
    lon = -86.9212
    alt = 180.0
    scale = 1.0

    [map]                          # * exactly one of:
    scenario = "../fixtures/scenarios/paper_intersection.toml"
    # airport = "../fixtures/airports/paper_intersection.toml"

    [database]
    path = "soc-audit.sqlite"      # * the audit trail (SQLite, WAL)

    [web]
    host = "127.0.0.1"
    port = 8080                    # 0 = any free port (tests)
    update_hz = 10.0               # console WebSocket updates (>= 5)
    session_ttl_s = 43200

    [accounts]
    file = "accounts.json"         # * operators and viewers (soc.auth)

    [clock]
    source = "system"              # or "lockstep://127.0.0.1:PORT": simulation time from the HIL
                                   # harness (safetaxi.wire.lockstep TICK/DONE); every SOC time then is it

    [planning]
    start_delay_s = 5.0            # a planned batch starts this long after planning (plus each
                                   # route's own start_time when the map is a scenario)
    batch_window_s = 1.0           # requests within this window are planned together
    validity_s = 60                # the approval's validity (COMMAND_ACK result_param2)
    deny_cooldown_s = 30.0         # a denied aircraft's requests are denied for this long
    auto_approve = false           # approve every uploaded clearance as operator "auto" (unattended
                                   # HIL and demo runs; audited like an operator's approval)

    [alerts]
    route_tolerance_m = 0.5        # off the cleared route beyond this -> alert
    slot_tolerance_s = 2.0         # inside a zone this long outside its slot -> alert
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from safetaxi.wire.lockstep import parse_lockstep_url
from safetaxi.wire.mavlink.clearance import GeoReference
from safetaxi.wire.mavlink.signing import KeyFileError, load_key
from safetaxi.wire.mavlink.url import LinkUrl, parse_link_url


class ConfigError(Exception):
    def __init__(self, file: str | os.PathLike[str], key: str | None, problem: str) -> None:
        self.file, self.key, self.problem = str(file), key, problem
        where = f"{self.file}: {key}" if key else self.file
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class AircraftEntry:
    id: str
    system_id: int
    key_file: Path
    key: bytes = field(repr=False, default=b"")


@dataclass(frozen=True)
class MapSource:
    kind: str  # "scenario" | "airport"
    path: Path


@dataclass(frozen=True)
class WebConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    update_hz: float = 10.0
    session_ttl_s: float = 12 * 3600.0


@dataclass(frozen=True)
class PlanningConfig:
    start_delay_s: float = 5.0
    batch_window_s: float = 1.0
    validity_s: int = 60
    deny_cooldown_s: float = 30.0
    auto_approve: bool = False


@dataclass(frozen=True)
class ClockConfig:
    source: str = "system"
    lockstep_host: str = ""
    lockstep_port: int = 0

    @property
    def lockstep(self) -> bool:
        return self.source != "system"


@dataclass(frozen=True)
class AlertConfig:
    route_tolerance_m: float = 0.5
    slot_tolerance_s: float = 2.0


@dataclass(frozen=True)
class SocConfig:
    source: Path
    system_id: int
    endpoint: LinkUrl
    endpoint_url: str
    link_timeout_s: float
    heartbeat_hz: float
    signing_state_file: Path
    aircraft: tuple[AircraftEntry, ...]
    geo: GeoReference
    map: MapSource
    database: Path
    web: WebConfig
    accounts_file: Path
    planning: PlanningConfig
    alerts: AlertConfig
    clock: ClockConfig = ClockConfig()
    obstacle_timeout_s: float = 2.0
    gcs: tuple[LinkUrl, ...] = ()

    def aircraft_by_sysid(self, sysid: int) -> AircraftEntry | None:
        return next((a for a in self.aircraft if a.system_id == sysid), None)


_SECTIONS: dict[str, set[str]] = {
    "soc": {"system_id"},
    "mavlink": {"endpoint", "link_timeout_s", "heartbeat_hz", "obstacle_timeout_s", "gcs"},
    "signing": {"state_file"},
    "geo": {"lat", "lon", "alt", "scale"},
    "map": {"scenario", "airport"},
    "database": {"path"},
    "web": {"host", "port", "update_hz", "session_ttl_s"},
    "accounts": {"file"},
    "planning": {"start_delay_s", "batch_window_s", "validity_s", "deny_cooldown_s", "auto_approve"},
    "clock": {"source"},
    "alerts": {"route_tolerance_m", "slot_tolerance_s"},
}
_AIRCRAFT_KEYS = {"id", "system_id", "key_file"}


class _R:
    def __init__(self, path: Path) -> None:
        self.file = path
        self.base = path.parent

    def fail(self, key: str | None, problem: str) -> ConfigError:
        return ConfigError(self.file, key, problem)

    def section(self, doc: Mapping[str, Any], name: str, required: bool = False) -> dict[str, Any]:
        sec = doc.get(name)
        if sec is None:
            if required:
                raise self.fail(name, "missing section")
            return {}
        if not isinstance(sec, dict):
            raise self.fail(name, "must be a table")
        for k in sec:
            if k not in _SECTIONS[name]:
                raise self.fail(f"{name}.{k}", "unknown key")
        return sec

    def number(self, sec: Mapping[str, Any], key: str, where: str, default: Any = ..., *,
               integer: bool = False, low: float | None = None, high: float | None = None,
               positive: bool = False) -> Any:
        if key not in sec:
            if default is ...:
                raise self.fail(where, "missing")
            return default
        v = sec[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise self.fail(where, f"must be {'an integer' if integer else 'a number'}, got {v!r}")
        if not math.isfinite(float(v)):
            raise self.fail(where, "must be finite")
        if positive and v <= 0:
            raise self.fail(where, f"must be > 0, got {v}")
        if low is not None and v < low:
            raise self.fail(where, f"must be >= {low}, got {v}")
        if high is not None and v > high:
            raise self.fail(where, f"must be <= {high}, got {v}")
        return int(v) if integer else float(v)

    def string(self, sec: Mapping[str, Any], key: str, where: str, default: Any = ...) -> Any:
        if key not in sec:
            if default is ...:
                raise self.fail(where, "missing")
            return default
        v = sec[key]
        if not isinstance(v, str) or not v.strip():
            raise self.fail(where, f"must be a non-empty string, got {v!r}")
        return v

    def boolean(self, sec: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
        v = sec.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(where, f"must be true or false, got {v!r}")
        return v

    def path(self, sec: Mapping[str, Any], key: str, where: str) -> Path:
        p = Path(self.string(sec, key, where)).expanduser()
        return p if p.is_absolute() else (self.base / p)


def load_config(path: str | os.PathLike[str], *, load_keys: bool = True) -> SocConfig:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(p, None, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(p, None, f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(p, None, f"not valid TOML: {exc}") from None
    return parse_config(doc, p, load_keys=load_keys)


def parse_config(doc: Mapping[str, Any], path: str | os.PathLike[str] = "<config>", *,
                 load_keys: bool = True) -> SocConfig:
    r = _R(Path(path))
    for name in doc:
        if name not in _SECTIONS and name != "aircraft":
            raise r.fail(name, "unknown section")
    soc = r.section(doc, "soc")
    system_id = r.number(soc, "system_id", "soc.system_id", 250, integer=True, low=1, high=255)

    ml = r.section(doc, "mavlink", required=True)
    url_text = r.string(ml, "endpoint", "mavlink.endpoint")
    try:
        endpoint = parse_link_url(url_text)
    except ValueError as exc:
        raise r.fail("mavlink.endpoint", str(exc)) from None
    if endpoint.scheme != "udpin":
        raise r.fail("mavlink.endpoint", f"must be a udpin:// endpoint (the aircraft send to it), got {url_text!r}")
    link_timeout = r.number(ml, "link_timeout_s", "mavlink.link_timeout_s", 3.0, positive=True)
    hb_hz = r.number(ml, "heartbeat_hz", "mavlink.heartbeat_hz", 1.0, positive=True)
    obstacle_timeout = r.number(ml, "obstacle_timeout_s", "mavlink.obstacle_timeout_s", 2.0, positive=True)
    gcs = _gcs(r, ml.get("gcs", []), endpoint)

    sg = r.section(doc, "signing", required=True)
    state_file = r.path(sg, "state_file", "signing.state_file")

    raw_ac = doc.get("aircraft")
    if not isinstance(raw_ac, list) or not raw_ac:
        raise r.fail("aircraft", "at least one [[aircraft]] table is required")
    aircraft: list[AircraftEntry] = []
    for i, a in enumerate(raw_ac):
        w = f"aircraft[{i}]"
        if not isinstance(a, dict):
            raise r.fail(w, "must be a table")
        for k in a:
            if k not in _AIRCRAFT_KEYS:
                raise r.fail(f"{w}.{k}", "unknown key")
        ident = r.string(a, "id", f"{w}.id")
        sysid = r.number(a, "system_id", f"{w}.system_id", integer=True, low=1, high=255)
        if sysid == system_id:
            raise r.fail(f"{w}.system_id", f"{sysid} is the SOC's own system id")
        kf = r.path(a, "key_file", f"{w}.key_file")
        key = b""
        if load_keys:
            try:
                key = load_key(kf)
            except KeyFileError as exc:
                raise r.fail(f"{w}.key_file", str(exc)) from None
        if any(x.id == ident for x in aircraft):
            raise r.fail(f"{w}.id", f"duplicate aircraft id {ident!r}")
        if any(x.system_id == sysid for x in aircraft):
            raise r.fail(f"{w}.system_id", f"duplicate system id {sysid}")
        aircraft.append(AircraftEntry(ident, sysid, kf, key))

    g = r.section(doc, "geo", required=True)
    try:
        geo = GeoReference(r.number(g, "lat", "geo.lat"), r.number(g, "lon", "geo.lon"),
                           r.number(g, "alt", "geo.alt", 0.0), r.number(g, "scale", "geo.scale", 1.0, positive=True))
    except ValueError as exc:
        raise r.fail("geo", str(exc)) from None

    mp = r.section(doc, "map", required=True)
    kinds = [k for k in ("scenario", "airport") if k in mp]
    if len(kinds) != 1:
        raise r.fail("map", "give exactly one of 'scenario' or 'airport'")
    map_src = MapSource(kinds[0], r.path(mp, kinds[0], f"map.{kinds[0]}"))
    if not map_src.path.is_file():
        raise r.fail(f"map.{kinds[0]}", f"no such file {str(map_src.path)!r}")

    db = r.section(doc, "database", required=True)
    database = r.path(db, "path", "database.path")

    wb = r.section(doc, "web")
    web = WebConfig(
        host=r.string(wb, "host", "web.host", "127.0.0.1"),
        port=r.number(wb, "port", "web.port", 8080, integer=True, low=0, high=65535),
        update_hz=r.number(wb, "update_hz", "web.update_hz", 10.0, low=5.0, high=60.0),
        session_ttl_s=r.number(wb, "session_ttl_s", "web.session_ttl_s", 12 * 3600.0, positive=True),
    )
    ac = r.section(doc, "accounts", required=True)
    accounts = r.path(ac, "file", "accounts.file")

    pl = r.section(doc, "planning")
    planning = PlanningConfig(
        start_delay_s=r.number(pl, "start_delay_s", "planning.start_delay_s", 5.0, low=0.5, high=3600.0),
        batch_window_s=r.number(pl, "batch_window_s", "planning.batch_window_s", 1.0, low=0.0, high=60.0),
        validity_s=r.number(pl, "validity_s", "planning.validity_s", 60, integer=True, low=1, high=86400),
        deny_cooldown_s=r.number(pl, "deny_cooldown_s", "planning.deny_cooldown_s", 30.0, low=0.0),
        auto_approve=r.boolean(pl, "auto_approve", "planning.auto_approve", False),
    )
    clock = _clock(r, r.section(doc, "clock"))
    al = r.section(doc, "alerts")
    alerts = AlertConfig(
        route_tolerance_m=r.number(al, "route_tolerance_m", "alerts.route_tolerance_m", 0.5, positive=True),
        slot_tolerance_s=r.number(al, "slot_tolerance_s", "alerts.slot_tolerance_s", 2.0, low=0.0),
    )
    return SocConfig(Path(path), system_id, endpoint, url_text, link_timeout, hb_hz, state_file,
                     tuple(aircraft), geo, map_src, database, web, accounts, planning, alerts, clock,
                     obstacle_timeout_s=obstacle_timeout, gcs=gcs)


def _gcs(r: _R, raw: Any, endpoint: LinkUrl) -> tuple[LinkUrl, ...]:
    if not isinstance(raw, list):
        raise r.fail("mavlink.gcs", f"must be a list of udpout:// URLs, got {raw!r}")
    out = []
    for i, text in enumerate(raw):
        where = f"mavlink.gcs[{i}]"
        if not isinstance(text, str):
            raise r.fail(where, f"must be a udpout:// URL, got {text!r}")
        try:
            url = parse_link_url(text)
        except ValueError as exc:
            raise r.fail(where, str(exc)) from None
        if url.scheme != "udpout":
            raise r.fail(where, f"must be a udpout:// URL (the SOC sends to the GCS), got {text!r}")
        if url.port == endpoint.port and url.host in ("127.0.0.1", "localhost", endpoint.host):
            raise r.fail(where, f"{text!r} is the SOC's own endpoint: the aircraft's packets would come back")
        out.append(url)
    return tuple(out)


def _clock(r: _R, sec: Mapping[str, Any]) -> ClockConfig:
    src = r.string(sec, "source", "clock.source", "system")
    if src == "system":
        return ClockConfig()
    try:
        host, port = parse_lockstep_url(src)
    except ValueError as exc:
        raise r.fail("clock.source", f"{exc} (or \"system\")") from None
    return ClockConfig(src, host, port)


__all__ = ["ConfigError", "AircraftEntry", "MapSource", "WebConfig", "PlanningConfig", "AlertConfig",
           "ClockConfig", "SocConfig", "load_config", "parse_config"]
