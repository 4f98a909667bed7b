#!/usr/bin/env bash
# Regenerates the figures the README shows, with the shipped checkpoints, from the commands the
# README documents. Run from the repository root: bash examples/figures/make.sh
# (The curves need the 50 held-out evaluation episodes: simulated here when absent.)
set -euo pipefail
vcdn() { cargo run --release --quiet -- "$@"; }
out=examples/figures
vcdn figure keypoints --simulate --seed 3 --scale 1 --out "$out/keypoints.png"
vcdn figure keypoints --simulate --seed 3 --scale 1 --cell 96 --animate 0..48 --out "$out/keypoints.gif"
vcdn figure dynamics --simulate --seed 3 --baseline --scale 1 --out "$out/dynamics.png"
vcdn figure counterfactual --simulate --seed 3 --edit 1-0=none --edit 3-2=rod --at 10,20,40 --scale 1 --out "$out/counterfactual.png"
if [ ! -d data/ball_test150 ]; then
  vcdn simulate --episodes 50 --frames 150 --seed 2 --out data/ball_test150
fi
vcdn eval --checkpoint checkpoints/ball --data data/ball_test150 --json "$out/eval_ball_test150.json"
vcdn figure curves --from "$out/eval_ball_test150.json" --title "checkpoints/ball on 50 held-out episodes, from pixels" --scale 1 --out "$out/curves.png"
# The Fabric world: keypoints and predictions of checkpoints/cloth on a held-out episode.
if [ ! -d data/cloth_test ]; then
  vcdn simulate --env cloth --episodes 20 --frames 150 --seed 12 --out data/cloth_test
fi
vcdn figure keypoints --checkpoint checkpoints/cloth --video data/cloth_test/0 --scale 1 --out "$out/cloth_keypoints.png"
vcdn figure dynamics --checkpoint checkpoints/cloth --video data/cloth_test/0 --baseline --scale 1 --out "$out/cloth_dynamics.png"
