#!/usr/bin/env bash
# Before the machine goes (the end of a working session, a job's wall-clock limit): stop the
# paper campaign cleanly and pack each unfinished run so that another machine goes on with it.
#
#   RUNS=/path/outside/the/work/tree bash scripts/carry_runs.sh
#
# 1. touch $RUNS/STOP and SIGINT every running learner (its pid from status.json): each writes
#    a final checkpoint and marks its run interrupted, and scripts/paper_finray.sh stops;
# 2. `aptrl pack` each p13 run that has not finished into carry/p13-NAME.tar.xz: its logs,
#    episodes, newest good checkpoint state, the states kept for forks and their buffer
#    segments, checked against their checksums (a fin-ray run at 25,000 interactions: about
#    25 MB).
# Commit carry/. On the next machine `RUNS=... bash scripts/paper_finray.sh NAME` unpacks the
# archive and resumes the run; scripts/publish_run.sh removes the archive once it has finished.
set -uo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
RUNS=${RUNS:-$here/runs/paper}
mkdir -p "$here/carry"
touch "$RUNS/STOP"
for dir in "$RUNS"/p13-*/; do
  dir=${dir%/}
  pid=$(python3 - "$dir/status.json" <<'PY'
import json, sys
try:
    s = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    s = {}
print(s.get("pid", "") if s.get("state") == "running" else "")
PY
)
  if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
    echo "$(date -u +%T) stop $(basename "$dir") (learner pid $pid)"
    kill -INT "$pid"
    for _ in $(seq 600); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
    if kill -0 "$pid" 2>/dev/null; then
      echo "carry_runs.sh: $(basename "$dir"): pid $pid still alive after 10 min; not packed" >&2
      continue
    fi
  fi
done
rc=0
for dir in "$RUNS"/p13-*/; do
  dir=${dir%/}
  grep -q '"finished"' "$dir/status.json" 2>/dev/null && continue
  echo "$(date -u +%T) pack $(basename "$dir")"
  aptrl pack "$dir" --out "$here/carry/$(basename "$dir").tar.xz" || rc=1
done
exit $rc
