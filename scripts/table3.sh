#!/usr/bin/env bash
# Table III: the training time a Complete-⟨N⟩ model needs, trained with N robots from
# scratch, to reach Star-⟨5⟩'s accuracy at N robots on the same validation maps (the last
# 1,000 of the training split, which no shipped model trained on). Each run stops at the
# target or at the wall-time cap CAP_MIN, whichever comes first; the target is Star-⟨5⟩'s
# accuracy from `eval --split train --offset 59000 --samples 1000`, read from
# docs/reports/mnist-star4-validation-1000.json. Batches hold 25,600 robot pairs
# (64 maps at N ≤ 20, 16 at 40, 4 at 80), the same work per step at every N; every N sees
# the same 10,240 maps of phase 1 (10 epochs of 1,024) before communication is switched on.
# The cap is wall time, so where a run stops depends on the machine (and on what else runs).
# One core per run: RAYON_NUM_THREADS=1 taskset -c CORE scripts/table3.sh 5 10 20 40
# EPOCHS (default 1000) with LR_FINAL set takes the learning rate down a cosine over that
# many epochs; SHARDS (default 1) splits each batch's gradient over that many threads.
set -euo pipefail
cd "$(dirname "$0")/.."
B=${MAPSWARM:-${CARGO_TARGET_DIR:-target}/release/mapswarm}
OUT=${OUT:-runs/table3}
CAP_MIN=${CAP_MIN:-15}
EPOCHS=${EPOCHS:-1000}
SHARDS=${SHARDS:-1}
SCHEDULE=()
if [[ -n "${LR_FINAL:-}" ]]; then SCHEDULE=(--lr-final "$LR_FINAL"); fi
TARGETS=${TARGETS:-docs/reports/mnist-star4-validation-1000.json}
target() { python3 -c 'import json,sys; print(next(r["accuracy"] for r in json.load(open(sys.argv[1]))["rows"] if r["robots"] == int(sys.argv[2])))' "$TARGETS" "$1"; }
declare -A BATCH=([5]=64 [10]=64 [20]=64 [40]=16 [80]=4)
for n in "$@"; do
  $B train --dataset mnist --robots "$n" --delta 4 --horizon 12 --obs 4 --fusion complete \
    --epochs "$EPOCHS" --phase1 10 --epoch-maps 1024 --batch "${BATCH[$n]}" --lr 2e-3 "${SCHEDULE[@]}" \
    --validation 1000 --stop-at-validation "$(target "$n")" --time-limit-min "$CAP_MIN" --shards "$SHARDS" --seed 0 \
    --out "$OUT/complete$n"
done
