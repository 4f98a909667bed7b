#!/usr/bin/env bash
# A compressed copy of a dataset folder: each episode's frames N/ become one video N.mp4
# (H.264 at ffmpeg's defaults, 4:2:0 chroma, unless other encoder options are given), beside a
# copy of its ground truth. `vcdn eval --data OUT` then measures the checkpoint on recorded,
# compressed video.
#
#   examples/compress_dataset.sh DATA OUT [FFMPEG OUTPUT OPTIONS...]
#   examples/compress_dataset.sh data/ball_test data/ball_test_mp4
#   examples/compress_dataset.sh data/ball_test data/ball_test_crf18 -c:v libx264 -crf 18 -pix_fmt yuv444p
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 DATA OUT [FFMPEG OUTPUT OPTIONS...]" >&2
  exit 2
fi
data=$1 out=$2
shift 2
options=("$@")
[ ${#options[@]} -gt 0 ] || options=(-c:v libx264 -pix_fmt yuv420p)
command -v ffmpeg >/dev/null || { echo "$0: needs ffmpeg" >&2; exit 1; }
[ -d "$data" ] || { echo "$0: $data is not a dataset folder" >&2; exit 1; }
mkdir -p "$out"
[ -f "$data/manifest.json" ] && cp "$data/manifest.json" "$out/"
count=0
for truth in "$data"/*.json "$data"/*.h5; do
  [ -f "$truth" ] || continue
  n=$(basename "${truth%.*}")
  [[ $n =~ ^[0-9]+$ ]] || continue
  cp "$truth" "$out/"
  [ -d "$data/$n" ] || continue
  [ -f "$out/$n.mp4" ] && continue
  # vcdn names frames fig_T.png from 0, as the reference does.
  ffmpeg -loglevel error -y -framerate 50 -start_number 0 -i "$data/$n/fig_%d.png" \
    "${options[@]}" "$out/$n.tmp.mp4"
  mv "$out/$n.tmp.mp4" "$out/$n.mp4"
  count=$((count + 1))
done
echo "wrote $count videos to $out"
