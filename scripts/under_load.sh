#!/usr/bin/env bash
# Run a command while CPU burners keep every core busy (one busy loop per core, at the same
# priority as the command), then stop the burners whatever the command does. The suite must
# pass like this (docs/promises.md, "The suite under load"):
#   bash scripts/under_load.sh --record docs/promises/suite-under-load.json bash .ci/run
# --record FILE appends the run (command, burners, start, seconds, exit status) to FILE, a
# JSON list that scripts/promise_table.py prints. ROLAH_BURNERS=N sets the number of
# burners (default: the cores this process may use).
set -euo pipefail
record=""
if [ "${1:-}" = "--record" ]; then record=$2; shift 2; fi
[ $# -gt 0 ] || { echo "usage: under_load.sh [--record FILE] COMMAND..." >&2; exit 2; }
n=${ROLAH_BURNERS:-$(python3 -c 'import os; print(len(os.sched_getaffinity(0)))')}
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
for _ in $(seq "$n"); do
  python3 -c 'while True: pass' &
  pids+=($!)
done
echo "under_load.sh: $n burners (pids ${pids[*]}) while: $*" >&2
start=$(date +%s)
status=0
"$@" || status=$?
if [ -n "$record" ]; then
  python3 - "$record" "$n" "$start" "$status" "$*" <<'PY'
import json, os, sys, time
path, burners, start, status, command = sys.argv[1:]
runs = json.load(open(path)) if os.path.exists(path) else []
runs.append({
    "command": command, "burners": int(burners), "cores": len(os.sched_getaffinity(0)),
    "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(int(start))),
    "seconds": int(time.time()) - int(start), "exit_status": int(status),
})
open(path, "w").write(json.dumps(runs, indent=1) + "\n")
PY
fi
exit $status
