"""The SOC's TOML configuration <-> :class:`SocConfig` (format: ``docs/formats.md``, "SOC config").

The dataclasses below are the schema (:mod:`safetaxi.files.toml_schema`);
:class:`SocConfig`'s fields are where the SOC wants them, their ``toml``
metadata where they live in the file (``[mavlink] endpoint`` is
``SocConfig.endpoint``). Relative paths are relative to the config file's
directory. :func:`loopback_config` is the one builder of the SOCs the
harness, the benchmarks and the tests start (on 127.0.0.1, files beside the
config); ``safetaxi.files.toml_write.dumps`` writes them.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from safetaxi.constants import MAX_AIRCRAFT, SOC_SYSTEM_ID
from safetaxi.wire.lockstep import parse_lockstep_url
from safetaxi.wire.mavlink.clearance import GeoReference
from safetaxi.wire.mavlink.signing import KeyFileError, SigningStateError, SigningStateStore, load_key
from safetaxi.wire.mavlink.url import LinkUrl, parse_link_url

from .toml_schema import Format, FormatError, read_toml

_SYSID = {"ge": 1, "le": 255}


def _endpoint(text: str) -> LinkUrl:
    url = parse_link_url(text)
    if url.scheme != "udpin":
        raise ValueError(f"must be a udpin:// endpoint (the aircraft send to it), got {text!r}")
    return url


def _gcs(text: str) -> LinkUrl:
    url = parse_link_url(text)
    if url.scheme != "udpout":
        raise ValueError(f"must be a udpout:// URL (the SOC sends to the GCS), got {text!r}")
    return url


def _clock_source(text: str) -> str:
    if text != "system":
        try:
            parse_lockstep_url(text)
        except ValueError as exc:
            raise ValueError(f"{exc} (or \"system\")") from None
    return text


@dataclass(frozen=True, kw_only=True)
class AircraftEntry:
    id: str = field(metadata={"name": True, "doc": "the route name in the map source"})
    system_id: int = field(metadata={**_SYSID, "doc": "the companion's MAVLink system id"})
    key_file: Path = field(metadata={"doc": "its signing key (same formats as the companion's)"})
    key: bytes = field(default=b"", repr=False, metadata={"toml": None})


@dataclass(frozen=True)
class MapSource:
    """``[map]``: exactly one of the two."""

    scenario: Path | None = field(default=None, metadata={"doc": "a scenario file as the map"})
    airport: Path | None = field(default=None, metadata={"doc": "an airport layout file as the map"})

    @property
    def kind(self) -> str:  # "scenario" | "airport"
        return "scenario" if self.scenario is not None else "airport"

    @property
    def path(self) -> Path:
        return self.scenario if self.scenario is not None else self.airport  # type: ignore[return-value]


@dataclass(frozen=True)
class WebConfig:
    host: str = field(default="127.0.0.1", metadata={"name": True, "doc": "the console's address"})
    port: int = field(default=8080, metadata={"ge": 0, "le": 65535, "doc": "its port; 0 = any free port (tests)"})
    update_hz: float = field(default=10.0, metadata={"ge": 5, "le": 60, "unit": "Hz",
                                                     "doc": "console WebSocket updates"})
    session_ttl_s: float = field(default=12 * 3600.0, metadata={"gt": 0, "le": 30 * 86_400, "unit": "s",
                                                                "doc": "a login lasts this long"})
    tls_cert: Path | None = field(default=None, metadata={
        "doc": "PEM certificate (chain): the console speaks HTTPS only, with Secure cookies and HSTS"})
    tls_key: Path | None = field(default=None, metadata={"doc": "its PEM private key (keep it mode 0600)"})
    tls_self_signed: bool = field(default=False, metadata={
        "doc": "make a self-signed certificate and key at tls_cert / tls_key on the first start if absent"})

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @property
    def loopback(self) -> bool:
        """Bound to the loopback interface only (no other machine can reach the console)."""
        return self.host in ("localhost", "::1") or self.host.startswith("127.")


@dataclass(frozen=True)
class PlanningConfig:
    start_delay_s: float = field(default=5.0, metadata={
        "ge": 0.5, "le": 3600, "unit": "s",
        "doc": "a planned batch starts this long after planning (plus each route's own start_time when the map "
               "is a scenario)"})
    batch_window_s: float = field(default=1.0, metadata={"ge": 0, "le": 60, "unit": "s",
                                                         "doc": "requests within this window are planned together"})
    validity_s: int = field(default=60, metadata={"ge": 1, "le": 86_400, "unit": "s",
                                                  "doc": "the approval's validity (COMMAND_ACK result_param2)"})
    deny_cooldown_s: float = field(default=30.0, metadata={
        "ge": 0, "le": 86_400, "unit": "s", "doc": "a denied aircraft's requests are denied for this long"})
    auto_approve: bool = field(default=False, metadata={
        "doc": "approve every uploaded clearance as operator \"auto\" (unattended HIL and demo runs; audited)"})


@dataclass(frozen=True)
class ClockConfig:
    source: str = field(default="system", metadata={
        "parse": _clock_source,
        "doc": "\"system\", or \"lockstep://127.0.0.1:PORT\": simulation time from the HIL harness"})
    lockstep_host: str = field(default="", init=False)
    lockstep_port: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.source != "system":
            host, port = parse_lockstep_url(self.source)
            object.__setattr__(self, "lockstep_host", host)
            object.__setattr__(self, "lockstep_port", port)

    @property
    def lockstep(self) -> bool:
        return self.source != "system"


@dataclass(frozen=True)
class FoxgloveConfig:
    """``[foxglove]``: a live Foxglove WebSocket view of what the SOC knows (``soc.foxglove_view``)."""

    port: int = field(metadata={"ge": 1, "le": 65535, "doc": "the WebSocket port (the Foxglove app's ws://HOST:PORT)"})
    host: str = field(default="127.0.0.1", metadata={"doc": "the address it listens on (0.0.0.0: every interface)"})
    update_hz: float = field(default=5.0, metadata={"gt": 0, "le": 50, "unit": "Hz", "doc": "how often it publishes"})


@dataclass(frozen=True)
class AlertConfig:
    route_tolerance_m: float = field(default=0.5, metadata={"gt": 0, "le": 100, "unit": "m",
                                                            "doc": "off the cleared route beyond this -> alert"})
    slot_tolerance_s: float = field(default=2.0, metadata={
        "ge": 0, "le": 3600, "unit": "s", "doc": "inside a zone this long outside its slot -> alert"})


@dataclass(frozen=True, kw_only=True)
class SocConfig:
    system_id: int = field(default=SOC_SYSTEM_ID, metadata={
        "toml": "soc.system_id", **_SYSID, "doc": "MAVLink system id of the SOC (component 190)"})
    endpoint: LinkUrl = field(metadata={"toml": "mavlink.endpoint", "parse": _endpoint,
                                        "doc": "one udpin:// endpoint for every aircraft"})
    link_timeout_s: float = field(default=3.0, metadata={
        "toml": "mavlink.link_timeout_s", "gt": 0, "le": 600, "unit": "s",
        "doc": "no message for this long -> lost-link alert"})
    heartbeat_hz: float = field(default=1.0, metadata={
        "toml": "mavlink.heartbeat_hz", "gt": 0, "le": 50, "unit": "Hz", "doc": "SOC HEARTBEAT to every known aircraft"})
    obstacle_timeout_s: float = field(default=2.0, metadata={
        "toml": "mavlink.obstacle_timeout_s", "gt": 0, "le": 600, "unit": "s",
        "doc": "a tracked obstacle (ADSB_VEHICLE) no aircraft reported for this long leaves the console"})
    gcs: tuple[LinkUrl, ...] = field(default=(), metadata={
        "toml": "mavlink.gcs", "parse": _gcs, "what": "a udpout:// URL (a string)", "max_len": 16,
        "doc": "stock GCSs beside the SOC, udpout:// only: each gets every MAVLink packet the SOC accepted from "
               "an aircraft, unchanged, and the SOC's HEARTBEAT; nothing from a GCS is read"})
    signing_state_file: Path = field(metadata={"toml": "signing.state_file",
                                               "doc": "persisted signing timestamps (per aircraft)"})
    aircraft: tuple[AircraftEntry, ...] = field(default=(), metadata={"min_len": 1, "max_len": MAX_AIRCRAFT,
                                                                       "doc": "one per aircraft"})
    geo: GeoReference = field(metadata={"doc": "geodetic origin of the ENU (mocap) frame, like the companions'"})
    map: MapSource = field(metadata={"doc": "the map the SOC plans on and draws: exactly one of its two keys"})
    database: Path = field(metadata={"toml": "database.path", "doc": "the audit trail (SQLite, WAL)"})
    web: WebConfig = field(default_factory=WebConfig)
    accounts_file: Path = field(metadata={"toml": "accounts.file", "doc": "operators and viewers (soc.auth)"})
    clock: ClockConfig = field(default_factory=ClockConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    alerts: AlertConfig = field(default_factory=AlertConfig)
    foxglove: FoxgloveConfig | None = field(default=None, metadata={"doc": "absent: no live Foxglove view"})
    source: Path = field(default=Path("<config>"), metadata={"toml": None})

    def aircraft_by_sysid(self, sysid: int) -> AircraftEntry | None:
        return next((a for a in self.aircraft if a.system_id == sysid), None)


# ------------------------------------------------------------------ cross-field checks
def _map_problems(m: Any) -> Iterator[tuple[str, str]]:
    given = [k for k in ("scenario", "airport") if getattr(m, k) is not None]
    if len(given) != 1:
        yield "", "give exactly one of 'scenario' or 'airport'"
    elif not getattr(m, given[0]).is_file():
        yield given[0], f"no such file {str(getattr(m, given[0]))!r}"


def _web_problems(w: Any) -> Iterator[tuple[str, str]]:
    if (w.tls_cert is None) != (w.tls_key is None):
        yield "tls_key" if w.tls_key is None else "tls_cert", "give both tls_cert and tls_key, or neither"
    elif w.tls_cert is not None and not w.tls_self_signed:
        for k in ("tls_cert", "tls_key"):
            if not getattr(w, k).is_file():
                yield k, f"no such file {str(getattr(w, k))!r} (tls_self_signed = true makes one)"
    if w.tls_self_signed and w.tls_cert is None:
        yield "tls_self_signed", "needs tls_cert and tls_key: where to write them"


def _problems(c: Any) -> Iterator[tuple[str, str]]:
    for i, a in enumerate(c.aircraft):
        if a.system_id == c.system_id:
            yield f"aircraft[{i}].system_id", f"{a.system_id} is the SOC's own system id"
        if any(x.id == a.id for x in c.aircraft[:i]):
            yield f"aircraft[{i}].id", f"duplicate aircraft id {a.id!r}"
        if any(x.system_id == a.system_id for x in c.aircraft[:i]):
            yield f"aircraft[{i}].system_id", f"duplicate system id {a.system_id}"
    for i, url in enumerate(c.gcs):
        if url.port == c.endpoint.port and url.host in ("127.0.0.1", "localhost", c.endpoint.host):
            yield f"mavlink.gcs[{i}]", f"{str(url)!r} is the SOC's own endpoint: the aircraft's packets would come back"


SOC = Format(SocConfig, {MapSource: _map_problems, WebConfig: _web_problems, SocConfig: _problems})


def parse_config(doc: Mapping[str, Any], path: str | os.PathLike[str] = "<config>", *,
                 load_keys: bool = True) -> SocConfig:
    p = Path(path)
    cfg = replace(SOC.parse(doc, p), source=p)
    if load_keys:
        aircraft = []
        for i, a in enumerate(cfg.aircraft):
            try:
                aircraft.append(replace(a, key=load_key(a.key_file)))
            except KeyFileError as exc:
                raise FormatError(p, f"aircraft[{i}].key_file", str(exc)) from None
        cfg = replace(cfg, aircraft=tuple(aircraft))
    try:
        SigningStateStore(cfg.signing_state_file).check()
    except SigningStateError as exc:
        raise FormatError(p, "signing.state_file", str(exc)) from None
    return cfg


def load_config(path: str | os.PathLike[str], *, load_keys: bool = True) -> SocConfig:
    """Read and check a SOC config file; :class:`FormatError` naming file, key and problem."""
    return parse_config(read_toml(path), path, load_keys=load_keys)


def loopback_config(aircraft: Iterable[tuple[str, int, str | os.PathLike[str]]], *, geo: GeoReference,
                    map: MapSource, **changes: Any) -> SocConfig:
    """A SOC on 127.0.0.1 (an ephemeral MAVLink port, web port 0), its files beside the config:
    ``aircraft`` = (id, system id, key file); ``changes``: any other :class:`SocConfig` field."""
    base: dict[str, Any] = dict(
        endpoint=parse_link_url("udpin://127.0.0.1:0"), signing_state_file=Path("soc-signing.json"),
        aircraft=tuple(AircraftEntry(id=a, system_id=s, key_file=Path(k)) for a, s, k in aircraft),
        geo=geo, map=map, database=Path("soc-audit.sqlite"), accounts_file=Path("accounts.json"),
        web=WebConfig(port=0))
    return SocConfig(**{**base, **changes})


__all__ = ["FormatError", "AircraftEntry", "MapSource", "WebConfig", "PlanningConfig", "AlertConfig", "FoxgloveConfig",
           "ClockConfig", "SocConfig", "SOC", "load_config", "parse_config", "loopback_config"]
