#!/bin/bash
# The GPU figures of issue 20 as one call of bench/gpu_call.sh: each step under its own limit, the whole
# under TOTAL_S (default 570 s), raw JSON under $OUT. Carry .whl, .gl and .gpu_shim (bash
# bench/make_gpu_carry.sh builds them).
#   bash bench/gpu_sheet.sh [STEP ...]       # on the GPU machine; default: every step in the order below
#   DRY=1 bash bench/gpu_sheet.sh            # on the CPU here, tiny sizes: checks that no step fails
# Steps: render render_fused train gen serve sweep_bf16 sweep_fp32 (the default order), and for a short
# call render_all (scan, fused and dense in one process) and train_short (50 steps a repetition)
# serve: bench_serve.py builds the random model with JAX in its own process before it starts the server,
# so neither preallocates 75% of the GPU (the server grows its pool as it warms up, before timing).
set -u
cd "$(dirname "$0")/.."
export TOTAL_S=${TOTAL_S:-570}
if [ "${DRY:-0}" = 1 ]; then
  export OUT=${OUT:-/tmp/gpu_sheet_dry}; mkdir -p "$OUT"
  R="--res 16 --repeats 1 --distinct 4 --chunk-pixels 1024 --batch-pixels 2048 --baseline-scenes 2"
  TR="--size tiny --steps 2 --reps 1 --samples 64"; TR_SHORT=$TR
  GEN="--num 40 --workers 2 --shard-size 16"
  SW="--size tiny --ks 1,4 --steps 2 --reps 1 --samples 64 --max-sequential 1"
  SV="--requests 4 --warmup-requests 1 --startup-timeout 300"
else
  R="--res 64 256 --repeats ${REPEATS:-5} --distinct 64 --baseline-scenes 16"
  TR="--size paper --steps 100 --reps 2"; TR_SHORT="--size paper --steps 50 --reps 2"
  GEN="--num 6000 --workers 15"
  SW="--size paper --ks 1,4,16,64 --steps 10 --reps 1 --max-sequential 1"
  SV="--requests 200 --warmup-requests 10 --startup-timeout 150"
fi
declare -A S
S[render]="render 100 rm -rf /tmp/gpu_sheet_render_ref; python3 bench/bench_render.py $R --impl scan dense --skip-gl --profile --ref-dir /tmp/gpu_sheet_render_ref --json $OUT/render.json"
S[render_fused]="render_fused 100 python3 bench/bench_render.py $R --impl fused --skip-baselines --profile --ref-dir /tmp/gpu_sheet_render_ref --json $OUT/render_fused.json"
S[render_all]="render_all 140 rm -rf /tmp/gpu_sheet_render_ref; python3 bench/bench_render.py $R --impl scan fused dense --skip-gl --profile --ref-dir /tmp/gpu_sheet_render_ref --json $OUT/render.json"
S[train_short]="train_short 125 python3 bench/bench_train.py $TR_SHORT --precision tf32 --frameworks jax,torch,torch_compile --json $OUT/train_tf32.json"
S[train]="train 150 python3 bench/bench_train.py $TR --precision tf32 --frameworks jax,torch,torch_compile --json $OUT/train_tf32.json"
S[gen]="gen 80 python3 bench/bench_generate.py $GEN --resolution 64 --json $OUT/gen.json"
S[serve]="serve 70 XLA_PYTHON_CLIENT_PREALLOCATE=false python3 bench/bench_serve.py --config bench/configs/paper_random_backbone.toml --clients 1 $SV --max-batch 4 --json $OUT/serve.json"
S[sweep_bf16]="sweep_bf16 150 python3 bench/bench_sweep.py $SW --precision bf16 --json $OUT/sweep_bf16.json"
S[sweep_fp32]="sweep_fp32 150 python3 bench/bench_sweep.py $SW --precision fp32 --json $OUT/sweep_fp32.json"
steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(render render_fused train gen serve sweep_bf16 sweep_fp32)
args=()
for s in "${steps[@]}"; do
  [ -n "${S[$s]+x}" ] || { echo "gpu_sheet.sh: unknown step '$s' (expected one of: ${!S[*]})" >&2; exit 2; }
  args+=("${S[$s]}")
done
bash bench/gpu_call.sh "${args[@]}"
