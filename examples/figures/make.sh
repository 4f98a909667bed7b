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
# Held-out episodes (seed 48, never used for training or for a choice), with 3- and 4-ball
# episodes for the accuracy per ball count.
[ -d data/ball_test48 ] || vcdn simulate --episodes 50 --frames 150 --seed 48 --out data/ball_test48
[ -d data/ball_b3_73 ] || vcdn simulate --episodes 50 --frames 150 --balls 3 --seed 73 --out data/ball_b3_73
[ -d data/ball_b4_74 ] || vcdn simulate --episodes 50 --frames 150 --balls 4 --seed 74 --out data/ball_b4_74
vcdn eval --checkpoint checkpoints/ball --data data/ball_test48 --extrapolate data/ball_b3_73 --extrapolate data/ball_b4_74 --json "$out/eval_ball_test48.json"
vcdn figure curves --from "$out/eval_ball_test48.json" --title "checkpoints/ball on 50 held-out episodes, from pixels" --scale 1 --out "$out/curves.png"
# The Fabric world: keypoints and predictions of checkpoints/cloth on a held-out episode.
if [ ! -d data/cloth_test ]; then
  vcdn simulate --env cloth --episodes 20 --frames 150 --seed 12 --out data/cloth_test
fi
vcdn figure keypoints --checkpoint checkpoints/cloth --video data/cloth_test/0 --scale 1 --out "$out/cloth_keypoints.png"
vcdn figure dynamics --checkpoint checkpoints/cloth --video data/cloth_test/0 --baseline --scale 1 --out "$out/cloth_dynamics.png"
