#!/usr/bin/env bash
# The accelerator measurements, one part per device call (each but `latency` fits
# a 10-minute command limit), results under $OUT (default /tmp/gpu_out):
#
#   bash benchmarks/gpu_suite.sh env         # env_throughput: rendered + physics-only, B in {64,512,1024,4096}
#   bash benchmarks/gpu_suite.sh train_eval  # small trained on MJX spatial demos + full-suite eval (mjx_train_eval.sh)
#        (SEEDS="1 2": one run per training seed, back to back, each in its own workdir and $OUT/seedN/;
#         PARALLEL=1: side by side on the one GPU, the demos made once; measured 2026-12-23 on an
#         H100: no more samples/s in all than one run alone, so back to back is the default)
#        (EVAL=0 / TRAIN=0: train only / evaluate only, two calls on one held machine: docs/gpu_recipe.md)
#   bash benchmarks/gpu_suite.sh latency     # decode, decode_batch, decode_extra and policy in one go (~16 min: over one call's limit)
#   bash benchmarks/gpu_suite.sh decode      # 7B decode-only latency per chunk (Policy._infer, no towers), B=1 (<4 min)
#   bash benchmarks/gpu_suite.sh decode_batch  # the same at B=8 and B=32 (<4 min)
#   bash benchmarks/gpu_suite.sh decode_extra  # full recompute B=1, fused-projection layout B=1 (<4 min)
#   bash benchmarks/gpu_suite.sh quant       # int8 / fp8 weight-only serving vs native at B=1: diffusion + AR (<4 min)
#   bash benchmarks/gpu_suite.sh quant_operand # int8 / fp8 with the scale on the matmul operand (DDVLA_DEQUANT=operand) (<4 min)
#   bash benchmarks/gpu_suite.sh quant_logits  # the action-logit error of int8 / fp8 at 7B shape (<4 min)
#   bash benchmarks/gpu_suite.sh policy      # Policy.infer end to end at openvla_7b shapes, 2 views, B=1 (<4 min)
#   bash benchmarks/gpu_suite.sh train       # train throughput + MFU (small) (<3 min)
#   bash benchmarks/gpu_suite.sh expert      # expert table, all 50 inits of all 40 tasks
#   bash benchmarks/gpu_suite.sh probe       # object binding probe, small at 128 px, 2000 steps (PROBE_STEPS, PROBE_LR, PROBE_ARGS; ~3-5 min)
#   bash benchmarks/gpu_suite.sh profile     # traced: 7B decode B=1 (diffusion, AR), small's train step, 7B decode B=8 (<9 min)
#
# The decode parts append to one $OUT/decode_latency.json (+ .md); every row there carries its
# floors and ratios (ddvla_jax/perf.py).
# On the GPU image MuJoCo/MJX/ml-collections come from wheels carried in .whl/
# (`bash ../shared/device/wheels.sh`); they are installed to /tmp/site if present.
# Every step has its own timeout and every benchmark writes its rows as it
# goes, so a part cut short keeps what it measured.
set -u
PART=${1:?usage: gpu_suite.sh env|train_eval|latency|decode|decode_batch|decode_extra|quant|quant_operand|quant_logits|policy|train|expert|profile|probe}
case "$PART" in env|train_eval|latency|decode|decode_batch|decode_extra|quant|quant_operand|quant_logits|policy|train|expert|profile|probe) ;; *) echo "unknown part $PART (env|train_eval|latency|decode|decode_batch|decode_extra|quant|quant_operand|quant_logits|policy|train|expert|profile|probe)"; exit 2 ;; esac
OUT=${OUT:-/tmp/gpu_out}; mkdir -p "$OUT"
# The device returns at most 8 files of $OUT (16 MiB each): with BUNDLE=1 (default) the parts
# write to a /tmp/gpu_raw.* dir and, after every step, everything is packed into $OUT/results.tgz
# (but the videos, into $OUT/videos.tgz, in 15 MiB pieces .part00, ... when bigger)
# (so a command cut at its limit still returns what its finished steps wrote), and the JAX
# compilation cache into $OUT/jaxcache-<card>.tgz (<card>: the GPU's name, e.g. nvidia_h200),
# cut into 15 MiB pieces .part00, .part01, ... when it is bigger. Compiled programs only load
# on the card that compiled them, so a job seeds its cache from the carried
# jaxcache_carry/jaxcache-<its card>.tgz* only (copy a job's files there as they came back).
# WHEELS (default .whl) names the wheel folder to install: the MJX jobs need only part of
# the default set (docs/gpu_recipe.md), which leaves room under the 64 MiB carry for a cache.
FINAL_OUT=$OUT
if [ "${BUNDLE:-1}" = 1 ]; then OUT=$(mktemp -d /tmp/gpu_raw.XXXXXX); fi
WHEELS=${WHEELS:-.whl}
if ls "$WHEELS"/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
mkdir -p "$JAX_COMPILATION_CACHE_DIR"
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1 | tr 'A-Z' 'a-z' | tr -cs 'a-z0-9' '_' | sed 's/_*$//')
CARD=${CARD:-nogpu}
# One whole file, else its pieces in order (never both: pieces of another job would corrupt it).
seed=$(ls jaxcache_carry/jaxcache-"$CARD".tgz 2>/dev/null || ls jaxcache_carry/jaxcache-"$CARD".tgz.part* 2>/dev/null)
if [ -n "$seed" ]; then
  # shellcheck disable=SC2086
  cat $seed | tar xz -C "$JAX_COMPILATION_CACHE_DIR" && \
    echo "compile cache seeded for $CARD: $(ls "$JAX_COMPILATION_CACHE_DIR" | wc -l) entries"
