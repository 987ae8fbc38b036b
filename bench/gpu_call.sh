#!/bin/bash
# One GPU call = several benchmark steps, each under its own time limit; one log ($OUT/all.log, at most
# 8 files come back from a call, so the steps share it) and whatever JSON the steps write under $OUT.
#   bash bench/gpu_call.sh 'NAME SECONDS COMMAND...' ['NAME SECONDS COMMAND...' ...]
# A step that runs past its limit is killed and the next one starts; what it printed is kept.
LOG="$OUT/all.log"
source bench/gpu_env.sh > /tmp/env.log 2>&1
tee -a "$LOG" < /tmp/env.log
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
for step in "$@"; do
  name=${step%% *}; rest=${step#* }; secs=${rest%% *}; cmd=${rest#* }
  echo "=== $name (limit ${secs}s): $cmd  [$(date -u +%H:%M:%S)]" | tee -a "$LOG"
  t0=$(date +%s)
  timeout "$secs" bash -c "$cmd" > "/tmp/$name.log" 2>&1; rc=$?
  cat "/tmp/$name.log" >> "$LOG"
  echo "--- $name rc=$rc in $(( $(date +%s) - t0 ))s" | tee -a "$LOG"
  grep -v -E "^\s*$|it/s\]|s/it\]" "/tmp/$name.log" | tail -n 30
done
