#!/usr/bin/env bash
# Fresh machine (Python 3.11, root) -> install everything the tests need -> run them.
# JUnit XML lands in out/junit.xml.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test]'
mkdir -p out
set +e
.venv/bin/python -m pytest -q --junitxml=out/junit.xml "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "no tests collected" >&2; exit 1; fi
exit "$rc"
