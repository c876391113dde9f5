"""The SOC's live Foxglove view (``[foxglove] port``): what the console shows, for the Foxglove app.

A Foxglove WebSocket server (:class:`safetaxi.wire.foxglove_live.LiveView`) on which the SOC
publishes, ``update_hz`` times a second, from the same snapshot the console draws
(``SocCore.snapshot``) and its map:

* ``/soc/scene`` (``foxglove.SceneUpdate``): the taxiways, the routes (the cleared route of an
  aircraft taxiing, else its map route), the conflict zones and the map box (every 2 s, so a view
  opened late has them); every aircraft where its telemetry puts it, with its taxi state; every
  tracked obstacle (ADS-B reports of the aircraft), shown while it is re-sent;
* ``/soc/<id>/location`` (``foxglove.LocationFix``): each aircraft on Foxglove's Map panel.

Log times are the SOC's Unix time (the lockstep clock's in the HIL harness).
"""
from __future__ import annotations

import json
import math
from typing import Any

from safetaxi.files.flightlog import FOXGLOVE_SCHEMAS
from safetaxi.files.foxglove_scene import (aircraft_entity, foxglove_time, map_entities, obstacle_entity,
                                           scene_update)
from safetaxi.files.soc_config import FoxgloveConfig
from safetaxi.wire.foxglove_live import LiveView

STATIC_EVERY_S = 2.0
OBSTACLE_RADIUS_M = 0.3  # ADSB_VEHICLE carries no size


class SocFoxgloveView:
    def __init__(self, core: Any, cfg: FoxgloveConfig) -> None:
        self.core = core
        self.cfg = cfg
        self.view = LiveView("safetaxi-soc", host=cfg.host, port=cfg.port)
        self._next: float | None = None
        self._next_static: float | None = None
        sc = core.map.scenario
        self.shapes = {a.id: (a.length, a.radius) for a in sc.aircraft}
        self.index = {a.id: k for k, a in enumerate(core.cfg.aircraft)}

    def _publish(self, topic: str, schema: str, t: float, obj: Any) -> None:
        data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
        self.view.publish(topic, schema, FOXGLOVE_SCHEMAS[schema], int(round(t * 1e9)), data)

    def maybe_publish(self) -> None:
        t = float(self.core.wall())
        if self._next is not None and t < self._next:
            return
        self._next = t + 1.0 / self.cfg.update_hz
        snap = self.core.snapshot()
        entities = []
        if self._next_static is None or t >= self._next_static:
            self._next_static = t + STATIC_EVERY_S
            m = self.core.map.to_json()
            cleared = {a["id"]: a["route"] for a in snap["aircraft"] if a.get("route")}
            entities += map_entities(
                t, taxiways=[(tw["id"], tw["points"]) for tw in m["taxiways"]],
                routes=[(aid, cleared.get(aid, pts)) for aid, pts in m["routes"].items()],
                zones=[(z["id"], z["center"], z["radius"]) for z in m["intersections"]], bounds=m["bounds"])
        geo = self.core.cfg.geo
        for a in snap["aircraft"]:
            if a["position"] is None:
                continue
            x, y = a["position"]
            heading = a["heading"] if a["heading"] is not None and math.isfinite(a["heading"]) else 0.0
            length, radius = self.shapes.get(a["id"], (0.5, 0.25))
            entities.append(aircraft_entity(t, a["id"], self.index.get(a["id"], 0), x, y, heading, length, radius,
                                            a["state_name"]))
            lat, lon = geo.to_geodetic(x, y)
            self._publish(f"/soc/{a['id']}/location", "foxglove.LocationFix", t, {
                "timestamp": foxglove_time(t), "frame_id": "", "latitude": lat, "longitude": lon,
                "altitude": geo.h0, "position_covariance": [0.0] * 9, "position_covariance_type": 0})
        for o in snap["tracked"]:
            entities.append(obstacle_entity(t, o["callsign"] or o["id"], o["position"][0], o["position"][1],
                                            OBSTACLE_RADIUS_M, lifetime_s=3.0 / self.cfg.update_hz))
        self._publish("/soc/scene", "foxglove.SceneUpdate", t, scene_update(entities))

    def close(self) -> None:
        self.view.close()


__all__ = ["SocFoxgloveView"]
