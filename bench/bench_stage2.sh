#!/bin/bash
# The paper-scale stage-2 run, timed phase by phase (issue #6): generate -> label -> train to convergence.
#   bash bench/bench_stage2.sh DIR [NUM=62000] [RESOLUTION=64] [CONFIG=bench/configs/stage2_scale.toml] [EXTRA...]
# Every phase resumes: rerun the same command after an interruption. Prints one "phase seconds" line each
# and the run's last validation record, then scores the test split (NaviTrace-style, 1024 px, at most
# $EVAL_SAMPLES=2000 samples: straight line vs refined traces, and how far traces differ between
# embodiments). EXTRA arguments go to `ctjax train` (e.g. --steps 20 for a smoke run).
set -euo pipefail
dir=${1:?dataset/run directory}; num=${2:-62000}; res=${3:-64}; cfg=${4:-bench/configs/stage2_scale.toml}
shift $(( $# < 4 ? $# : 4 ))
py=${PYTHON:-python3}
t() { local name=$1; shift; local t0; t0=$(date +%s%N); "$@"; echo "PHASE $name $(( ($(date +%s%N) - t0) / 1000000 )) ms"; }
t generate $py -m ctjax.cli generate --num "$num" --out "$dir/data" --resolution "$res" --workers "$(( $(nproc) > 1 ? $(nproc) - 1 : 0 ))" --no-progress
t label $py -m ctjax.cli label --data "$dir/data" --preset fast --workers "$(nproc)" --no-progress
t train $py -m ctjax.cli train "$cfg" --stage 2 --data "$dir/data" --out "$dir/run" --no-progress "$@"
grep val_ "$dir/run/metrics.jsonl" | tail -n 1
grep early_stop "$dir/run/metrics.jsonl" || echo "no early stop (ran to train.steps)"
t eval $py -m ctjax.cli eval "$dir/run" --data "$dir/data" --max-samples "${EVAL_SAMPLES:-2000}" --score-resolution 1024 --no-progress
