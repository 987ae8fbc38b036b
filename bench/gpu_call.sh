#!/bin/bash
# One GPU call = several benchmark steps, each under its own time limit; one log ($OUT/all.log, at most
# 8 files come back from a call, so the steps share it) and whatever JSON the steps write under $OUT.
#   bash bench/gpu_call.sh 'NAME SECONDS COMMAND...' ['NAME SECONDS COMMAND...' ...]
# A step that runs past its limit is killed and the next one starts; what it printed is kept.
# TOTAL_S (optional): the whole call's budget in seconds from the start of this script; each step's limit
# is cut to what is left of it, and a step with under 15 s left is skipped (said in the log).
# LIMIT_SCALE (optional, integer, default 1; 4 under DRY=1): every step's own limit is multiplied by it.
LOG="$OUT/all.log"
T_START=$(date +%s)
L=$(mktemp -d /tmp/gpu_call.XXXXXX)  # per-step logs, private to this call
if [ "${DRY:-0}" = 1 ]; then  # a CPU rehearsal here: this machine's own packages, nothing unpacked into /
  export PYTHONPATH=$PWD PYTHONUNBUFFERED=1; echo "DRY run on $(hostname), $(nproc) cores" > $L/env.log
else
  source bench/gpu_env.sh > $L/env.log 2>&1
fi
tee -a "$LOG" < $L/env.log
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
for step in "$@"; do
  name=${step%% *}; rest=${step#* }; secs=${rest%% *}; cmd=${rest#* }
  secs=$(( secs * ${LIMIT_SCALE:-$([ "${DRY:-0}" = 1 ] && echo 4 || echo 1)} ))
  if [ -n "$TOTAL_S" ]; then
    left=$(( TOTAL_S - ($(date +%s) - T_START) ))
    if [ "$left" -lt 15 ]; then
      echo "=== $name skipped: ${left}s left of TOTAL_S=${TOTAL_S}" | tee -a "$LOG"; continue
    fi
    [ "$left" -lt "$secs" ] && secs=$left
  fi
  echo "=== $name (limit ${secs}s): $cmd  [$(date -u +%H:%M:%S)]" | tee -a "$LOG"
  t0=$(date +%s)
  timeout -k 5 "$secs" bash -c "$cmd" > "$L/$name.log" 2>&1; rc=$?
  cat "$L/$name.log" >> "$LOG"
  echo "--- $name rc=$rc in $(( $(date +%s) - t0 ))s" | tee -a "$LOG"
  grep -v -E "^\s*$|it/s\]|s/it\]|import (warp|mujoco_warp)" "$L/$name.log" | tail -n 30
done
