"""Ports for the harness's children (``hil.ports``): never one the kernel hands out to a
``bind(0)``, never the same one to two harnesses at once, never one already bound."""
from __future__ import annotations

import json
import socket
import subprocess
import sys

from hil import ports
from safetaxi.paths import program_env

TAKE = """
import json, sys, time
from hil.ports import free_udp_port
sys.stdin.readline()  # start together
print(json.dumps([free_udp_port() for _ in range(200)]), flush=True)
sys.stdin.readline()  # hold the reservations until the parent has both lists
"""


def test_two_harnesses_at_once_never_get_the_same_port():
    procs = [subprocess.Popen([sys.executable, "-c", TAKE], env=program_env(), stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    taken = [set(json.loads(p.stdout.readline())) for p in procs]
    for p in procs:
        p.stdin.write("done\n")
        p.stdin.flush()
        assert p.wait(timeout=60) == 0
    lo, hi = ports.reserved_range()
    ephemeral_first = int(ports.EPHEMERAL_RANGE.read_text().split()[0])
    assert hi < ephemeral_first and all(len(t) == 200 for t in taken)
    assert not taken[0] & taken[1]
    assert all(lo <= p <= hi for t in taken for p in t)


def test_a_bound_port_is_skipped(monkeypatch):
    lo, hi = ports.reserved_range()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        for candidate in range(lo, hi):
            try:
                busy.bind(("127.0.0.1", candidate))
                break
            except OSError:
                continue
        # the next port this process does not hold already and nothing has bound (another test
        # of this session may have either)
        other = next(p for p in range(candidate + 1, hi + 1) if p not in ports._held and ports._bindable(p))
        picks, draw = iter([candidate, other]), ports._rng.randint
        monkeypatch.setattr(ports._rng, "randint", lambda a, b: next(picks, None) or draw(a, b))
        assert ports.free_udp_port() == other  # the bound one was passed over
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", other))  # and the one handed out is free to bind
