"""``safetaxi bench``'s MPC figures count solves only: a parked aircraft's braked steps are none."""
from __future__ import annotations

from safetaxi.bench.core import run


def test_the_solve_counts_leave_out_parked_steps():
    methods = run()["methods"]
    st = methods["safetaxi"]
    # SAFE-TAXI's solves all converge on the paper scenario (tests/core/test_closed_loop.py pins
    # its traces); counted with the parked steps it read 76.6 %
    assert st["outcome"] == "completed" and st["success_rate"] == 1.0
    assert 0.0 < methods["naive"]["success_rate"] < 1.0  # the naive controller's solves do fail
