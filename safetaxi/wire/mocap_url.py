"""Motion-capture URLs (the companion's ``[links] mocap``): ``qtm://HOST[:PORT]?body=NAME[&...]``.

``qtm://HOST[:PORT]?body=NAME[&frames=allframes|frequency:N|frequencydivisor:N][&version=1.25][&timeout=5]``:
port default 22223 (QTM's little-endian RT port); ``frames`` default
``allframes``; ``body`` = the own aircraft's rigid-body name, required;
``version`` the RT protocol (>= 1.8, qtm_rt's least); ``timeout`` s.
``str(url)`` writes it back. Problems raise ``ValueError`` naming the URL.
"""
from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qs, quote, urlsplit

DEFAULT_PORT = 22223


@dataclass(frozen=True)
class MocapUrl:
    host: str
    port: int = DEFAULT_PORT
    body: str = ""
    frames: str = "allframes"
    version: str = "1.25"
    timeout: float = 5.0

    def __str__(self) -> str:
        return (f"qtm://{self.host}:{self.port}?body={quote(self.body, safe='')}&frames={self.frames}"
                f"&version={self.version}&timeout={self.timeout!r}")


def parse_mocap_url(url: str) -> MocapUrl:
    """Parse ``qtm://HOST:PORT?body=NAME&frames=...``; ``ValueError`` naming the problem."""
    try:
        u = urlsplit(url)
    except ValueError as e:
        raise ValueError(f"mocap URL {url!r}: {e}") from None
    if u.scheme != "qtm":
        raise ValueError(f"mocap URL {url!r}: scheme must be qtm://")
    if not u.hostname:
        raise ValueError(f"mocap URL {url!r}: missing host")
    try:
        port = u.port if u.port is not None else DEFAULT_PORT
    except ValueError:
        raise ValueError(f"mocap URL {url!r}: bad port") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"mocap URL {url!r}: port {port} out of range")
    if u.path not in ("", "/"):
        raise ValueError(f"mocap URL {url!r}: unexpected path {u.path!r}")
    q = parse_qs(u.query, keep_blank_values=True)
    allowed = {"body", "frames", "version", "timeout"}
    bad = set(q) - allowed
    if bad:
        raise ValueError(f"mocap URL {url!r}: unknown option(s) {sorted(bad)} (allowed: {sorted(allowed)})")
    for k, v in q.items():
        if len(v) != 1:
            raise ValueError(f"mocap URL {url!r}: option {k!r} given more than once")
    body = q.get("body", [""])[0].strip()
    if not body:
        raise ValueError(f"mocap URL {url!r}: missing body=NAME (the aircraft's rigid body)")
    if not body.isprintable() or len(body) > 64:
        raise ValueError(f"mocap URL {url!r}: body {body!r} must be 1..64 printable characters")
    frames = q.get("frames", ["allframes"])[0].strip().lower()
    if frames != "allframes":
        kind, _, n = frames.partition(":")
        try:
            ok = kind in ("frequency", "frequencydivisor") and float(n) > 0
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"mocap URL {url!r}: frames must be allframes, frequency:N or "
                             f"frequencydivisor:N, got {frames!r}")
    version = q.get("version", ["1.25"])[0]
    try:
        major, minor = (int(x) for x in version.split("."))
    except ValueError:
        raise ValueError(f"mocap URL {url!r}: bad version {version!r}") from None
    if (major, minor) < (1, 8):
        raise ValueError(f"mocap URL {url!r}: qtm_rt needs protocol version >= 1.8")
    try:
        timeout = float(q.get("timeout", ["5"])[0])
    except ValueError:
        raise ValueError(f"mocap URL {url!r}: bad timeout") from None
    if not timeout > 0:
        raise ValueError(f"mocap URL {url!r}: timeout must be > 0")
    return MocapUrl(u.hostname, port, body, frames, f"{major}.{minor}", timeout)


__all__ = ["DEFAULT_PORT", "MocapUrl", "parse_mocap_url"]
