#!/usr/bin/env bash
# Fresh machine (Python 3.11, root) -> install everything the tests need -> run them.
# JUnit XML lands in out/junit.xml.
set -euo pipefail
cd "$(dirname "$0")/.."
# A real browser for the SOC console test (Playwright drives Debian's Chromium; it cannot download its own).
if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test]'
# the stock tools the interop tests (tests/interop) run as peers, installed from the registry by
# the [test] extra: MAVProxy's non-interactive mavproxy.py, MAVSDK-Python's bundled mavsdk_server,
# foxglove-sdk's WebSocket server; fail here, not in the middle of the tests, if one is missing
.venv/bin/mavproxy.py --help >/dev/null
.venv/bin/python -c "import mavsdk, foxglove, jsonschema"
mkdir -p out
# Bytecode of our own packages: an editable install compiles none, and where PYTHONDONTWRITEBYTECODE
# is set nothing caches it, so every companion process the tests start would compile them again.
.venv/bin/python -m compileall -q safetaxi companion soc hil sim_models >/dev/null
# Compile the controller's generated code once, before tests start several companion
# processes at the same moment (each would otherwise compile it on its own).
.venv/bin/python -c "
from safetaxi.core.mpc import DcbfMpc, MpcParams
from safetaxi.core.mpc_native import make_solver
for cap in (4, 8):
    DcbfMpc(MpcParams(), 0.5, cap); make_solver(MpcParams(), 0.5, cap)
"
set +e
.venv/bin/python -m pytest -q --junitxml=out/junit.xml "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "no tests collected" >&2; exit 1; fi
exit "$rc"
