"""The live Foxglove view (foxglove-sdk's WebSocket server) of the harness and of the SOC, watched
with a client speaking the Foxglove WebSocket protocol (``foxglove_client``): channels advertised
with their JSON Schemas, messages that validate against them, Unix-time log times."""
from __future__ import annotations

import asyncio
import json
import threading
import time

from jsonschema import Draft202012Validator

from safetaxi.files.foxglove_scene import SCENE_UPDATE_SCHEMA, aircraft_entity, scene_update
from safetaxi.wire.foxglove_live import LiveView

from .foxglove_client import watch

UNIX_2020_NS = 1_577_836_800 * 10**9


def _validate(got) -> None:
    """Every message against the schema its channel advertised."""
    by_topic = {ch["topic"]: ch for ch in got.channels.values()}
    for topic, ns, data in got.messages:
        ch = by_topic[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", ch
        errors = list(Draft202012Validator(json.loads(ch["schema"])).iter_errors(json.loads(data)))
        assert not errors, (topic, errors[0].message)
        assert ns >= UNIX_2020_NS, (topic, ns)


def test_live_view_speaks_the_foxglove_websocket_protocol():
    view = LiveView("test", port=0)
    stop = threading.Event()
    sent: list[bytes] = []

    def publish() -> None:
        k = 0
        while not stop.is_set():
            t = 1_700_000_000.0 + k * 0.05
            data = json.dumps(scene_update([aircraft_entity(t, "nv1", 0, 0.1 * k, 0.0, 0.0, 0.5, 0.25)])).encode()
            sent.append(data)
            view.publish("/scene", "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, int(round(t * 1e9)), data)
            k += 1
            stop.wait(0.05)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        got = asyncio.run(watch(view.url, lambda g: len(g.messages) >= 5, timeout_s=20))
    finally:
        stop.set()
        th.join(5)
        view.close()
    assert got.server_info is not None and got.server_info["name"] == "test"
    (ch,) = got.channels.values()
    assert ch["topic"] == "/scene" and ch["schemaName"] == "foxglove.SceneUpdate"
    assert json.loads(ch["schema"]) == SCENE_UPDATE_SCHEMA
    assert len(got.messages) >= 5 and all(d in sent for _t, _ns, d in got.messages)
    _validate(got)
    t0 = json.loads(got.messages[0][2])["entities"][0]["timestamp"]
    assert got.messages[0][1] == t0["sec"] * 10**9 + t0["nsec"]  # log time = the message's own time


def test_the_harness_serves_its_run_live():
    """The paper scenario in real time with a live view; the run is stopped (as by Ctrl-C) once the
    client has seen every topic, so a slow client cannot outlast it."""
    import socket

    from hil.harness import Harness
    from tests.hil.test_replay import SCENARIO

    with socket.socket() as s:  # a free TCP port for the server
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    loop = asyncio.new_event_loop()
    run = loop.create_task(Harness(SCENARIO, "safetaxi", 1.0, None, None, foxglove_port=port).run())
    ended: dict = {}

    def harness() -> None:
        try:
            ended["result"] = loop.run_until_complete(run)
        except asyncio.CancelledError:
            ended["cancelled"] = True
        finally:
            loop.close()

    th = threading.Thread(target=harness, daemon=True)
    th.start()
    want = {"/scene", "/plant/tf", "/mocap/tf", "/mocap/qtm", "/plant/nv1", "/mavlink/nv1/fc/from_companion"}
    try:
        got = asyncio.run(watch(f"ws://127.0.0.1:{port}", lambda g: want <= g.topics() and any(
            e["id"] == "aircraft/nv4" for u in g.of("/scene") for e in u["entities"]), timeout_s=90, connect_timeout_s=90))
    finally:
        loop.call_soon_threadsafe(run.cancel)
        th.join(120)
    assert not th.is_alive()
    assert want <= got.topics(), (got.topics(), ended)
    _validate(got)
    assert ended == {"cancelled": True}, ended  # stopped by the test, not ended on its own


def test_the_soc_serves_its_picture_live(tmp_path):
    """The SOC process with ``[foxglove] port``: its map, the aircraft it tracks (here from a
    signed stand-in companion) and their location, as the Foxglove app would see them."""
    import socket
    import subprocess
    import sys

    from safetaxi.paths import program_env
    from tests.soc.helpers import FakeCompanion, key_of, write_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = write_config(tmp_path, extra=f"[foxglove]\nport = {port}\n")
    out = open(tmp_path / "soc.out", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "soc", str(cfg)], cwd=str(tmp_path), env=program_env(),
                            stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    comp = None
    try:
        import re

        end = time.monotonic() + 60
        m = None
        while m is None and time.monotonic() < end and proc.poll() is None:
            m = re.search(r"MAVLink: udp port (\d+)", (tmp_path / "soc.out").read_text(errors="replace"))
            time.sleep(0.05)
        assert m, (tmp_path / "soc.out").read_text()
        comp = FakeCompanion(int(m.group(1)), 1, key=key_of(1))
        stop = threading.Event()

        def fly() -> None:
            while not stop.is_set():
                comp.telemetry(1.5, 2.5)
                stop.wait(0.1)

        th = threading.Thread(target=fly, daemon=True)
        th.start()
        try:
            def seen(g) -> bool:  # the aircraft and the map (re-sent every 2 s for a view opened late)
                ids = {e["id"].split("/")[0] + ("/nv1" if e["id"] == "aircraft/nv1" else "")
                       for u in g.of("/soc/scene") for e in u["entities"]}
                # the location channel is advertised with its first fix, which a view subscribes to
                # only after: wait for a fix it received
                return {"aircraft/nv1", "map", "zone"} <= ids and bool(g.of("/soc/nv1/location"))

            got = asyncio.run(watch(f"ws://127.0.0.1:{port}", seen, timeout_s=30))
        finally:
            stop.set()
            th.join(5)
            kinds = {e["id"].split("/")[0] for u in got.of("/soc/scene") for e in u["entities"]}
        assert {"map", "zone", "aircraft"} <= kinds, kinds
        (ac,) = [e for u in got.of("/soc/scene") for e in u["entities"] if e["id"] == "aircraft/nv1"][-1:]
        assert abs(ac["cubes"][0]["pose"]["position"]["x"] - 1.5) < 0.05
        assert got.of("/soc/nv1/location") and got.of("/soc/nv1/location")[-1]["latitude"] != 0
        _validate(got)
    finally:
        if comp is not None:
            comp.close()
        from hil.processes import stop_process_group

        stop_process_group(proc)
        out.close()
