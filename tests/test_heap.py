"""The start-up heap freeze: what is garbage already is collected first (a frozen cycle would never
be), the rest is out of the collector's sight, and later garbage is still collected. In a child
process: freezing is for the life of a process."""
from __future__ import annotations

import subprocess
import sys

CHILD = r"""
import gc, weakref
from safetaxi.heap import freeze_startup_heap

class Node:
    pass

def cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return weakref.ref(a)

dead_before = cycle()           # garbage at start-up: a cycle only the collector frees
kept = [Node() for _ in range(1000)]
frozen = freeze_startup_heap()
assert dead_before() is None, "a start-up cycle was frozen, never to be freed"
assert frozen == gc.get_freeze_count() >= 1000, (frozen, gc.get_freeze_count())
dead_after = cycle()            # garbage made after the freeze
gc.collect()
assert dead_after() is None, "garbage made after the freeze was not collected"
print("ok", frozen)
"""


def test_the_freeze_collects_first_keeps_the_rest_and_later_garbage_still_goes():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok ")
