#!/bin/bash
# One GPU call = several benchmark steps, each under its own time limit, logs and JSON under $OUT.
#   bash bench/gpu_call.sh 'NAME SECONDS COMMAND...' ['NAME SECONDS COMMAND...' ...]
# A step that runs past its limit is killed and the next one starts; what it printed is kept.
source bench/gpu_env.sh 2>&1 | tee "$OUT/env.log"
source bench/gpu_env.sh >/dev/null 2>&1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
for step in "$@"; do
  name=${step%% *}; rest=${step#* }; secs=${rest%% *}; cmd=${rest#* }
  echo "=== $name (limit ${secs}s): $cmd  [$(date -u +%H:%M:%S)]"
  t0=$(date +%s)
  timeout "$secs" bash -c "$cmd" > "$OUT/$name.log" 2>&1; rc=$?
  echo "--- $name rc=$rc in $(( $(date +%s) - t0 ))s"; tail -n 25 "$OUT/$name.log"
done
