#!/usr/bin/env bash
# Rebuilds the shipped campus models and their reports from scratch, exactly as committed.
# `--shards 1`: these models were trained before `train --shards` (default 2) existed;
# one shard is the computation they were trained with.
# About 2 h on a 2-core machine (the two 64 px team models train in parallel).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
B=${CARGO_TARGET_DIR:-target}/release/mapswarm
M=assets/models
R=docs/reports
# 64×64 views of 1024×768 clouded maps (0.52 %), seen at 16×16; range 480 px, speed 96 px.
# The first 12,000 of the 20,000 training maps: 11,000 to train on, 1,000 held out.
$B train --dataset campus --robots 5 --delta 4 --horizon 15 --fusion star --epochs 6 --phase1 2 --batch 64 \
   --lr 3e-3 --seed 0 --shards 1 --limit 12000 --validation 1000 --out $M/campus-star4 &
$B train --dataset campus --robots 5 --delta 4 --horizon 15 --fusion complete --epochs 6 --phase1 2 --batch 64 \
   --lr 3e-3 --seed 0 --shards 1 --limit 12000 --validation 1000 --out $M/campus-complete5 &
wait
# 128×128 views (2.08 %), also seen at 16×16: the 64 px model's recipe.
$B train --dataset campus --robots 5 --delta 4 --horizon 15 --obs 128 --fusion star --epochs 6 --phase1 2 --batch 64 \
   --lr 3e-3 --seed 0 --shards 1 --limit 12000 --validation 1000 --out $M/campus-star4-obs128
$B train --dataset campus --central --epochs 4 --batch 64 --lr 1e-3 --seed 0 --limit 5000 --validation 500 \
   --out $M/campus-central
# Table I on the test split (2,000 maps): clouded and clear maps.
$B eval --model $M/campus-star4 --dataset campus --split test --robots 1,5,10 --horizon 15 --seeds 3 \
   --central $M/campus-central --out $M/campus-star4/report.json
$B eval --model $M/campus-star4 --dataset campus-clear --split test --robots 1,5,10 --horizon 15 --seeds 3 \
   --central $M/campus-central --out $R/campus-clear-accuracy.json
for ds in campus campus-clear; do
  $B eval --model $M/campus-star4-obs128 --dataset $ds --split test --robots 1,5,10 --horizon 15 --seeds 3 \
     --out $R/$ds-obs128-accuracy.json
done
# Table II, the removal curve (first 1,000 test maps: session time) and the horizon needed for 97 %.
$B eval --model $M/campus-star4 --compare $M/campus-complete5 --experiment scale --dataset campus --split test \
   --robots 5,10,20,40,80 --horizon 15 --seeds 1 --samples 1000 --out $R/campus-scale.json
$B eval --model $M/campus-star4 --experiment removal --dataset campus --split test --robots 20 --horizon 10 \
   --removed 0,2,4,6,8,10,12,14,16,18 --seeds 1 --samples 1000 --out $R/campus-removal.json
$B eval --model $M/campus-star4 --experiment horizon --dataset campus --split test --robots 1,2,5,10,20 \
   --horizon 30 --target 97 --seeds 1 --samples 1000 --out $R/campus-horizon.json
