#!/usr/bin/env bash
# Screening runs for the efficiency claim: short fin-ray runs of the options that address why
# the paper's observation and rewards fall short of the best sinusoid (docs/results/efficiency.md).
# Each run is the paper's setup (APT-2, SAC 2 x 512, batch 256, UTD <= 2, the calibrated r_GS
# constants) with reward `dinkelbach` from the start (r_GS whose efficiency target follows the
# last test efficiency) and one variant's options, for BUDGET interactions (default 12,000),
# evaluated every 3,000 on the three fixed test starts. Runs one after another; run it again to
# go on: a finished run is skipped, an interrupted one resumed from its checkpoint.
#
#   RUNS=/path/outside/the/work/tree bash experiments/paper/screen_finray.sh [VARIANT ...]
#
# VARIANT (seed 0 unless it ends in -sSEED):
#   paper     the paper's observation (the control)
#   ext       the extended observation: phase (sin, cos), offset, previous action
#   extlow    ext, with SAC's target entropy -3 per dimension instead of -1
#   extfilt   ext, with the first-order low-pass action filter (beta 0.1, every numerical step)
#   clone     ext, with target entropy -3, the actor started at the behaviour clone of the best
#             sinusoid and held for the critics' first 2,000 updates (not the paper's protocol:
#             reported apart)
# Watch it with `aptrl status "$RUNS"/scr-*`. To stop cleanly: touch "$RUNS/STOP", then kill -INT
# the running `aptrl train`/`aptrl resume`; the script stops after its checkpoint.
set -uo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)  # the repository root
RUNS=${RUNS:-$here/runs/screen}
BUDGET=${BUDGET:-12000}
mkdir -p "$RUNS"
rm -f "$RUNS/STOP"
START='[{}, {"start": "periodic", "periodic_cycles": 1}, {"start": "periodic", "periodic_cycles": 2}]'
CAL=$here/docs/results/baseline-finray/calibration.json
CLONE=$here/benchmarks/results/finray_clone_actor_extended.pt
common=(finray --strategy apt --workers 2 --interactions "$BUDGET" --progress false
        --agent.hidden 512,512 --agent.batch-size 256
        --schedule.learning-starts 800 --schedule.random-steps 800 --schedule.max-utd 2
        --eval.every 3000 --eval.episodes 3 --eval.reset-options "$START" --checkpoint-interval 120
        --reward dinkelbach --reward-constants "$CAL")
EXT='"observation": "extended"'
runs=("$@")
[ ${#runs[@]} -eq 0 ] && runs=(ext extlow clone paper extfilt)
for name in "${runs[@]}"; do
  variant=${name%-s*}; seed=0
  [ "$variant" != "$name" ] && seed=${name##*-s}
  case $variant in
    paper) extra=() ;;
    ext) extra=(--env-kwargs "{$EXT}") ;;
    extlow) extra=(--env-kwargs "{$EXT}" --agent.target-entropy-per-dim -3) ;;
    extfilt) extra=(--env-kwargs "{$EXT, \"action_filter\": {\"kind\": \"lowpass\", \"beta\": 0.1}}") ;;
    clone) extra=(--env-kwargs "{$EXT}" --agent.target-entropy-per-dim -3 --agent.init-actor "$CLONE"
                  --agent.actor-warmup-updates 2000) ;;
    *) echo "unknown variant in $name (paper, ext, extlow, extfilt, clone)"; exit 2 ;;
  esac
  dir=$RUNS/scr-$variant-s$seed
  if [ -d "$here/docs/results/scr-$variant-s$seed" ]; then
    echo "$(date -u +%T) $name published already"; continue
  fi
  if [ -f "$dir/status.json" ] && grep -q '"finished"' "$dir/status.json"; then
    echo "$(date -u +%T) $name finished already"; continue
  fi
  if [ -f "$dir/config.json" ]; then
    echo "$(date -u +%T) resume $name"
    aptrl resume "$dir"
  else
    echo "$(date -u +%T) train $name"
    aptrl train "${common[@]}" --seed "$seed" --out "$dir" "${extra[@]}"
  fi
  rc=$?
  echo "$(date -u +%T) $name exit $rc"
  [ -f "$RUNS/STOP" ] && { echo "STOP file: stopping"; break; }
  [ $rc -eq 0 ] || break
done
