"""The end-to-end twin of `vcdn keypoints --video DIR --json OUT.json` in PyTorch: decode the
frame folder's PNGs (PIL), resize each to the 64-pixel model input (PIL's antialiased
bilinear, the filter vcdn's preprocess reproduces), normalise to (v / 255 - 0.5) / 0.5, detect
keypoints in batches of 64 (vcdn's DETECT_BATCH; evaluation mode, BatchNorm folded into the
convolutions as vcdn's loader does), and write per-frame keypoints in pixels and normalised
coordinates as JSON.

The clock starts after `import torch` and stops when the JSON is written, so it counts the
work of the command: building the model (random weights: the timing does not depend on their
values), decoding, resizing, detecting and writing. vcdn's figure is the wall time of its
whole process (checkpoint loading included), which is the harder side of the comparison.

Usage: keypoints.py FRAME_DIR OUT.json [REPEATS]. Prints one JSON line {"what", "batch", "ms"}
(median of REPEATS runs after one warm-up).
"""
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perception import K, NF, SIZE, KeypointDetector  # noqa: E402

BATCH = 64


def frame_paths(folder):
    """fig_0.png, fig_1.png, ... in frame order (the reference layout vcdn reads)."""
    paths = list(Path(folder).glob("fig_*.png"))
    return sorted(paths, key=lambda p: int(p.stem.split("_")[1]))


def fused_detector():
    detector = KeypointDetector(NF, K).eval()
    fused = []
    for m in detector.encoder:
        if isinstance(m, nn.BatchNorm2d):
            fused[-1] = fuse_conv_bn_eval(fused[-1], m)
        else:
            fused.append(m)
    detector.encoder = nn.Sequential(*fused)
    return detector


@torch.inference_mode()
def run(folder, out):
    torch.manual_seed(0)
    detector = fused_detector()
    paths = frame_paths(folder)
    width, height = Image.open(paths[0]).size
    inputs = np.stack([
        np.asarray(Image.open(p).convert("RGB").resize((SIZE, SIZE), Image.BILINEAR))
        for p in paths
    ])
    x = torch.from_numpy(inputs).permute(0, 3, 1, 2).float().div_(255).sub_(0.5).div_(0.5)
    kps = torch.cat([detector(x[i:i + BATCH]) for i in range(0, len(x), BATCH)]).tolist()
    frames = [{
        "frame": t,
        "normalised": kp,
        "pixels": [[(u + 1) / 2 * width, (v + 1) / 2 * height] for u, v in kp],
    } for t, kp in enumerate(kps)]
    Path(out).write_text(json.dumps({"size": [width, height], "frames": frames}))
    return len(paths)


def main():
    folder, out = sys.argv[1], sys.argv[2]
    repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    n = run(folder, out)
    times = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        run(folder, out)
        times.append((time.perf_counter() - t) * 1e3)
    print(json.dumps({"what": f"keypoints on {n} frames end to end", "batch": 1,
                      "ms": statistics.median(times)}), flush=True)


if __name__ == "__main__":
    main()
