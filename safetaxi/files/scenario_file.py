"""Read a scenario TOML file into the core's ``Scenario`` (the only I/O of scenarios)."""
from __future__ import annotations

import tomllib
from pathlib import Path

from safetaxi.core.scenario import Scenario, ScenarioError, parse_scenario


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict; an unreadable or invalid file raises ScenarioError naming it."""
    source = str(path)
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(source, "(file)", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "(file)", f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "(toml)", f"not valid TOML: {exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    return parse_scenario(read_toml(path), str(path))
