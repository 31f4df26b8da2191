#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the service: the API on 127.0.0.1:8000 and
# its workers, on SQLite in ./rolah-data. Extra arguments go to `rolah serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/rolah serve "$@"
