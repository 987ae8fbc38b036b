#!/bin/bash
# The results protocol (docs/results.md) on the GPU machine: data, labels, three seeds of both stages
# out of fold, the calibrated benchmark with intervals and the closed loop. Resumable: on a machine that
# is still warm, the same call continues where the last one stopped (everything lives in .exp/).
#   here, once:  python bench/make_results_carry.py /tmp/exp/data   (-> .minilm16/, the packed backbone)
#                mkdir -p .xwhl && cp .whl/{absl,etils,mujoco,tqdm,trimesh}* .xwhl/   (bash bench/make_gpu_carry.sh)
#   device run:  bash bench/results_gpu.sh 560      carry: [".xwhl", ".minilm16"]
# The seeds train and evaluate in parallel processes (one GPU; the scoring is CPU work on 16 cores).
# DRY=1 NUM=24 RES=64 CFG=smoke: a CPU rehearsal here (no wheels, the smoke configs, a tiny dataset).
TOTAL_S=${1:-560}
NUM=${NUM:-2400}; RES=${RES:-128}; CFG=${CFG:-crosstracer}; CL=${CL:-32}
# GEN_SEED: the generator seed of the dataset. Issue 27 asks for one that no development run has used:
# 27031 (the demo uses 0, the data-stats checks 31031, 31032, 31337, 4242, the generator's tuning 100).
# CFG=crosstracer_v2 runs issue 27's model options at the same scale (docs/model_options.md).
GEN_SEED=${GEN_SEED:-27031}
# SEEDS: the training seeds (space-separated), trained in parallel; PATCH=0 skips the patch-proposer comparison.
# CFG=paper_literal NUM=1600: the literal paper rows of issue 27 on the CPU run's dataset (the same samples:
# sample i is a function of (GEN_SEED, i)).
SEEDS=${SEEDS:-0 1 2}; SEEDS_CSV=$(echo $SEEDS | tr ' ' ',')
T0=$(date +%s)
W=$PWD/.exp
mkdir -p "$W" "$OUT"
LOG=$OUT/results_gpu.log
exec > >(tee -a "$LOG") 2>&1
left() { echo $(( TOTAL_S - ($(date +%s) - T0) )); }
[ "${DRY:-0}" = 1 ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .xwhl/*.whl
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=$W/jax_cache
unset MUJOCO_GL
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null; date -u; nproc
[ -f /tmp/minilm/model.safetensors ] || python3 bench/make_results_carry.py --unpack .minilm16 /tmp/minilm
ctjax() { python3 -c "import sys; from ctjax.cli import main; sys.exit(main())" "$@"; }
mkdir -p "$W/cfg"
for f in $CFG ${CFG}_goal_pose; do
  printf 'base = "%s"\n\n[tracer]\nbackbone = "/tmp/minilm"\n' "$PWD/experiments/results/$f.toml" > "$W/cfg/$f.toml"
done
# the proposer before issue 22 (4x4 linear patches, all draws with the goal pose before p_drop), for the
# validation comparison of the visual pathway (stage 1 only, one proposer)
printf 'base = "%s"\n\n[tracer]\nvisual = "patch"\npose_rate = 1.0\n\n[proposer]\noof = "none"\n' "$W/cfg/$CFG.toml" > "$W/cfg/patch.toml"
t=$(date +%s); timeout $(left) bash -c "$(declare -f ctjax); ctjax generate --num $NUM --out $W/data --resolution $RES --seed $GEN_SEED --workers ${GW:-15} --no-progress" || exit 1
echo "generate: $(( $(date +%s) - t )) s"
t=$(date +%s); timeout $(left) bash -c "$(declare -f ctjax); ctjax label --data $W/data --preset fast --workers ${LW:-16} --no-progress" || exit 1
echo "label: $(( $(date +%s) - t )) s"
python3 - "$W/data" <<'PY' || exit 1
import sys, numpy as np
from tokenizers import Tokenizer
from data_pipeline import dataset
ds = dataset.open(sys.argv[1])
tok = Tokenizer.from_file("/tmp/minilm/tokenizer.json")
ids = {i for e in tok.encode_batch([m["instruction"] for m in ds.meta(None)]) for i in e.ids}
miss = sorted(ids - set(np.load("/tmp/minilm/kept_ids.npy").tolist()))
print(f"instructions use {len(ids)} WordPiece ids; {len(miss)} outside the packed rows")
sys.exit(1 if miss else 0)
PY
t=$(date +%s)
for s in $SEEDS; do
  timeout $(( $(left) - 25 )) bash -c "$(declare -f ctjax); ctjax results --config $W/cfg/$CFG.toml \
    --goal-pose-config $W/cfg/${CFG}_goal_pose.toml --data $W/data --out $W/res --seeds $s --no-progress \
    --closed-loop-samples $CL" > "$W/seed$s.log" 2>&1 &
done
[ "${PATCH:-1}" = 0 ] || timeout $(( $(left) - 25 )) bash -c "$(declare -f ctjax); ctjax train $W/cfg/patch.toml --stage 1 --data $W/data \
  --out $W/patch_stage1 --no-progress" > "$W/patch.log" 2>&1 &
wait
echo "seeds $SEEDS: $(( $(date +%s) - t )) s"; tail -n 5 "$W"/seed*.log
ctjax results --config "$W/cfg/$CFG.toml" --goal-pose-config "$W/cfg/${CFG}_goal_pose.toml" \
  --data "$W/data" --out "$W/res" --seeds $SEEDS_CSV --eval-only --no-progress --closed-loop-samples $CL > "$W/aggregate.log" 2>&1
cp "$W/patch_stage1/final_metrics.json" "$OUT/patch_stage1_final.json" 2>/dev/null
tail -n 60 "$W/aggregate.log"
cp "$W"/res/results.md "$W"/res/results.json "$W"/res/validation.json "$OUT"/ 2>/dev/null
tar czf "$OUT/evals.tgz" -C "$W" $(cd "$W" && ls -d res/seed*/eval seed*.log patch.log 2>/dev/null) \
  $(cd "$W" && ls res/seed*/*/final_metrics.json res/seed*/stage1/fold_*/final_metrics.json res/seed*/*/metrics.jsonl res/seed*/stage1/fold_*/metrics.jsonl res/seed*/timings.json 2>/dev/null) 2>/dev/null
ls -la "$OUT"
