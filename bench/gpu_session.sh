#!/usr/bin/env bash
# The measurements of one GPU session (one H100 / H200), in calls that each end well inside
# 10 minutes; results go to $OUT (default bench/results/gpu) as they are made, so a run that
# is cut off keeps what it measured. jaxpose runs from source: PYTHONPATH holds the repo.
#
#   bash bench/gpu_session.sh fps     # renderer throughput, then bench/fps.py (+ stages)
#   bash bench/gpu_session.sh fps-short   # PPN and full T=2, D=1, B=1/16, fp32/bf16 only
#   bash bench/gpu_session.sh fps-min     # PPN, full T=2/4, D=1, B=1/16, fp32, + stages
#   bash bench/gpu_session.sh train   # a few minutes of configs/synthetic, eval, an overlay
#   bash bench/gpu_session.sh joint   # a longer run of configs/cpu (CONFIG), then evaluate.py
#   bash bench/gpu_session.sh torch   # the PyTorch baseline of the same nets, vs fps JSON
#   bash bench/gpu_session.sh learn   # bench/marn_learnability.py variants side by side
#   bash bench/gpu_session.sh ppn     # bench/ppn_learnability.py variants side by side
#   bash bench/gpu_session.sh regress # bench/update_regression.py variants side by side
#   bash bench/gpu_session.sh flow    # python -m jaxpose.pretrain_flow variants side by side
set -uo pipefail
OUT=${OUT:-bench/results/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export PYTHONPATH=${PYTHONPATH:-}:$PWD
py=${PYTHON:-python3}

generate() {  # config, overrides: its dataset, generated before the runs (outside their timeouts)
  $py -c "import sys; from jaxpose.config import load_config; \
from jaxpose.data.datasets import build_datasets; build_datasets(load_config(sys.argv[1], sys.argv[2:]))" \
    "$@" 2>&1 | tail -1
}
generate_tiny() { generate configs/tiny "$@"; }  # configs/tiny's, once before parallel runs

case "${1:?fps | fps-short | fps-min | train | torch}" in
fps)
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv \
    | tee "$OUT/gpu.txt"
  timeout 100 $py bench/render.py --batches 8 64 --out "$OUT/render_gpu.json" 2>&1 \
    | grep -v "^Module\|^   " | tee "$OUT/render_log.txt"
  # the matrix of the issue: PPN alone and the full model (T = 2, 4; D = 1, 4), B = 1, 16
  timeout 330 $py bench/fps.py --batches 1 16 --repeats 20 --warmup 3 --stages \
    --out "$OUT/fps_gpu.json" 2>&1 | grep -v "^Module\|^   " | tee "$OUT/fps_log.txt"
  # larger batches where throughput saturates
  timeout 120 $py bench/fps.py --batches 64 --iterations 0 2 --detections 1 --repeats 10 \
    --warmup 2 --out "$OUT/fps_gpu_b64.json" 2>&1 | grep -v "^Module\|^   " \
    | tee -a "$OUT/fps_log.txt"
  ;;
fps-short)
  # the smallest useful table, for a session with little device time left
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
  timeout 300 $py bench/fps.py --batches 1 16 --iterations 0 2 --detections 1 --repeats 10 \
    --warmup 2 --stages --out "$OUT/fps_gpu.json" 2>&1 | grep -v "^Module\|^   " \
    | tee "$OUT/fps_log.txt"
  ;;
fps-min)
  # for a session with a few minutes of device time: float32, D = 1, PPN and T = 2 / 4, stages
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
  timeout ${FPS_SECONDS:-240} $py bench/fps.py --batches 1 16 --dtypes float32 \
    --iterations 0 2 4 --detections 1 --repeats 10 --warmup 2 --stages \
    --out "$OUT/fps_gpu.json" 2>&1 | grep -v "^Module\|^   " | tee "$OUT/fps_log.txt"
  ;;
