#!/usr/bin/env bash
# Fresh machine (Python 3.11, root) -> install -> the main job: the paper comparison
# (Table I) on the embedded paper scenario, with its figures in out/plots/.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[sim]'
.venv/bin/safetaxi simulate fixtures/scenarios/paper_intersection.toml --plot out/plots
