#!/usr/bin/env bash
# The README's screenshots, made the way a person sees the recordings: vcdn writes them, the
# real Rerun viewer opens them (../shared/tools/viewer-shot.sh: Xvfb, software Vulkan, 1600x1000)
# and ImageMagick keeps each PNG under 300 KB.
#
#   examples/screenshots.sh [OUT_DIR]        demo and a two-branch session (default docs/images)
#   examples/screenshots.sh --all OUT_DIR    also a session after three re-rolls, a keypoints
#                                            recording of a reference video, a cloth rollout
#
# Set-up once: ../shared/tools/viewer-shot.sh --setup (or VIEWER_SHOT=path/to/viewer-shot.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
all=0
if [ "${1:-}" = --all ]; then all=1; shift; fi
out=$(mkdir -p "${1:-docs/images}" && cd "${1:-docs/images}" && pwd)
shot=${VIEWER_SHOT:-../shared/tools/viewer-shot.sh}
# The viewer plays from the first frame and loops over the prediction: after this long it is
# in the prediction on these machines.
wait_s=${SHOT_SECONDS:-32}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

cargo build --release --locked --bin vcdn
vcdn=${CARGO_TARGET_DIR:-target}/release/vcdn

# Screenshot RECORDING into OUT/NAME.png, with as many colours (at most 255: a UI shot loses
# nothing) as keep it within 300 KB.
take() {
  bash "$shot" "$1" "$work/$2.png" "$wait_s" >/dev/null
  for colours in 255 160 96 64; do
    convert "$work/$2.png" -colors "$colours" "PNG8:$out/$2.png"
    [ "$(stat -c %s "$out/$2.png")" -le 300000 ] && break
  done
  echo "$out/$2.png: $(stat -c %s "$out/$2.png") bytes ($colours colours), from $(stat -c %s "$1") bytes of recording"
}

"$vcdn" demo --seed 1 --out "$work/demo.rrd" >/dev/null
take "$work/demo.rrd" demo

# Two counterfactual branches beside the factual one.
printf 'remove 4-3\nreroll\nset 1-0 rod length=40\nreroll\nbranches\n' >"$work/two.txt"
"$vcdn" session --simulate --seed 1 --script "$work/two.txt" --save "$work/session.rrd" >/dev/null
take "$work/session.rrd" session

if [ "$all" = 1 ]; then
  printf 'remove 4-3\nreroll\nset 1-0 rod length=40\nreroll\nreset\nset 2-0 spring rest=30\nreroll\nbranches\n' >"$work/three.txt"
  "$vcdn" session --simulate --seed 1 --script "$work/three.txt" --save "$work/session3.rrd" >/dev/null
  take "$work/session3.rrd" session-three-rerolls
  if [ -d ../shared/reference/ball/demo/0 ]; then
    "$vcdn" keypoints --video ../shared/reference/ball/demo/0 --save "$work/keypoints.rrd" 2>/dev/null
    take "$work/keypoints.rrd" keypoints-reference-demo
  fi
  "$vcdn" rollout --checkpoint checkpoints/cloth --simulate --env cloth --save "$work/cloth.rrd" >/dev/null 2>&1
  take "$work/cloth.rrd" cloth-rollout
fi
