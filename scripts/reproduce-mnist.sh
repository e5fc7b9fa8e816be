#!/usr/bin/env bash
# Rebuilds the shipped MNIST models and their reports from scratch, exactly as committed.
# `--shards 1`: the computation every shipped model was trained with (the default is 2).
# mnist-star4: the 40-epoch schedule stopped after epoch UNTIL (see docs/RESULTS.md); the
# star and central models train in parallel, one core each; about 3 h on 2 cores, and Table III 2 h more.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
B=${CARGO_TARGET_DIR:-target}/release/mapswarm
M=assets/models
UNTIL=${UNTIL:-32}
$B train --dataset mnist --robots 5 --delta 4 --horizon 12 --obs 4 --epochs 40 --phase1 12 --batch 64 --lr 3e-3 --lr-final 1e-4 \
   --team-sizes 1-10 --validation-robots 1,5,10 --shards 1 --seed 0 --until-epoch "$UNTIL" --out $M/mnist-star4 &
$B train --dataset mnist --central --epochs 30 --phase1 0 --batch 64 --lr 2e-3 --lr-final 5e-5 --augment-shift 2 --seed 0 --out $M/mnist-central &
$B train --dataset mnist --robots 5 --delta 4 --horizon 12 --obs 4 --fusion complete --epochs 5 --phase1 2 --batch 64 --lr 3e-3 --seed 0 --shards 1 --out $M/mnist-complete5 &
wait
# Goal policy choice, on the training split's held-out validation maps (never the test split):
for p in greedy sample; do
  $B eval --model $M/mnist-star4 --dataset mnist --split train --offset 55000 --samples 5000 \
     --robots 1,5,10 --horizon 12 --seeds 1 --policy $p --out docs/reports/validation-policy-$p.json
done
# Table III and Complete-⟨80⟩: Complete-⟨N⟩ from scratch with N robots until Star-⟨5⟩'s
# accuracy at N on the last 1,000 training maps (or the cap). Complete-⟨80⟩ is the N = 80
# run with a 75-minute cap; the others have 15 minutes. One core each, about 2 h.
$B eval --model $M/mnist-star4 --experiment scale --dataset mnist --split train --offset 59000 --samples 1000 \
   --robots 5,10,20,40,80 --horizon 12 --seeds 1 --out docs/reports/mnist-star4-validation-1000.json
T=docs/reports/table3
RAYON_NUM_THREADS=1 MAPSWARM=$B OUT=$T CAP_MIN=75 scripts/table3.sh 80 &
RAYON_NUM_THREADS=1 MAPSWARM=$B OUT=$T CAP_MIN=15 scripts/table3.sh 5 10 20 40 &
wait
rm -rf $M/mnist-complete80 && mkdir -p $M/mnist-complete80 && cp $T/complete80/{config.json,model.bpk,training.csv} $M/mnist-complete80/
rm -rf $T/*/checkpoint $T/*/model.bpk
$B training-time --star $M/mnist-star4 --targets docs/reports/mnist-star4-validation-1000.json \
   --out assets/reports/mnist-training-time.json $T/complete{5,10,20,40,80}
# The paper's experiments on the test split.
$B eval --model $M/mnist-star4 --dataset mnist --split test --robots 1,5,10 --horizon 12 --seeds 5 \
   --central $M/mnist-central --out $M/mnist-star4/report.json
$B eval --model $M/mnist-star4 --compare $M/mnist-complete5 --experiment scale --dataset mnist --split test \
   --robots 5,10,20,40,80 --horizon 12 --seeds 1 --out docs/reports/mnist-scale.json
# Table II with both readings of Complete-⟨N⟩ and Complete-⟨80⟩, on the first 1,000 maps
# (hearing all 79 others is 20× the work of hearing 4).
for c in complete5 complete80; do
  $B eval --model $M/mnist-star4 --compare $M/mnist-$c --experiment scale --dataset mnist \
     --split test --robots 5,10,20,40,80 --horizon 12 --seeds 1 --samples 1000 --out docs/reports/mnist-scale-$c.json
done
$B eval --model $M/mnist-star4 --experiment removal --dataset mnist --split test --robots 20 --horizon 10 \
   --removed 0,2,4,6,8,10,12,14,16,18 --seeds 1 --samples 2000 --out docs/reports/mnist-removal.json
$B eval --model $M/mnist-star4 --experiment horizon --dataset mnist --split test --robots 1,2,5,10,20 --horizon 200 \
   --target 97 --seeds 1 --samples 2000 --out docs/reports/mnist-horizon.json
