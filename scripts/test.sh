#!/usr/bin/env bash
# Set up (scripts/setup.sh), run the static checks (scripts/check.sh: ruff, mypy) and the
# test suite on SQLite; then the integration and acceptance tests that touch a database
# (every promise test that does; a test marked no_database is left out) again on
# PostgreSQL: a temp server on a free 127.0.0.1 port (tests/helpers/postgres.py: initdb,
# pg_ctl), stopped by the trap below whatever the tests do.
# Extra arguments go to pytest, in both passes; test paths given as arguments limit the
# PostgreSQL pass to those under tests/integration or tests/acceptance (none: no second pass).
# ROLAH_TEST_BACKENDS=sqlite skips the PostgreSQL pass.
# The promise tests' outcomes land in runs/promise-report.json (SQLite) and
# runs/promise-report-postgresql.json for scripts/promise_table.py.
# (`--promise-report=FILE`, one argument: pytest would otherwise take an existing FILE for a
# test path before it loads tests/conftest.py, which defines the option.)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/check.sh

paths=() pg_paths=() args=()  # test paths given; those the PostgreSQL pass takes; options
for arg in "$@"; do
  if [ -e "${arg%%::*}" ]; then
    paths+=("$arg")
    case "$arg" in tests/integration* | tests/acceptance*) pg_paths+=("$arg") ;; esac
  else
    args+=("$arg")
  fi
done
[ ${#paths[@]} -eq 0 ] && pg_paths=(tests/integration tests/acceptance)

status=0
.venv/bin/python -m pytest --promise-report=runs/promise-report.json "$@" || status=$?

if [[ " ${ROLAH_TEST_BACKENDS:-sqlite postgresql} " == *" postgresql "* ]] \
  && [ ${#pg_paths[@]} -gt 0 ]; then
  pgdir=$(mktemp -d /tmp/rolah-pg-XXXXXX)
  trap '.venv/bin/python -m tests.helpers.postgres stop "$pgdir"; rm -rf "$pgdir"' EXIT
  admin=$(.venv/bin/python -m tests.helpers.postgres start "$pgdir")
  echo "test.sh: PostgreSQL pass on $admin: ${pg_paths[*]}"
  ROLAH_TEST_PG_URL=$admin .venv/bin/python -m pytest --backend=postgresql \
    --promise-report=runs/promise-report-postgresql.json "${args[@]}" "${pg_paths[@]}" \
    || status=$?
fi
exit $status
