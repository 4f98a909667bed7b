"""vcdn's causal-discovery model (inference + dynamics modules at the `CausalConfig::ball()`
sizes, 5 keypoints) in PyTorch, timed like `vcdn bench discovery`: each measurement is the
median of REPEATS timings after one warm-up, with random weights (PyTorch's default Linear
init, the same U(+-1/sqrt(fan_in)) vcdn's `seeded_linear_init` draws) and random inputs.

Twinned from src/model/{graph,features,inference,dynamics,refine}.rs, op for op (H = 64):
- graph block (interaction network, 2 steps, shared weights): object encoder node_in->64->64;
  relation encoder (edge_in + 2*64)->64->64 over all 20 ordered pairs; summed at receivers;
  residual node update 128->64->64.
- inference module, keypoints [B, 100, 5, 2]: per frame (98 after differencing) nodes of
  8 (position, velocity, acceleration, action) and edges of 8 (relative position, distance,
  relative velocity, relative and radial acceleration) through a frame graph block; per edge
  two temporal layers (5-frame windows, 320->64, ReLU: 98 -> 94 -> 90 frames), max over time;
  node embeddings averaged over time; a type graph block (64, 64) and head 64->64->3, a
  parameter graph block (64, 64) and head 64->64->1, both symmetrised and read at the 10
  unordered pairs; the parameter is the pair's mean distance + 0.3 tanh(.).
- dynamics module, central form with sided laws, history 2: node decoder 8->64->64->5;
  two force encoders (edge types 1, 2; type 0 is silent) 5->64->64->1 whose softplus
  stiffness times the stretch, weighted by the one-hot type, pushes along each pair.
- refinement (refine.rs): 47 windows (stride 2) of 2 history + 5 rollout frames of the
  keypoints smoothed over 5 frames; per pair, the 3 candidate types scored at once by a
  5-step rollout at batch 3 x 47 = 141 and the Gaussian NLL, plus -ln prior.

Refinement passes: vcdn's refinement sweeps over the 10 pairs until a sweep changes no pair
(at most `sweeps` + 1 = 4), so its work depends on the keypoints; `vcdn bench discovery` draws
them from a seeded generator and names the passes it made in its measurement ("... N passes
over the pairs"). This twin makes a fixed number of passes, PASSES = 2 unless the second
argument says otherwise; benches/torch/run.sh passes vcdn's count, so both do the same work.
Also: detection is perception.py's KeypointDetector with BatchNorm folded into the
convolutions, as vcdn's `Transporter::freeze` does before the benchmark.

Usage: discovery.py [REPEATS [PASSES]]. Prints one JSON line per measurement: {"what", "batch",
"ms"}, with vcdn's `what` strings and batches (rollout: ms per step), to join on both.
"""
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perception import K, NF, SIZE, KeypointDetector  # noqa: E402

N, H, TYPES, KERNEL, TEMPORAL, STEPS, HISTORY, OFFSET = K, 64, 3, 5, 2, 2, 2, 0.3
PRIOR = (0.4, 0.3, 0.3)
ROLLOUT, SWEEPS, STRIDE, SMOOTHING = 5, 3, 2, 2  # RefineConfig::default()
PASSES = 2  # unless the second argument says otherwise (see the docstring); at most SWEEPS + 1
FRAMES, ROLLOUT_STEPS = 100, 40
VEL, ACT, ACC, STRETCH = 20.0, 1000.0, 200.0, 10.0  # features.rs, dynamics.rs scales
LOG_STD = (-4.0, 3.0)


def mlp(*dims):
    layers = []
    for i in range(len(dims) - 1):
        layers += [nn.Linear(dims[i], dims[i + 1])] + ([nn.ReLU()] if i + 2 < len(dims) else [])
    return nn.Sequential(*layers)


