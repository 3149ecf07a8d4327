#!/usr/bin/env bash
# One accelerator run: train the `small` config on MJX demos (generated in host
# memory by the scripted experts), evaluate it on one full suite (10 tasks x
# 50 init states in one batch), and save the loss curve, metrics, results JSON
# and decoding-order figure under $OUT.
#
#   OUT=/tmp/out SUITE=spatial STEPS=3000 EPISODES=20 bash benchmarks/mjx_train_eval.sh
#   CONFIG=tiny STEPS=20 EPISODES=1 EVAL_ARGS="--tasks=0 --episodes_per_task=2" bash benchmarks/mjx_train_eval.sh  # CPU smoke
set -euo pipefail
OUT=${OUT:-/tmp/mjx_out}; SUITE=${SUITE:-spatial}; STEPS=${STEPS:-3000}; EPISODES=${EPISODES:-20}
CONFIG=${CONFIG:-small}
BATCH=${BATCH:-64}; WD=${WD:-/tmp/wd_${CONFIG}_$SUITE}
mkdir -p "$OUT"
t0=$(date +%s)
python3 -m ddvla_jax.train --config=configs/libero.py:$CONFIG --workdir="$WD" \
  --config.data.suite="$SUITE" --config.data.in_memory=True --config.data.episodes_per_task="$EPISODES" \
  --config.train.steps="$STEPS" --config.optim.total_steps="$STEPS" --config.optim.warmup_steps=200 \
  --config.optim.learning_rate=3e-4 --config.train.batch_size="$BATCH" --config.model.dtype=bfloat16 \
  --config.train.save_every="$STEPS" --config.train.log_every=50 --config.data.num_workers=8 ${TRAIN_ARGS:-}
t1=$(date +%s)
python3 -m ddvla_jax.eval --workdir="$WD" --suite="$SUITE" --out="$OUT/eval_$SUITE" ${EVAL_ARGS:-}
t2=$(date +%s)
cp "$WD/metrics.jsonl" "$OUT/train_metrics.jsonl"
python3 - "$OUT" "$WD" "$t0" "$t1" "$t2" <<'PY'
import json, sys
from ddvla_jax import figures
out, wd, t0, t1, t2 = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:])
rows = [json.loads(l) for l in open(f"{out}/train_metrics.jsonl")]
figures.loss_curve(rows, f"{out}/loss_curve.png")
json.dump({"train_wall_s": t1 - t0, "eval_wall_s": t2 - t1, "final": rows[-1]}, open(f"{out}/timing.json", "w"), indent=2)
print("train wall", t1 - t0, "s; eval wall", t2 - t1, "s; final", rows[-1])
PY
