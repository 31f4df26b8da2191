#!/usr/bin/env bash
# The static checks CI runs before the tests (scripts/test.sh calls this):
# ruff's lint and format check, and mypy over every package (pyproject.toml).
# The layering rules are a test: tests/unit/test_layering.py.
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check --quiet .
.venv/bin/ruff format --check --quiet .
.venv/bin/mypy