class Topology:
    """Fully connected directed graph, edges receiver-major (so receiving is a reshape + sum)."""

    def __init__(self, n):
        self.n = n
        edges = [(r, s) for r in range(n) for s in range(n) if s != r]
        index = lambda r, s: r * (n - 1) + (s if s < r else s - 1)  # noqa: E731
        pair = lambda a, b: max(a, b) * (max(a, b) - 1) // 2 + min(a, b)  # noqa: E731
        pairs = [(i, j) for i in range(1, n) for j in range(i)]
        t = lambda v: torch.tensor(v, dtype=torch.long)  # noqa: E731
        self.recv, self.send = t([e[0] for e in edges]), t([e[1] for e in edges])
        self.reverse = t([index(s, r) for r, s in edges])
        self.pair_of_edge = t([pair(r, s) for r, s in edges])
        self.edge_of_pair = t([index(i, j) for i, j in pairs])

    def ends(self, x):
        return x.index_select(1, self.recv), x.index_select(1, self.send)

    def sum_at_receivers(self, e):
        return e.reshape(e.shape[0], self.n, self.n - 1, e.shape[-1]).sum(2)

    def symmetrise(self, e):
        return (e + e.index_select(1, self.reverse)) * 0.5

    def at_pairs(self, e):
        return e.index_select(1, self.edge_of_pair)

    def from_pairs(self, p):
        return p.index_select(1, self.pair_of_edge)


def lengths(v):
    return (v.square().sum(-1, keepdim=True) + 1e-8).sqrt()


def edge_features(topo, pos, vel):
    (pr, ps), (vr, vs) = topo.ends(pos), topo.ends(vel)
    d = ps - pr
    return torch.cat([d, lengths(d), vs - vr], -1)


class GraphBlock(nn.Module):
    """Interaction network with one relation encoder (the inference module's `Single` typing)."""

    def __init__(self, node_in, edge_in):
        super().__init__()
        self.object_encoder = mlp(node_in, H, H)
        self.relation_encoder = mlp(edge_in + 2 * H, H, H)
        self.node_update = mlp(2 * H, H, H)

    def forward(self, topo, nodes, edges):
        h = self.object_encoder(nodes)
        for _ in range(STEPS):
            hr, hs = topo.ends(h)
            m = self.relation_encoder(torch.cat([edges, hr, hs], -1))
            h = h + self.node_update(torch.cat([h, topo.sum_at_receivers(m)], -1))
        return h, m


class Inference(nn.Module):
    def __init__(self):
        super().__init__()
        self.frame_graph = GraphBlock(8, 8)
        self.temporal = nn.ModuleList([nn.Linear(KERNEL * H, H) for _ in range(TEMPORAL)])
        self.type_graph, self.type_head = GraphBlock(H, H), mlp(H, H, TYPES)
        self.param_graph, self.param_head = GraphBlock(H, H), mlp(H, H, 1)

    def forward(self, topo, kp, actions):
        b, t, n, _ = kp.shape
        e, tf = n * (n - 1), t - 2  # two frames go to differencing (velocity, acceleration)
        pos, prev, before = kp[:, 2:], kp[:, 1:-1], kp[:, :-2]
        vel = (pos - prev) * VEL
        acc = ((pos - prev) - (prev - before)) * ACC
        nodes = torch.cat([pos, vel, acc, actions[:, 2:] / ACT], -1).reshape(b * tf, n, 8)
        pos, vel, acc = (x.reshape(b * tf, n, 2) for x in (pos, vel, acc))
        (pr, ps), (ar, as_) = topo.ends(pos), topo.ends(acc)
        d, rel = ps - pr, as_ - ar
        radial = (rel * d / lengths(d)).sum(-1, keepdim=True)
        edges = torch.cat([edge_features(topo, pos, vel), rel, radial], -1)
        node_h, edge_h = self.frame_graph(topo, nodes, edges)
        # Per edge over time: unfolded windows and a linear layer (vcdn concatenates narrows).
        x = edge_h.reshape(b, tf, e, H).permute(0, 2, 1, 3).reshape(b * e, tf, H)
        for layer in self.temporal:
            ln = x.shape[1] + 1 - KERNEL
            x = F.relu(layer(torch.cat([x[:, i:i + ln] for i in range(KERNEL)], -1)))
        edge_sum = x.amax(1).reshape(b, e, H)
        node_sum = node_h.reshape(b, tf, n, H).mean(1)
        _, type_m = self.type_graph(topo, node_sum, edge_sum)
        logits = self.type_head(topo.at_pairs(topo.symmetrise(type_m)))
        _, param_m = self.param_graph(topo, node_sum, edge_sum)
        param = self.param_head(topo.at_pairs(topo.symmetrise(param_m)))
        kr, ks = topo.ends(kp.reshape(b * t, n, 2))
        mean_dist = lengths(ks - kr).reshape(b, t, e, 1).mean(1)
        return logits, topo.at_pairs(mean_dist) + torch.tanh(param) * OFFSET


