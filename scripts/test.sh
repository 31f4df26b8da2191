#!/usr/bin/env bash
# Set up (scripts/setup.sh), run the static checks (scripts/check.sh: ruff, mypy) and the
# test suite. Extra arguments go to pytest.
# The promise tests' outcomes land in runs/promise-report.json for scripts/promise_table.py.
# (`--promise-report=FILE`, one argument: pytest would otherwise take an existing FILE for a
# test path before it loads tests/conftest.py, which defines the option.)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/check.sh
exec .venv/bin/python -m pytest --promise-report=runs/promise-report.json "$@"
