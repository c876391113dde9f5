"""The start-up heap moved out of the cyclic garbage collector's sight, once at each program's start.

A full (generation 2) collection walks every tracked object: in the process of ``safetaxi bench
layout`` (numpy, scipy, networkx and the planner loaded) ~73,000 objects and 28-29 ms on this
2-core machine, and one came in about one route-and-resolve of its 50-aircraft grid in three (the
planner makes tens of thousands of small objects per plan), which then took ~110 ms instead of
~80 ms. The modules, configuration and layout loaded at start-up live as long as the process, so
:func:`freeze_startup_heap` collects what is garbage already and freezes the rest (``gc.freeze``):
the collections that follow walk only what was made since. It is called by ``python -m soc`` and
``python -m companion`` once they are started, and by the planner's benchmark before it times.
"""
from __future__ import annotations

import gc


def freeze_startup_heap() -> int:
    """Collect, then freeze every object alive; returns how many the collector now skips."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


__all__ = ["freeze_startup_heap"]