train)
  run=/tmp/jaxpose-run
  rm -rf "$run"
  # 8 x 25 training images (generated here, on the GPU), training stops after `time_limit_s`
  # (compile included), then the final checkpoint and the evaluation on the held-out scenes
  # (eval_every past the end: only that final one; eval_every=0 would skip it too)
  timeout 420 $py -m jaxpose.train --config configs/synthetic --workdir "$run" \
    data.synthetic_scenes=8 data.num_workers=6 data.max_eval_images=40 \
    train.time_limit_s=${TRAIN_SECONDS:-240} train.eval_every=100000 train.checkpoint_every=100000 \
    train.log_every=25 train.progress=false 2>&1 | grep -v "^Module\|^   " \
    | tee "$OUT/train_log.txt"
  cp "$run/metrics.jsonl" "$OUT/" 2>/dev/null
  timeout 90 $py -m jaxpose.predict --checkpoint "$run" --sample 0 --iterations 2 \
    --out "$OUT/overlay.png" --strip "$OUT/strip.png" --json "$OUT/pred.json" 2>&1 \
    | grep -v "^Module\|^   " | tail -5
  ;;
joint)
  # a longer joint run of a CPU config (default configs/cpu) on the GPU: train for
  # TRAIN_SECONDS (JOINT_OVERRIDES, e.g. train.steps=40000), then evaluate.py from PPN's poses
  # and from perturbed ground truth on the held-out images (2 iterations); JSON and logs in $OUT.
  # JOINT_RESUME=1 continues the run that an earlier call on the same warm machine left (same
  # JOINT_OVERRIDES), for a run longer than one call; JOINT_EVAL=0 skips the evaluation
  run=/tmp/jaxpose-joint
  resume=()
  if [ "${JOINT_RESUME:-0}" = 1 ]; then resume=(--resume); else rm -rf "$run"; fi
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  generate ${CONFIG:-configs/cpu} ${JOINT_OVERRIDES:-}
  timeout $((${TRAIN_SECONDS:-300} + 150)) $py -m jaxpose.train --config ${CONFIG:-configs/cpu} \
    --workdir "$run" ${resume[@]+"${resume[@]}"} train.time_limit_s=${TRAIN_SECONDS:-300} train.progress=false \
    data.num_workers=4 ${JOINT_OVERRIDES:-} 2>&1 | grep -v "^Module\|^   " > "$OUT/joint_log.txt"
  tail -25 "$OUT/joint_log.txt"
  cp "$run/metrics.jsonl" "$OUT/joint_metrics.jsonl" 2>/dev/null
  [ "${JOINT_EVAL:-1}" = 0 ] && exit 0
  for init in ppn perturbed-gt; do
    timeout 120 $py -m jaxpose.evaluate --checkpoint "$run" --iterations 2 --init $init \
      --max-images 48 --out "$OUT/joint_eval_$init" --no-progress 2>&1 | grep -v "^Module\|^   " \
      | tail -12
  done
  tar czf "$OUT/joint_eval.tgz" -C "$OUT" joint_eval_ppn joint_eval_perturbed-gt 2>/dev/null \
    && rm -r "$OUT"/joint_eval_ppn "$OUT"/joint_eval_perturbed-gt
  ;;
