"""What the fuzz campaign (:mod:`.fuzz`) fuzzes against: a loopback SOC's files, and every TOML
format's real fixture with one value replaced (:func:`mutated_docs`)."""
from __future__ import annotations

import copy
import hashlib
import os
import random
import tomllib
from pathlib import Path
from typing import Any, Callable, Iterator

from safetaxi.constants import LAB_ORIGIN
from safetaxi.files.accounts import add_account
from safetaxi.files.soc_config import MapSource, load_config, loopback_config
from safetaxi.files.toml_write import dumps_toml, to_toml
from safetaxi.paths import FIXTURES, SOURCE_ROOT
from safetaxi.wire.mavlink.clearance import GeoReference

AIRCRAFT = {"nv1": 1, "nv2": 2, "nv3": 3, "nv4": 4}  # the paper scenario's aircraft


def soc_config(work: Path) -> Any:
    """A loopback SOC on the paper scenario, its keys and accounts in ``work``."""
    work.mkdir(parents=True, exist_ok=True)
    for a, s in AIRCRAFT.items():
        (work / f"{a}.key").write_text(hashlib.sha256(f"fuzz key {s}".encode()).hexdigest() + "\n")
        os.chmod(work / f"{a}.key", 0o600)
    add_account(work / "accounts.json", "alice", "operator", "alice-operator-pw")
    cfg = loopback_config([(a, s, f"{a}.key") for a, s in AIRCRAFT.items()], geo=GeoReference(*LAB_ORIGIN, 1.0),
                          map=MapSource(scenario=FIXTURES / "scenarios" / "paper_intersection.toml"))
    path = work / "soc.toml"
    path.write_text(dumps_toml(to_toml(cfg, omit_defaults=False)))
    return load_config(path)


def _formats() -> dict[str, tuple[Callable[[dict], Any], dict]]:
    from hil.faults import parse_faults
    from safetaxi.files.companion_config import COMPANION
    from safetaxi.files.scenario_file import parse_scenario
    from safetaxi.files.soc_config import SOC
    from soc.layout import AIRPORT

    def doc(path: Path) -> dict:
        return tomllib.loads(path.read_text())

    soc_doc = to_toml(loopback_config([("nv1", 1, "nv1.key")], geo=GeoReference(*LAB_ORIGIN, 1.0),
                                      map=MapSource(scenario=FIXTURES / "scenarios" / "paper_intersection.toml")),
                      omit_defaults=False)
    out = {
        "scenario": (lambda d: parse_scenario(d, "<fuzz scenario>"), doc(FIXTURES / "scenarios" / "paper_intersection.toml")),
        "airport": (lambda d: AIRPORT.parse(d, FIXTURES / "airports" / "fuzz.toml"),
                    doc(FIXTURES / "airports" / "paper_intersection.toml")),
        "companion": (lambda d: COMPANION.parse(d, SOURCE_ROOT / "deploy" / "fuzz.toml"),
                      doc(SOURCE_ROOT / "deploy" / "nv1.toml")),
        "soc": (lambda d: SOC.parse(d, FIXTURES / "fuzz-soc.toml"), soc_doc),
    }
    for p in sorted((FIXTURES / "faults").glob("*.toml")):
        out[f"faults/{p.stem}"] = (lambda d: parse_faults(d, "<fuzz faults>"), doc(p))
    return out


FORMATS = _formats()

_WEIRD = (0, -1, 1e12, -1e12, 1e308, float("inf"), float("nan"), 2**63, -(2**63) - 1, True, "", " ", "x" * 10_000,
          "nv1\u202e", "nv\U0001f600", "\x00", "../../etc/passwd", "udpin://0.0.0.0:0", "qtm://h?body=a",
          "lockstep://127.0.0.1:1", [], [0], [[0, 0]] * 3, [1e12, 0], {}, {"x": 1}, [1] * 20_000)


def _leaves(obj: Any, path: tuple = ()) -> Iterator[tuple]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list) and obj and all(isinstance(x, (dict, list)) for x in obj):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    else:
        yield path


def _mutated(rng: random.Random, doc: dict) -> dict:
    d = copy.deepcopy(doc)
    paths = list(_leaves(d))
    path = rng.choice(paths)
    parent = d
    for k in path[:-1]:
        parent = parent[k]
    op = rng.random()
    if op < 0.1:
        del parent[path[-1]]
    elif op < 0.2 and isinstance(parent, dict):
        parent[rng.choice(("extra", "x\u202e", path[-1] + "_"))] = rng.choice(_WEIRD)
    elif op < 0.6:
        parent[path[-1]] = rng.choice(_WEIRD)
    else:
        v = parent[path[-1]]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            parent[path[-1]] = v * rng.choice((-1, 10, 1e6, 1e-9, 0))
        elif isinstance(v, str):
            parent[path[-1]] = v + rng.choice(("\u202e", "\U0001f600", "\x7f", " ", "x" * 100))
        elif isinstance(v, list):
            parent[path[-1]] = v * rng.choice((0, 2, 500))
        else:
            parent[path[-1]] = rng.choice(_WEIRD)
    return d


def mutated_docs(rng: random.Random) -> Iterator[tuple[str, Callable[[dict], Any], dict]]:
    """One mutation of every format's fixture: (format name, its parser, the document)."""
    for name, (parse, doc) in FORMATS.items():
        yield name, parse, _mutated(rng, doc)


__all__ = ["AIRCRAFT", "FORMATS", "soc_config", "mutated_docs"]