class Dynamics(nn.Module):
    def __init__(self):
        super().__init__()
        self.node_decoder = mlp(2 + 2 * (HISTORY - 1) + 2 * HISTORY, H, H, 5)
        self.force_encoders = nn.ModuleList([mlp(5, H, H, 1) for _ in range(1, TYPES)])

    def step(self, topo, hist, actions, weights, param):
        b, hl, n, _ = hist.shape
        last = hist[:, -1]
        vel = (hist[:, 1:] - hist[:, :-1]) * VEL
        nodes = torch.cat([last, vel.permute(0, 2, 1, 3).reshape(b, n, -1),
                           actions.permute(0, 2, 1, 3).reshape(b, n, -1) / ACT], -1)
        param, weights = topo.from_pairs(param), topo.from_pairs(weights)
        velocity = vel[:, -1] / VEL
        own = self.node_decoder(nodes)
        (pr, ps), (vr, vs) = topo.ends(last), topo.ends(velocity)
        d = ps - pr
        dist = lengths(d)
        unit, rel = d / dist, vs - vr
        radial = (rel * unit).sum(-1, keepdim=True)
        centripetal = F.relu(rel.square().sum(-1, keepdim=True) - radial.square()) / dist
        stretch = (dist - param) * STRETCH
        radial = radial * VEL
        law_in = torch.cat([stretch.abs(), radial, centripetal * ACC, stretch,
                            radial * stretch.sign()], -1)
        magnitude = 0
        for k, enc in enumerate(self.force_encoders, start=1):
            magnitude = magnitude + F.softplus(enc(law_in)) * stretch * weights[..., k:k + 1]
        out = torch.cat([own[..., :2] + topo.sum_at_receivers(unit * magnitude), own[..., 2:]], -1)
        mean = last + velocity + out[..., :2] / ACC
        half = (LOG_STD[1] - LOG_STD[0]) / 2
        log_diag = torch.tanh(out[..., 2:4] / half) * half + (LOG_STD[0] + half)
        return mean, torch.cat([log_diag, out[..., 4:5]], -1)

    def rollout(self, topo, hist, actions, weights, param, steps):
        window, preds = hist, []
        for s in range(steps):
            mean, chol = self.step(topo, window, actions[:, s:s + HISTORY], weights, param)
            window = torch.cat([window[:, 1:], mean.unsqueeze(1)], 1)
            preds.append((mean, chol))
        return preds


def gaussian_nll(mean, chol, truth):
    e = (truth - mean) * ACC
    a, bb, l21 = chol[..., 0], chol[..., 1], chol[..., 2]
    z1 = e[..., 0] * torch.exp(-a)
    z2 = (e[..., 1] - l21 * z1) * torch.exp(-bb)
    return (z1.square() + z2.square()) * 0.5 + a + bb


