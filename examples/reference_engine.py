#!/usr/bin/env python3
"""Multi-Body episodes from the reference's own engine (Pymunk) and drawing (matplotlib).

vcdn simulates its data with rapier2d and draws it itself. To measure it on the engine and
renderer the reference's data came from, this script writes episodes of Pymunk physics drawn
by matplotlib, in the layout of the reference demos (`N/fig_T.png` and `N.json`), which
`vcdn eval --data` reads (`examples/compress_dataset.sh` makes an H.264 MP4 copy).

    pip install pymunk matplotlib pillow numpy
    python3 examples/reference_engine.py check ../shared/reference/ball/demo
    python3 examples/reference_engine.py generate data/pm_test2027 --seed 2027
    vcdn eval --data data/pm_test2027 --counterfactuals 0

The world follows the reference's facts sheet where its released episodes agree with it, and
the episodes where they do not (as vcdn's own simulator does, see docs/training-notes.md,
"Simulator fidelity"): the soft boundary is 200 / clamp(p + 70, 2, 20) + 200 / clamp(p - 70,
-20, -2) per axis. Pymunk moves the bodies with their velocity before it applies forces, so
the force drawn at frame t moves the ball from frame t + 2 on, while an impulse applied before
a step acts in it. `check` replays one Pymunk step from every state of the released demos and
reports how far each ball's next velocity is from the recorded one.
"""

import argparse
import itertools
import json
import os
import sys

import numpy as np

DT = 0.02
RADIUS = 6.0
COLOURS = ["royalblue", "tomato", "limegreen", "orange", "violet", "chocolate", "black", "crimson"]


def boundary_impulse(x):
    """The soft boundary's impulse per axis at positions `x` (world units)."""
    return 200.0 / np.clip(x + 70.0, 2.0, 20.0) + 200.0 / np.clip(x - 70.0, -20.0, -2.0)


