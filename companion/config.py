"""The companion's TOML configuration -> :class:`CompanionConfig`.

The format (every key, its unit, default and bounds) is ``docs/formats.md``,
"Companion config"; a commented complete example is ``deploy/nv1.toml``. The
schema and its reader are the shared layer's
(:mod:`safetaxi.files.companion_config`: the harness writes these files too);
this module is the companion's name for them. Any problem raises
:class:`FormatError` with one line naming the file, the key and the problem
(``nv1.toml: links.soc: bad MAVLink link URL ...``); the entry point prints it
and exits 2. :func:`load_config` checks everything start-up depends on
except opening devices and ports, so ``companion --check`` refuses what the
program would.
"""
from __future__ import annotations

from safetaxi.files.companion_config import (AircraftConfig, CalibrationConfig, ClockConfig, CompanionConfig,
                                             ControllerConfig, FailsafeConfig, FormatError, LinksConfig, LogConfig,
                                             SigningConfig, TaxiConfig, TelemetryConfig, load_config, parse_config)
from safetaxi.wire.mocap_url import MocapUrl

__all__ = [
    "FormatError", "CompanionConfig", "AircraftConfig", "LinksConfig", "MocapUrl", "SigningConfig",
    "ClockConfig", "ControllerConfig", "FailsafeConfig", "TaxiConfig", "TelemetryConfig",
    "CalibrationConfig", "LogConfig", "load_config", "parse_config",
]
