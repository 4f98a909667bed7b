#!/usr/bin/env python3
"""How far a video codec moves the balls: the floor under any keypoint read from its frames.

A keypoint can be no nearer its ball than the decoded picture puts the ball. This script
measures where that is. For every ball that stands alone in a clean frame (a PNG of the
dataset), it finds the sub-pixel shift that best carries the clean ball's own pixels onto the
same place in the decoded frame (Lucas-Kanade on the exact appearance, cubic interpolation):
with the ball's true look known, no estimator reads a decoded frame better. The shifts'
spread is the codec's displacement of the balls; the script reports it per axis, by H.264
frame type (ffprobe), and how much consecutive frames share (what a fit in time can average).

    pip install numpy scipy pillow
    examples/compress_dataset.sh data/ball_test data/ball_test_mp4
    python3 examples/codec_displacement.py data/ball_test data/ball_test_mp4 --episodes 5

The clean frames are `N/fig_T.png`, the videos `N.mp4`, as `vcdn eval --data` reads them.
"""

import argparse
import os
import subprocess
import sys

import numpy as np
from PIL import Image
from scipy import ndimage


def decode(path, width, height):
    """Every frame of a video as RGB floats, through ffmpeg's default conversion (as vcdn)."""
    raw = subprocess.run(
        ["ffmpeg", "-v", "error", "-i", path, "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
        capture_output=True,
        check=True,
    ).stdout
    if not raw or len(raw) % (width * height * 3):
        raise ValueError(f"{path} has no frames of {width} x {height} pixels, as its clean frames")
    return np.frombuffer(raw, np.uint8).reshape(-1, height, width, 3).astype(np.float64)


def frame_types(path):
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v", "-show_entries", "frame=pict_type",
         "-of", "csv=p=0", path],
        capture_output=True, text=True, check=True,
    ).stdout
    return [t.strip(",") for t in out.split() if t.strip(",") in ("I", "P", "B")]


def lone_balls(clean, margin):
    """Centres (x, y) of the ink blobs of one ball each: a blob of two touching balls is larger
    than the median blob and is left out, as are blobs within `margin` of the edge."""
    ink = 765.0 - clean.sum(-1)
    labels, n = ndimage.label(ink > 60.0)
    if n == 0:
        return []
    index = np.arange(1, n + 1)
    areas = ndimage.sum(np.ones_like(ink), labels, index)
    centres = ndimage.center_of_mass(ink, labels, index)
    typical = np.median(areas)
    h, w = ink.shape
    keep = []
    for area, (cy, cx) in zip(areas, centres):
        if not 0.7 * typical <= area <= 1.3 * typical:
            continue
        if margin <= cx < w - margin and margin <= cy < h - margin:
            keep.append((cx, cy))
    # Two balls closer than a patch would share it.
    return [c for c in keep if all(c is d or np.hypot(c[0] - d[0], c[1] - d[1]) > 2 * margin
                                   for d in keep)]


def shift(clean, decoded, cx, cy, half):
    """The shift s (pixels) minimising |decoded(x) - clean(x - s)|^2 over a patch."""
    ys, xs = np.mgrid[int(cy) - half:int(cy) + half + 1, int(cx) - half:int(cx) + half + 1]
    target = decoded[ys, xs]
    s = np.zeros(2)
    for _ in range(6):
        warped = np.stack([ndimage.map_coordinates(clean[..., c], [ys - s[1], xs - s[0]],
                                                   order=3, mode="nearest") for c in range(3)], -1)
        gy, gx = np.gradient(warped, axis=(0, 1))
        jac = np.stack([-gx.ravel(), -gy.ravel()], 1)
        step = np.linalg.lstsq(jac, (target - warped).ravel(), rcond=None)[0]
        s += step
        if np.abs(step).max() < 1e-5:
            break
    return s


def main():
    try:
        run()
    except FileNotFoundError as e:
        sys.exit(f"error: {e.filename} not found (the script needs ffmpeg and ffprobe on PATH)")
    except subprocess.CalledProcessError as e:
        message = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else e.stderr
        last = (message or "").strip().splitlines()[-1:] or ["no message"]
        sys.exit(f"error: {e.cmd[0]} could not read a video: {last[0]}")
    except ValueError as e:
        sys.exit(f"error: {e}")


def run():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("clean", help="dataset folder with N/fig_T.png frames")
    parser.add_argument("video", help="its compressed copy with N.mp4 videos")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--half", type=int, default=10, help="patch half-width in pixels")
    args = parser.parse_args()

    for folder in (args.clean, args.video):
        if not os.path.isdir(folder):
            sys.exit(f"error: {folder} is not a folder")
    episodes = sorted(int(n) for n in os.listdir(args.clean)
                      if n.isdigit() and os.path.isfile(os.path.join(args.video, f"{n}.mp4")))
    if not episodes:
        sys.exit(f"error: no episode of {args.clean} has a video in {args.video}")
    shifts, types, follow = [], [], []
    for n in episodes[:args.episodes]:
        first = np.asarray(Image.open(os.path.join(args.clean, str(n), "fig_0.png")).convert("RGB"))
        h, w, _ = first.shape
        decoded = decode(os.path.join(args.video, f"{n}.mp4"), w, h)
        kinds = frame_types(os.path.join(args.video, f"{n}.mp4"))
        previous = {}
        for t in range(min(args.frames, len(decoded))):
            path = os.path.join(args.clean, str(n), f"fig_{t}.png")
            if not os.path.isfile(path):
                break
            clean = np.asarray(Image.open(path).convert("RGB"), np.float64)
            current = {}
            for cx, cy in lone_balls(clean, args.half + 2):
                s = shift(clean, decoded[t], cx, cy, args.half)
                shifts.append(s)
                types.append(kinds[t] if t < len(kinds) else "?")
                # The same ball a frame later is the lone blob nearest where it was.
                near = [p for p in previous if np.hypot(p[0] - cx, p[1] - cy) < 3.0]
                if near:
                    follow.append((previous[near[0]], s))
                current[(cx, cy)] = s
            previous = current
    if not shifts:
        sys.exit("error: no ball stands alone in the frames read")
    e = np.array(shifts)
    print(f"{len(e)} lone balls in {min(len(episodes), args.episodes)} episodes")
    print(f"displacement RMS per axis: {np.sqrt((e ** 2).mean()):.4f} px "
          f"(mean x {e[:, 0].mean():+.4f}, y {e[:, 1].mean():+.4f})")
    for kind in ("I", "P", "B"):
        m = np.array([k == kind for k in types])
        if m.any():
            print(f"  {kind} frames: {m.sum():5d} balls, RMS {np.sqrt((e[m] ** 2).mean()):.4f} px")
    if len(follow) > 2:
        a = np.array([p[0] for p in follow]).ravel()
        b = np.array([p[1] for p in follow]).ravel()
        print(f"correlation of a ball's displacement with the frame before: {np.corrcoef(a, b)[0, 1]:.2f}")


if __name__ == "__main__":
    main()