def render(positions, lim=80.0):
    """One 110x110 RGB frame: each ball a disc of radius 6 at alpha 0.5 on white, in ball
    order, as the reference draws it (a 1.5-inch figure at 100 dpi, cropped 21 px at the top
    and left and 19 at the bottom and right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(1)
    plt.xlim(-lim, lim)
    plt.ylim(-lim, lim)
    fig.set_size_inches(1.5, 1.5)
    discs = [Circle((p[0], p[1]), radius=RADIUS) for p in positions]
    colours = [COLOURS[j % len(COLOURS)] for j in range(len(positions))]
    ax.add_collection(PatchCollection(discs, facecolor=colours, linewidth=0, alpha=0.5))
    ax.set_xticklabels([])
    ax.set_yticklabels([])
    ax.set_aspect("equal")
    # Where the reference's layout put the axes (113 px for 160 units, pixel = 0.70625 x +
    # 53.5 after the crop): with these the released demo frames are reproduced exactly.
    ax.set_position([18.5 / 150, 18.5 / 150, 113 / 150, 113 / 150])
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame[21:-19, 21:-19]


def world(positions, relations, velocities=None):
    """A Pymunk space with one body per ball and the relations as the reference builds them:
    a spring is a DampedSpring (stiffness 20, no damping), a rod a SlideJoint within +-5 of
    its length."""
    import pymunk

    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    balls = []
    for k, p in enumerate(positions):
        body = pymunk.Body(1.0, pymunk.moment_for_circle(1.0, 0, RADIUS))
        body.position = (float(p[0]), float(p[1]))
        if velocities is not None:
            body.velocity = (float(velocities[k][0]), float(velocities[k][1]))
        space.add(body)
        balls.append(body)
    for r in relations:
        a, b = balls[r["i"]], balls[r["j"]]
        if r["type"] == 1:
            space.add(pymunk.DampedSpring(a, b, (0, 0), (0, 0), r["param"], 20.0, 0.0))
        elif r["type"] == 2:
            space.add(pymunk.SlideJoint(a, b, (0, 0), (0, 0), r["param"] - 5, r["param"] + 5))
    return space, balls


def step(space, balls, positions, force):
    """One frame: the random force on ball 0, the boundary impulse at `positions`, a step."""
    balls[0].apply_force_at_local_point((float(force[0]), float(force[1])), (0, 0))
    for body, impulse in zip(balls, boundary_impulse(positions)):
        body.apply_impulse_at_local_point((float(impulse[0]), float(impulse[1])), (0, 0))
    space.step(DT)


def episode(rng, n_ball, frames):
    """States (x, y, vx, vy; finite differences), actions and relations of one episode."""
    positions = []
    while len(positions) < n_ball:
        p = rng.uniform(-60, 60, 2)
        if all(np.linalg.norm(p - q) >= 30 for q in positions):
            positions.append(p)
    relations = []
    for i in range(n_ball):
        for j in range(i):
            kind, param = int(rng.integers(0, 3)), 0.0
            if kind == 1:
                param = float(rng.uniform(10, 120))
            elif kind == 2:
                param = float(np.linalg.norm(positions[i] - positions[j]))
            relations.append({"i": i, "j": j, "type": kind, "param": param})
    space, balls = world(positions, relations)
    for body in balls:
        impulse = rng.uniform(-200, 200, 2)
        body.apply_impulse_at_local_point((float(impulse[0]), float(impulse[1])), (0, 0))
    states, actions = [], []
    previous, force = None, np.zeros(2)
    for _ in range(frames):
        x = np.array([[b.position.x, b.position.y] for b in balls])
        v = np.zeros_like(x) if previous is None else (x - previous) / DT
        states.append(np.concatenate([x, v], 1))
        previous = x
        # The reference's random force on ball 0: a <- clip(a + U(-300, 300) - 0.1 a - 0.1 v).
        force = np.clip(force + rng.uniform(-300, 300, 2) - 0.1 * force - 0.1 * v[0], -1000, 1000)
        action = np.zeros((n_ball, 2))
        action[0] = force
        actions.append(action)
        step(space, balls, x, force)
    return np.array(states), np.array(actions), relations


def write_json(path, states, actions, relations):
    """The episode's ground truth, written to a temporary file and renamed: an interrupted run
    leaves no truncated file behind."""
    record = {
        "source": "Pymunk simulation, matplotlib rendering (examples/reference_engine.py)",
        "dt_secs": DT,
        "num_balls": states.shape[1],
        "radius": RADIUS,
        "frames": f"fig_{{t}}.png, t = 0..{len(states) - 1}",
        "states_doc": "per frame, per ball: x, y, vx, vy in world units (y up); vx, vy are finite differences",
        "states": np.round(states, 6).tolist(),
        "actions_doc": "per frame, per ball: random force fx, fy applied that step",
        "actions": np.round(actions, 6).tolist(),
        "relations_doc": "one entry per unordered pair (i, j), i > j: type 0 = none, 1 = spring (param = rest length), 2 = rod (param = length)",
        "relations": relations,
    }
    with open(path + ".tmp", "w") as f:
        json.dump(record, f)
    os.replace(path + ".tmp", path)


def generate(args):
    from PIL import Image

    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)
    for e in range(args.episodes):
        states, actions, relations = episode(rng, args.balls, args.frames)
        frames = os.path.join(args.out, str(e))
        os.makedirs(frames, exist_ok=True)
        for t, s in enumerate(states):
            Image.fromarray(render(s[:, :2])).save(os.path.join(frames, f"fig_{t}.png"))
        write_json(os.path.join(args.out, f"{e}.json"), states, actions, relations)
        print(f"episode {e + 1} of {args.episodes}", flush=True)


def check(args):
    """Draws frames of the released demos again from their states and compares them with the
    released frames, and replays one step from every state: the velocity after a step is the
    next finite difference less the next frame's boundary impulse."""
    from PIL import Image

    levels = []
    worst = {False: 0.0, True: 0.0}
    for n in itertools.count():
        path = os.path.join(args.demo, f"{n}.json")
        if not os.path.exists(path):
            break
        d = json.load(open(path))
        states, actions, relations = np.array(d["states"]), np.array(d["actions"]), d["relations"]
        on_rod = {r["i"] for r in relations if r["type"] == 2} | {r["j"] for r in relations if r["type"] == 2}
        for t in range(0, len(states), 50):
            released = np.asarray(Image.open(os.path.join(args.demo, str(n), f"fig_{t}.png")).convert("RGB"))
            levels.append(np.abs(render(states[t, :, :2]).astype(int) - released.astype(int)))
        for t in range(1, len(states) - 2):
            x = states[t, :, :2]
            # The velocity before the impulse of step t, which the finite difference includes.
            space, balls = world(x, relations, states[t + 1, :, 2:] - boundary_impulse(x))
            step(space, balls, x, actions[t, 0])
            after = np.array([[b.velocity.x, b.velocity.y] for b in balls])
            expected = states[t + 2, :, 2:] - boundary_impulse(states[t + 1, :, :2])
            for k in range(len(balls)):
                err = float(np.abs(after[k] - expected[k]).max() * DT)
                worst[k in on_rod] = max(worst[k in on_rod], err)
    if not levels:
        sys.exit(f"error: {args.demo} holds no demo episodes (0.json, 0/fig_0.png, ...)")
    levels = np.stack(levels)
    print(f"{len(levels)} frames drawn again: mean difference {levels.mean():.4f} levels, largest {levels.max()}")
    print(f"largest one-step error (world units): rod-free balls {worst[False]:.2e}, balls on rods {worst[True]:.2e}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="write episodes of Pymunk physics drawn by matplotlib")
    g.add_argument("out")
    g.add_argument("--seed", type=int, required=True)
    g.add_argument("--episodes", type=int, default=50)
    g.add_argument("--frames", type=int, default=150)
    g.add_argument("--balls", type=int, default=5)
    c = sub.add_parser("check", help="replay the released demos' steps in Pymunk")
    c.add_argument("demo", help="the reference demo folder (N.json)")
    args = parser.parse_args()
    if args.command == "generate":
        if not (2 <= args.balls <= 20 and args.episodes >= 1 and args.frames >= 2):
            sys.exit("error: 2 to 20 balls, at least one episode and two frames")
        generate(args)
    else:
        check(args)


if __name__ == "__main__":
    main()
