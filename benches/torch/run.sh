#!/usr/bin/env bash
# vcdn against PyTorch 2.15 on this CPU, side by side in one run: `vcdn bench perception`
# against the reference Transporter (perception.py), `vcdn bench discovery` against a twin of
# vcdn's inference + dynamics modules (discovery.py), `vcdn keypoints` on a 500-frame video
# end to end against keypoints.py, and the machine's single-precision GEMM peak; compare.py
# prints the tables.
#
# Usage: benches/torch/run.sh [--avx2] [--repeats N] [--rounds R] [--frames T]
#   --avx2     cap both at AVX2 (VCDN_SIMD=avx2; ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2)
#   --repeats  timed repetitions of each measurement, median reported (default 7)
#   --rounds   alternating rounds (vcdn, PyTorch, vcdn, PyTorch, ...); each figure is the
#              median of its rounds, so a burst of load on a shared machine hits both sides
#              alike instead of one (default 3)
#   --frames   frames of the end-to-end video (default 500)
# PyTorch goes into a virtual environment, $VCDN_TORCH_VENV or benches/torch/.venv (created
# on the first run; CI never installs it). Both sides run with the same glibc malloc settings
# (vcdn sets them itself at start; PyTorch gets them through GLIBC_TUNABLES).
set -euo pipefail
cd "$(dirname "$0")/../.."
avx2=0 repeats=7 rounds=3 frames=500
while [ $# -gt 0 ]; do
  case "$1" in
    --avx2) avx2=1 ;;
    --repeats) repeats=$2; shift ;;
    --rounds) rounds=$2; shift ;;
    --frames) frames=$2; shift ;;
    -h | --help) sed -n '2,18p' "$0"; exit 0 ;;
    *) echo "run.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done

venv=${VCDN_TORCH_VENV:-benches/torch/.venv}
if ! "$venv/bin/python" -c "import torch, PIL, numpy" 2>/dev/null; then
  echo "installing PyTorch 2.15 into $venv" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.15.0 --index-url https://download.pytorch.org/whl/cpu \
    || "$venv/bin/pip" install -q torch==2.15.0
  "$venv/bin/pip" install -q pillow numpy
fi
py="$venv/bin/python"

cargo build --release --locked --bin vcdn >&2
vcdn="${CARGO_TARGET_DIR:-target}/release/vcdn"

if [ "$avx2" = 1 ]; then
  export VCDN_SIMD=avx2 ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2
fi
tunables=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
here=benches/torch

"$py" - >"$out/torch_env.json" <<'PY'
import json, time, torch
n = 2048
a, b = torch.randn(n, n), torch.randn(n, n)
for _ in range(3):
    a @ b
best = float("inf")
for _ in range(10):
    t = time.perf_counter(); a @ b; best = min(best, time.perf_counter() - t)
print(json.dumps({"torch": torch.__version__, "capability": torch.backends.cpu.get_cpu_capability(),
                  "threads": torch.get_num_threads(), "gemm_n": n, "gemm_gflops": 2 * n**3 / best / 1e9}))
PY

"$vcdn" simulate --episodes 1 --frames "$frames" --seed 0 --out "$out/data" >/dev/null 2>&1

# One round into the folder $1: each vcdn figure, then the same figure in PyTorch. (The
# embedded Python stays at column 0 for its heredoc.)
round() {
  local dir=$1
  mkdir -p "$dir"
  echo "perception: vcdn, then PyTorch" >&2
  "$vcdn" bench perception --repeats "$repeats" --json >"$dir/vcdn_perception.json"
  GLIBC_TUNABLES=$tunables "$py" "$here/perception.py" "$repeats" >"$dir/torch_perception.jsonl"

  echo "discovery: vcdn, then PyTorch" >&2
  "$vcdn" bench discovery --repeats "$repeats" --json >"$dir/vcdn_discovery.json"
  local passes
  passes=$(python3 -c 'import json,re,sys
r=json.load(open(sys.argv[1]))["results"]
print(next(re.search(r"(\d+) passes", x["what"]).group(1) for x in r if "passes" in x["what"]))' \
    "$dir/vcdn_discovery.json")
  GLIBC_TUNABLES=$tunables "$py" "$here/discovery.py" "$repeats" "$passes" \
    >"$dir/torch_discovery.jsonl"

  echo "keypoints on $frames frames end to end: vcdn, then PyTorch" >&2
  python3 - "$vcdn" "$out" "$repeats" "$frames" >"$dir/vcdn_keypoints.jsonl" <<'PY'
import json, statistics, subprocess, sys, time
vcdn, out, repeats, frames = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
cmd = [vcdn, "keypoints", "--video", f"{out}/data/0", "--json", f"{out}/vcdn_kp.json"]
subprocess.run(cmd, check=True, capture_output=True)
times = []
for _ in range(repeats):
    t = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    times.append((time.perf_counter() - t) * 1e3)
print(json.dumps({"what": f"keypoints on {frames} frames end to end", "batch": 1,
                  "ms": statistics.median(times), "frames": frames}))
PY
  GLIBC_TUNABLES=$tunables "$py" "$here/keypoints.py" "$out/data/0" "$out/torch_kp.json" \
    "$repeats" >"$dir/torch_keypoints.jsonl"
}

for r in $(seq 1 "$rounds"); do
  echo "round $r of $rounds" >&2
  round "$out/round$r"
done

python3 "$here/compare.py" "$out"
