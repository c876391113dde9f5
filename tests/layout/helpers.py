"""GeoJSON layouts written the way OpenStreetMap exports them: features with the aeroway tags,
positions [lon, lat] (WGS-84), converted from ENU about an origin with pymap3d."""
from __future__ import annotations

import json
from pathlib import Path

import pymap3d

ORIGIN = (40.4237, -86.9212, 180.0)


def lonlat(e: float, n: float, origin=ORIGIN, scale: float = 1.0) -> list[float]:
    lat, lon, _ = pymap3d.enu2geodetic(e / scale, n / scale, 0.0, *origin)
    return [float(lon), float(lat)]


def line(kind: str, pts, scale: float = 1.0, **tags) -> dict:
    return {"type": "Feature", "properties": {"aeroway": kind, **tags},
            "geometry": {"type": "LineString", "coordinates": [lonlat(e, n, scale=scale) for e, n in pts]}}


def point(kind: str, p, scale: float = 1.0, **tags) -> dict:
    return {"type": "Feature", "properties": {"aeroway": kind, **tags},
            "geometry": {"type": "Point", "coordinates": lonlat(*p, scale=scale)}}


def collection(features: list[dict], scale: float = 1.0, **extra) -> dict:
    return {"type": "FeatureCollection", "safetaxi": {"origin": list(ORIGIN), "scale": scale}, "features": features,
            **extra}


def cross(arm: float = 100.0, **tags) -> list[dict]:
    """A four-way junction at the origin: taxiways W and E along east, N and S along north,
    stands at the ends of W, E and S, a holding position on N and a runway across N's end."""
    return [
        line("taxiway", [(-arm, 0.0), (0.0, 0.0)], ref="W", width="20", **tags),
        line("taxiway", [(0.0, 0.0), (arm, 0.0)], ref="E", width="20"),
        line("taxiway", [(0.0, -arm), (0.0, 0.0)], ref="S", width="20"),
        line("taxiway", [(0.0, 0.0), (0.0, arm)], ref="N", width="20"),
        line("runway", [(-2 * arm, arm), (2 * arm, arm)], ref="09/27", width="30"),
        point("parking_position", (-arm, 0.0), ref="SW1"),
        point("parking_position", (arm, 0.0), ref="SE1"),
        point("parking_position", (0.0, -arm), ref="SS1"),
        point("holding_position", (0.0, 0.6 * arm), ref="H1"),
    ]


def write(tmp: Path, doc, name: str = "layout.geojson") -> Path:
    p = tmp / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p
