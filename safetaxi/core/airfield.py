"""The airfield contract: an airport layout in the local ENU frame, as the core uses it.

Reading a layout file (GeoJSON of OpenStreetMap's aeroway tagging, geo-referenced to ENU) is
``safetaxi.files.airport_geojson``; the taxiway graph built from it is
:mod:`safetaxi.core.taxiway_graph`. Units: metres, frame ENU (east, north) about the layout's
origin, already multiplied by the layout's scale factor.
"""
from __future__ import annotations

from dataclasses import dataclass

#: the aeroway values of the lines aircraft taxi on, and of the runway centrelines
TAXI_KINDS = ("taxiway", "taxilane")
LINE_KINDS = TAXI_KINDS + ("runway",)
#: the aeroway values of the points: where an aircraft waits for its slot, where it parks
HOLDING, STAND = "holding_position", "parking_position"
SPOT_KINDS = (HOLDING, STAND)
#: the lines routes follow: taxiways, taxilanes and the lead-in lines of stands mapped as a way
#: (a :class:`Way` of kind ``STAND``, from a taxiway to where the aircraft stops: its last point,
#: which is also the stand's :class:`Spot`)
ROUTE_KINDS = TAXI_KINDS + (STAND,)


@dataclass(frozen=True)
class Way:
    """A taxiway, taxilane or runway centreline, or a stand's lead-in line (kind ``STAND``)."""

    kind: str  # one of LINE_KINDS, or STAND
    ref: str  # its name ("A", "09/27"); "" when the file gives none
    points: tuple[tuple[float, float], ...]  # ENU, m
    width: float  # m
    oneway: int  # 0: both directions; +1: along the points only; -1: against them only
    feature: int  # index of the feature in the file (for messages)


@dataclass(frozen=True)
class Spot:
    """A holding position or a parking position (stand)."""

    kind: str  # one of SPOT_KINDS
    ref: str
    position: tuple[float, float]  # ENU, m
    feature: int


@dataclass(frozen=True)
class Area:
    """An apron (drawn only)."""

    ref: str
    ring: tuple[tuple[float, float], ...]  # ENU, m, closed
    feature: int


@dataclass(frozen=True)
class Airfield:
    name: str
    ways: tuple[Way, ...]
    spots: tuple[Spot, ...]
    aprons: tuple[Area, ...] = ()
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # WGS-84 lat deg, lon deg, ellipsoidal height m of ENU (0, 0)
    scale: float = 1.0  # ENU metres per metre on the ground (< 1: a small-scale lab floor)
    source: str = ""

    def spot(self, ref: str) -> Spot | None:
        return next((s for s in self.spots if s.ref == ref), None)


__all__ = ["Way", "Spot", "Area", "Airfield", "TAXI_KINDS", "LINE_KINDS", "HOLDING", "STAND", "SPOT_KINDS",
           "ROUTE_KINDS"]
