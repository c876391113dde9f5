"""Where things are: the directory that holds the packages, and a checkout's fixtures.

A program started by the harness, a rig or a benchmark gets ``SOURCE_ROOT`` first on
its ``PYTHONPATH`` (:func:`program_env`), so it runs exactly this copy of the code,
also from a checkout that is not installed.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

#: the directory holding ``safetaxi``, ``companion``, ``soc``, ``hil``, ``sim_models``
SOURCE_ROOT = Path(__file__).resolve().parents[1]
#: the checkout's fixtures (scenarios, fault files, layouts, golden recordings)
FIXTURES = SOURCE_ROOT / "fixtures"
#: the paper scenario (Table I)
PAPER_SCENARIO = FIXTURES / "scenarios" / "paper_intersection.toml"


def program_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with ``SOURCE_ROOT`` first on ``PYTHONPATH``."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = str(SOURCE_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env
