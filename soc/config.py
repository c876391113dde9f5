"""The SOC's TOML configuration -> :class:`SocConfig`.

The format (every key, its unit, default and bounds, and a commented
complete example) is ``docs/formats.md``, "SOC config". The schema and its
reader are the shared layer's (:mod:`safetaxi.files.soc_config`: the harness
writes these files too); this module is the SOC's name for them. Any problem
raises :class:`FormatError` naming the file, the key and the problem (one
line; the entry point prints it and exits 2). Unknown sections and keys are
errors. Relative paths are relative to the config file's directory.
"""
from __future__ import annotations

from safetaxi.files.soc_config import (AircraftEntry, AlertConfig, ClockConfig, FormatError, MapSource,
                                       PlanningConfig, SocConfig, WebConfig, load_config, parse_config)

__all__ = ["FormatError", "AircraftEntry", "MapSource", "WebConfig", "PlanningConfig", "AlertConfig",
           "ClockConfig", "SocConfig", "load_config", "parse_config"]