def refine(dyn, topo, kp, types, param, passes=PASSES, stop_early=False):
    """Coordinate ascent over the pairs' types (refine.rs); returns the types and passes made."""
    t = kp.shape[0]  # kp: [T, N, 2], one track
    padded = torch.cat([kp[:1].expand(SMOOTHING, -1, -1), kp, kp[-1:].expand(SMOOTHING, -1, -1)])
    obs = sum(padded[i:i + t] for i in range(2 * SMOOTHING + 1)) / (2 * SMOOTHING + 1)
    steps = min(ROLLOUT, t - HISTORY)
    starts = torch.arange(0, t - HISTORY - steps + 1, STRIDE)
    w, pairs = len(starts), len(types)
    gather = lambda src, off, ln: src[starts[:, None] + off + torch.arange(ln)]  # noqa: E731
    hist, future = gather(obs, 0, HISTORY), gather(obs, HISTORY, steps)
    acts = gather(torch.zeros_like(kp), 0, HISTORY + steps - 1)  # tracks from keypoints: no actions
    log_prior = [math.log(p) for p in PRIOR]
    types = list(types)
    for done in range(1, passes + 1):
        changed = False
        for p in range(pairs):
            cands = [types[:p] + [k] + types[p + 1:] for k in range(TYPES)]
            weights = F.one_hot(torch.tensor(cands), TYPES).float()
            weights = weights.unsqueeze(1).repeat(1, w, 1, 1).reshape(TYPES * w, pairs, TYPES)
            # All windows of the 3 candidates in one batch (repeated per call, as vcdn does).
            h, a, fut = (x.repeat(TYPES, 1, 1, 1) for x in (hist, acts, future))
            preds = dyn.rollout(topo, h, a, weights, param.repeat(TYPES * w, 1, 1), steps)
            nll = sum(gaussian_nll(m, c, fut[:, s]) for s, (m, c) in enumerate(preds))
            nll = nll.reshape(TYPES, -1).sum(1).tolist()
            scores = [v - sum(log_prior[x] for x in c) for v, c in zip(nll, cands)]
            best = min(range(TYPES), key=scores.__getitem__)
            changed |= best != types[p]
            types[p] = best
        if stop_early and not changed:
            break
    return types, done


def median_ms(repeats, f):
    f()
    times = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        f()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def emit(what, batch, ms):
    print(json.dumps({"what": what, "batch": batch, "ms": ms}), flush=True)


@torch.inference_mode()
def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    passes = int(sys.argv[2]) if len(sys.argv) > 2 else PASSES
    torch.manual_seed(0)
    detector = KeypointDetector(NF, K).eval()
    # Fold each BatchNorm into the convolution before it, as vcdn's frozen Transporter does.
    mods, fused = list(detector.encoder), []
    for m in mods:
        if isinstance(m, nn.BatchNorm2d):
            fused[-1] = fuse_conv_bn_eval(fused[-1], m)
        else:
            fused.append(m)
    detector.encoder = nn.Sequential(*fused)
    inference, dynamics = Inference().eval(), Dynamics().eval()
    topo = Topology(N)

    def graph_of(kp):
        logits, _ = inference(topo, kp, torch.zeros_like(kp))
        logits.tolist()  # vcdn reads the logits back (to_vec3)

    frames = torch.randn(FRAMES, 3, SIZE, SIZE)
    emit("graph from 100 frames, detection included", 1,
         median_ms(repeats, lambda: graph_of(detector(frames).unsqueeze(0))))
    kp = torch.randn(1, FRAMES, N, 2) * 0.3
    emit("graph from 100 frames of keypoints", 1, median_ms(repeats, lambda: graph_of(kp)))
    # The proposal: the inference module's most likely types and its parameters (not timed).
    logits, param = inference(topo, kp, torch.zeros_like(kp))
    types = logits[0].argmax(-1).tolist()
    emit(f"refinement of a graph from 100 frames ({ROLLOUT}-step rollouts, stride {STRIDE}, "
         f"{passes} passes over the pairs)", 1,
         median_ms(repeats, lambda: refine(dynamics, topo, kp[0], types, param, passes)))
    for batch in (1, 64):
        kp = torch.randn(batch, FRAMES, N, 2) * 0.3
        logits, param = inference(topo, kp, torch.zeros_like(kp))
        weights = F.one_hot(logits.argmax(-1), TYPES).float()  # hard_types
        hist, acts = kp[:, :HISTORY], torch.zeros(batch, HISTORY + ROLLOUT_STEPS - 1, N, 2)

        def roll():
            preds = dynamics.rollout(topo, hist, acts, weights, param, ROLLOUT_STEPS)
            preds[-1][0].tolist()

        emit("rollout step (40-step rollout)", batch, median_ms(repeats, roll) / ROLLOUT_STEPS)


if __name__ == "__main__":
    main()
