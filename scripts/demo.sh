#!/usr/bin/env bash
# Fresh machine (Python 3.11, root) -> install -> the main job:
#  1. the paper comparison (Table I) on the embedded paper scenario, figures in out/plots/;
#  2. the whole system on it: the SOC (its console's address is printed first), the HIL
#     harness with four real companion processes, the emulators and the FMU plants, at
#     wall-clock speed; the SOC approves the clearances itself (--auto-approve: unattended)
#     and the run ends with its results table.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[sim,hil,soc]'
# bytecode of our own packages (an editable install compiles none): each companion starts without compiling them
.venv/bin/python -m compileall -q safetaxi companion soc hil sim_models >/dev/null
.venv/bin/safetaxi simulate fixtures/scenarios/paper_intersection.toml --plot out/plots
.venv/bin/safetaxi hil run fixtures/scenarios/paper_intersection.toml --soc real --auto-approve --speed 1