learn|ppn)
  # MARN (learn) or PPN (ppn) learnability (tiny config, validation scenes) under the settings
  # that issue 13 asks to decide; small nets leave the GPU idle, so the variants share it
  # (LEARN_PARALLEL at a time); logs and JSON end in one learn.tgz / ppn.tgz ($OUT brings back
  # at most 8 files)
  mode=$1
  bench=bench/marn_learnability.py
  [ "$mode" = ppn ] && bench=bench/ppn_learnability.py
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  # LEARN_DATA: overrides that every variant shares (e.g. the dataset), LEARN_ARGS: bench options
  # (LEARN_ARGS=--anneal-by-time runs each variant's cosine over LEARN_MINUTES, so that the cap
  # ends every schedule; without it a variant stopped by the cap is cut in the middle of its cosine)
  data=${LEARN_DATA:-}
  generate_tiny $data
  common="--config configs/tiny --steps ${LEARN_STEPS:-2000} --minutes ${LEARN_MINUTES:-4} \
    --score-every ${LEARN_SCORE_EVERY:-500} --score-images 48 ${LEARN_ARGS:-}"
  run() {  # name, overrides...
    local name=$1; shift
    timeout $((${LEARN_MINUTES:-4} * 60 + 150)) $py $bench $common \
      --out "$OUT/$mode/$name.json" train.steps=${LEARN_STEPS:-2000} $data "$@" \
      > "$OUT/$mode/$name.log" 2>&1
    grep -A2 "score @" "$OUT/$mode/$name.log" | grep -v "^--" | sed "s/^/$name /"
  }
  mkdir -p "$OUT/$mode"
  IFS=';' read -ra variants <<< "${LEARN_VARIANTS:?name overrides;name overrides;...}"
  par=${LEARN_PARALLEL:-6}
  for ((k = 0; k < ${#variants[@]}; k += par)); do
    for v in "${variants[@]:k:par}"; do run $v & done
    wait
  done
  tar czf "$OUT/$mode.tgz" -C "$OUT" $mode && rm -r "$OUT/$mode"
  ;;
flow)
  # FlowNetS pre-training variants side by side (FLOW_VARIANTS="name args...;..." with
  # pretrain_flow options and config overrides; FLOW_ARGS shared options, FLOW_DATA shared
  # dataset overrides, generated first); each
  # writes runs/flow_<name> (kept on the machine for a following `learn` call's
  # train.init_from=runs/flow_<name>) and its log and JSON go to flow.tgz
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  mkdir -p "$OUT/flow" runs
  generate_tiny ${FLOW_DATA:-}
  IFS=';' read -ra variants <<< "${FLOW_VARIANTS:?name args;name args;...}"
  for v in "${variants[@]}"; do
    name=${v%% *}; args=${v#* }
    rm -rf "runs/flow_$name"
    ( timeout $((${FLOW_MINUTES:-5} * 60 + 150)) $py -m jaxpose.pretrain_flow --config configs/tiny \
        --out "runs/flow_$name" --minutes ${FLOW_MINUTES:-5} ${FLOW_ARGS:-} $args ${FLOW_DATA:-} \
        > "$OUT/flow/$name.log" 2>&1
      cp "runs/flow_$name/pretrain_flow.json" "$OUT/flow/$name.json" 2>/dev/null
      grep "val @" "$OUT/flow/$name.log" | sed "s/^/$name /" ) &
  done
  wait
  tar czf "$OUT/flow.tgz" -C "$OUT" flow && rm -r "$OUT/flow"
  ;;
regress)
  # bench/update_regression.py variants side by side on one set of cut tuples (cut once, here),
  # or, with REGRESS_OWN=1, each variant on tuples it cuts itself (--epochs REGRESS_EPOCHS, its
  # own perturbations and overrides; the dataset of REGRESS_DATA's overrides generated first);
  # REGRESS_VARIANTS="name args...;name args..." (update_regression options and overrides)
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  mkdir -p "$OUT/regress"
  tuples=/tmp/jaxpose-tuples.npz
  if [ "${REGRESS_OWN:-0}" = 1 ]; then
    [ -n "${REGRESS_DATA:-}" ] && generate_tiny $REGRESS_DATA
    cut=(--epochs ${REGRESS_EPOCHS:-6})
  else
    timeout 200 $py bench/update_regression.py --seconds 0 --epochs ${REGRESS_EPOCHS:-6} \
      --tuples $tuples --out "$OUT/regress/cut.json" 2>&1 | grep "tuples in"
    cut=(--tuples $tuples)
  fi
  IFS=';' read -ra variants <<< "${REGRESS_VARIANTS:?name args;name args;...}"
  for v in "${variants[@]}"; do
    set -- $v; name=$1; shift
    timeout $((${REGRESS_SECONDS:-300} + ${REGRESS_CUT_SECONDS:-120})) $py \
      bench/update_regression.py "${cut[@]}" --seconds ${REGRESS_SECONDS:-300} \
      --out "$OUT/regress/$name.json" "$@" > "$OUT/regress/$name.log" 2>&1 &
  done
  wait
  for v in "${variants[@]}"; do set -- $v; echo "$1: $(tail -2 "$OUT/regress/$1.log" | head -1)"; done
  tar czf "$OUT/regress.tgz" -C "$OUT" regress && rm -r "$OUT/regress"
  ;;
torch)
  # eager and torch.compile back to back, fp32 and bf16 autocast; fixed rendered crops
  timeout 500 $py bench/torch_reference.py --batches 1 16 --iterations 0 2 4 --detections 1 4 \
    --out "$OUT/torch_gpu.json" --compare bench/results/fps_gpu.json 2>&1 | tee "$OUT/torch_log.txt"
  ;;
esac