elif ls jaxcache_carry/jaxcache-* >/dev/null 2>&1; then
  echo "compile cache not seeded: jaxcache_carry/ holds $(ls jaxcache_carry | tr '\n' ' ')but this card is $CARD"
fi
CACHE_SIG=""
VIDEO_SIG=""
ship() {  # ship TGZ NAME: move TGZ to $FINAL_OUT/NAME, or in 15 MiB pieces NAME.part00, ... when bigger
  local mb=$(( $(stat -c %s "$1" 2>/dev/null || echo 0) / 1048576 ))
  rm -f "$FINAL_OUT/$2" "$FINAL_OUT/$2".part*
  if [ "$mb" -lt 15 ]; then mv "$1" "$FINAL_OUT/$2"
  else split -b 15M -d "$1" "$FINAL_OUT/$2.part" && rm -f "$1"; fi
  echo "$mb"
}
pack() {  # results, videos and the compile cache into $FINAL_OUT; a no-op without BUNDLE
  [ "$OUT" = "$FINAL_OUT" ] && return 0
  # The videos travel apart: an eval's GIFs (no ffmpeg on the GPU image) reach ~24 MB, and one
  # results.tgz over the 16 MiB a returned file may be would lose every result with them.
  tar czf "$FINAL_OUT/results.tgz.tmp" --exclude='*.gif' --exclude='*.mp4' -C "$OUT" . && \
    mv "$FINAL_OUT/results.tgz.tmp" "$FINAL_OUT/results.tgz"
  local vids; vids=$(cd "$OUT" && find . \( -name '*.gif' -o -name '*.mp4' \) | sort)
  if [ -n "$vids" ]; then
    local vsig; vsig=$(cd "$OUT" && ls -l --time-style=+%s $vids | md5sum)
    if [ "$vsig" != "$VIDEO_SIG" ]; then
      VIDEO_SIG=$vsig
      (cd "$OUT" && tar czf "$OUT.videos.tgz" $vids) && ship "$OUT.videos.tgz" videos.tgz > /dev/null
    fi
  fi
  # The cache is packed again only when its listing changed: it can be far bigger than the results.
  local sig; sig=$(ls -l --time-style=+%s "$JAX_COMPILATION_CACHE_DIR" | md5sum)
  [ "$sig" = "$CACHE_SIG" ] && return 0
  CACHE_SIG=$sig
  tar czf "$OUT.cache.tgz" -C "$JAX_COMPILATION_CACHE_DIR" . 2>/dev/null
  local mb; mb=$(ship "$OUT.cache.tgz" "jaxcache-$CARD.tgz")
  echo "compile cache ($CARD): $(ls "$JAX_COMPILATION_CACHE_DIR" | wc -l) entries, ${mb} MiB packed" | tee "$FINAL_OUT/cache_size.txt"
}
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/nvidia_smi.txt" 2>/dev/null && cat "$OUT/nvidia_smi.txt"
step() {  # step SECONDS NAME CMD...: run with a timeout, log to $OUT/NAME.log, print the JSON rows
  local t=$1 name=$2; shift 2
  echo "=== $name $(date +%T)"
  timeout "$t" "$@" > "$OUT/$name.log" 2>&1; echo "rc=$?"
  grep '^{' "$OUT/$name.log" | tail -20
  pack
}
case "$PART" in
  env)
    E="python3 benchmarks/env_throughput.py --mode env --steps 50 --repeats 3"
    step 280 env_render $E --env-render on --batch 64 4096 1024 512 --out "$OUT/env_render.json"
    step 170 env_physics $E --env-render off --batch 64 4096 1024 512 --out "$OUT/env_physics.json"
    step 80 render_micro python3 benchmarks/env_throughput.py --mode render --batch 512 4096 \
      --renderers unrolled major --out "$OUT/render.json" ;;
  train_eval)
    # SEEDS="1 2": one run per training seed, each in its own workdir $WD_seedN and $OUT/seedN/, each
    # with TRAIN_TIMEOUT / EVAL_TIMEOUT; back to back in this call, or with PARALLEL=1 side by side on
    # the one GPU: the call then pays its fixed costs once (the demos, made by the first run while the
    # others wait on the cache's lock; the start-ups and compiles, at the same time; the eval compiled
    # ahead once). Two `small` runs side by side trained at 546 samples/s each on an H100, against
    # 1109-1242 for one alone (docs/gpu_recipe.md): the card time-slices them. Each run gets
    # 0.9 / n of the GPU memory (XLA_PYTHON_CLIENT_MEM_FRACTION) instead of XLA's 75%.
    # (mjx_train_eval.sh's SEED sets config.seed and the workdir suffix.)
    seeds=(${SEEDS:-default}); n=${#seeds[@]}
    parallel=0; [ "${PARALLEL:-0}" = 1 ] && [ "$n" -gt 1 ] && parallel=1
    # The runs that share the GPU and the host at once (1 back to back): their memory and worker shares.
    at_once=1; [ $parallel = 1 ] && at_once=$n
    workers=$(( 8 / at_once > 1 ? 8 / at_once : 2 ))
    mem=(); [ $parallel = 1 ] && mem=(XLA_PYTHON_CLIENT_MEM_FRACTION=$(awk -v n="$n" 'BEGIN { printf "%.2f", 0.9 / n }'))
    pids=(); first=1
    for s in "${seeds[@]}"; do
      sub=$OUT; name=mjx_train_eval; seed=""
      if [ "$s" != default ]; then sub=$OUT/seed$s; name=mjx_train_eval_seed$s; seed=$s; mkdir -p "$sub"; fi
      # PREWARM_EVAL=1 (default here): the eval's rollout compiles in a second process while the model
      # trains; side by side, only the first run's (the seeds' evals are one program, in the compile cache).
      prewarm=${PREWARM_EVAL:-1}; [ $parallel = 1 ] && [ $first = 0 ] && prewarm=0; first=0
      # (env, not a prefix on `step`: a prefix would also change $OUT inside step and pack)
      # EMA 0.999 (EMA=0: none), and both the EMA and the trained params evaluated (WEIGHTS): the EMA
      # never changes the training, so each run is a paired comparison (mini, two seeds: +11.8 and -6.8 points, a tie).
      # EVAL_STEPS="1000 2000 3000" KEEP=6: evaluate several checkpoints of the schedule (`small` overfits
      # 500 demos: 64.0% at step 2000, 50.6% at step 6000 of a longer schedule).
      cmd=(env "${mem[@]}" OUT="$sub" SEED="$seed" SUITE="${SUITE:-spatial}" STEPS="${STEPS:-2000}" EPISODES="${EPISODES:-50}" \
        WEIGHTS="${WEIGHTS-ema params}" PREWARM_EVAL="$prewarm" PREWARM_TIMEOUT="${PREWARM_TIMEOUT:-300}" \
        TRAIN_ARGS="--config.model.dtype=bfloat16 --config.data.in_memory=True --config.data.num_workers=$workers --config.optim.warmup_steps=200 --config.train.save_every=500 --config.train.keep=${KEEP:-3} --config.optim.ema_decay=${EMA:-0.999} ${TRAIN_ARGS:-}" \
        bash benchmarks/mjx_train_eval.sh)
      if [ $parallel = 1 ]; then
        echo "=== $name $(date +%T) (side by side)"
        ( timeout 570 "${cmd[@]}" > "$OUT/$name.log" 2>&1; echo "rc=$?" >> "$OUT/$name.log" ) &
        pids+=($!)
      else
        step 570 "$name" "${cmd[@]}"
        tail -5 "$OUT/$name.log"
      fi
    done
    if [ $parallel = 1 ]; then
      # Pack every 30 s while they run (a call cut at its limit still returns what they wrote).
      while kill -0 "${pids[@]}" 2>/dev/null; do sleep "${PACK_EVERY:-30}"; pack; done
      wait
      for s in "${seeds[@]}"; do echo "--- seed $s"; tail -5 "$OUT/mjx_train_eval_seed$s.log"; done
    fi ;;
  latency|decode|decode_batch|decode_extra|quant|quant_operand|quant_logits|policy|train|profile)
    C="--compile-cache $JAX_COMPILATION_CACHE_DIR"
    D="python3 benchmarks/decode_latency.py --append $C --out $OUT/decode_latency.json --md $OUT/decode_latency.md"
  ;;&
  latency|decode)
    step 230 decode $D --variants dd_cache,parallel,ar --batch-sizes 1 ;;&
  latency|decode_batch)
    step 140 decode_b8 $D --variants dd_cache,parallel --batch-sizes 8
    step 100 decode_b32 $D --variants dd_cache --batch-sizes 32 ;;&
  latency|decode_extra)
    step 110 decode_full $D --variants dd_full --batch-sizes 1
    step 120 decode_fused $D --variants dd_cache --batch-sizes 1 --layouts fused ;;&
  profile)  # where the 7B decode's device time goes (ddvla_jax.profiling): its own file, not decode_latency.json
    P="python3 benchmarks/decode_latency.py $C --append --profile-calls 5 --out $OUT/decode_profile.json --md $OUT/decode_profile.md"
    step 230 decode_profile $P --variants dd_cache,ar --batch-sizes 1
    step 150 train_profile python3 benchmarks/train_throughput.py --configs small --profile-calls 3 \
      --out "$OUT/train_profile.json" --md "$OUT/train_profile.md"
    step 120 decode_profile_b8 $P --variants dd_cache --batch-sizes 8 ;;
  quant)
    step 230 decode_quant $D --variants dd_cache,ar --batch-sizes 1 --weights native,int8,fp8 ;;
  quant_operand)
    step 200 decode_quant_operand env DDVLA_DEQUANT=operand $D --variants dd_cache --batch-sizes 1 --weights int8,fp8 ;;
  quant_logits)
    step 230 quant_logits $D --variants "" --weights int8,fp8 --logits-error ;;
  latency|policy)
    step 230 policy python3 benchmarks/policy_latency.py --variants dd_cache,parallel,ar --views 2 --batches 1 $C \
      --out "$OUT/policy_latency.json" --md "$OUT/policy_latency.md" ;;&
  train)
    step 150 train python3 benchmarks/train_throughput.py --configs small \
      --out "$OUT/train_throughput.json" --md "$OUT/train_throughput.md" ;;
  probe)  # the object binding probe (ddvla_jax/evaluation/binding_probe.py) at CONFIG's size, default small / 128 px
    step 450 binding_probe python3 -m ddvla_jax.evaluation.binding_probe --config=configs/mjx.py:"${CONFIG:-small}" \
      --out="$OUT/probe" --steps="${PROBE_STEPS:-2000}" --lr="${PROBE_LR:-1e-3}" --eval_every=100 ${PROBE_ARGS:-} ;;
  expert)
    for s in long goal spatial object; do
      step 140 "expert_$s" python3 -m ddvla_jax.envs.expert_eval --suites=$s --inits=50 --out="$OUT/expert_success.json"
    done ;;
esac
pack
echo "=== done $(date +%T)"
