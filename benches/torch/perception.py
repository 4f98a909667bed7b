"""The reference Transporter (V-CDN's KeyPointNet at the Ball sizes: 5 keypoints, nf 16, 64x64
inputs) in PyTorch, timed like `vcdn bench perception`: keypoint detection at batch 1 and 64
(evaluation mode, no gradients) and a training step (forward, backward, Adam) at batch 16 and
32, each the median of REPEATS timings after one warm-up.

Written from the architecture the reference describes (docs of vcdn and the V-CDN paper):
feature extractor and keypoint detector of five conv-BatchNorm-LeakyReLU(0.2) blocks
(k7 s1 3->nf, k5 s1 nf->nf, k4 s2 nf->2nf, k3 s1 2nf->2nf, k4 s2 2nf->4nf), a 1x1 head to
the keypoint heatmaps, spatial softmax and expected position; Gaussian heatmaps summed over
keypoints, transport F_src (1 - H_src)(1 - H_tgt) + H_tgt F_tgt; refiner convT k4 s2, conv
k3, convT k4 s2, conv k5, conv k7; loss 10 x MSE.

Prints one JSON line per measurement: {"what", "batch", "ms"}.
"""
import json
import statistics
import sys
import time

import torch
from torch import nn

NF, K, SIZE, INV_STD = 16, 5, 64, 10.0


def block(cin, cout, k, s):
    """A stride-`s` convolution that keeps the size at stride 1, BatchNorm, LeakyReLU."""
    return [nn.Conv2d(cin, cout, k, s, (k - 1) // 2), nn.BatchNorm2d(cout), nn.LeakyReLU(0.2)]


def encoder(nf):
    return nn.Sequential(
        *block(3, nf, 7, 1),
        *block(nf, nf, 5, 1),
        nn.Conv2d(nf, 2 * nf, 4, 2, 1), nn.BatchNorm2d(2 * nf), nn.LeakyReLU(0.2),
        *block(2 * nf, 2 * nf, 3, 1),
        nn.Conv2d(2 * nf, 4 * nf, 4, 2, 1), nn.BatchNorm2d(4 * nf), nn.LeakyReLU(0.2),
    )


class KeypointDetector(nn.Module):
    def __init__(self, nf, k):
        super().__init__()
        self.encoder = encoder(nf)
        self.head = nn.Conv2d(4 * nf, k, 1)
        n = SIZE // 4
        lin = torch.linspace(-1, 1, n)
        self.register_buffer("pos_x", lin.repeat(n))
        self.register_buffer("pos_y", lin.repeat_interleave(n))

    def forward(self, x):
        logits = self.head(self.encoder(x))
        b, k, h, w = logits.shape
        prob = torch.softmax(logits.reshape(b, k, h * w), dim=-1)
        kx = (prob * self.pos_x).sum(-1, keepdim=True)
        ky = (prob * self.pos_y).sum(-1, keepdim=True)
        return torch.cat([kx, ky], -1)


class Transporter(nn.Module):
    def __init__(self, nf=NF, k=K):
        super().__init__()
        self.feature_extractor = encoder(nf)
        self.keypoint_predictor = KeypointDetector(nf, k)
        self.refiner = nn.Sequential(
            nn.ConvTranspose2d(4 * nf, 4 * nf, 4, 2, 1), nn.BatchNorm2d(4 * nf), nn.LeakyReLU(0.2),
            *block(4 * nf, 2 * nf, 3, 1),
            nn.ConvTranspose2d(2 * nf, 2 * nf, 4, 2, 1), nn.BatchNorm2d(2 * nf), nn.LeakyReLU(0.2),
            *block(2 * nf, nf, 5, 1),
            nn.Conv2d(nf, 3, 7, 1, 3),
        )
        n = SIZE // 4
        self.register_buffer("grid", torch.linspace(-1, 1, n))

    def heatmaps(self, kp):
        mu_x = kp[:, :, 0].reshape(*kp.shape[:2], 1, 1)
        mu_y = kp[:, :, 1].reshape(*kp.shape[:2], 1, 1)
        gx = (self.grid.reshape(1, 1, 1, -1) - mu_x) ** 2
        gy = (self.grid.reshape(1, 1, -1, 1) - mu_y) ** 2
        return torch.exp(-(gx + gy) * INV_STD**2)

    def forward(self, src, tgt):
        b = src.shape[0]
        both = torch.cat([src, tgt], 0)
        features = self.feature_extractor(both)
        heat = self.heatmaps(self.keypoint_predictor(both)).sum(1, keepdim=True)
        f_src, f_tgt = features[:b], features[b:]
        h_src, h_tgt = heat[:b], heat[b:]
        mixed = f_src * (1 - h_src) * (1 - h_tgt) + f_tgt * h_tgt
        return self.refiner(mixed)


def median_ms(repeats, f):
    f()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    torch.manual_seed(0)
    model = Transporter()
    model.eval()
    for batch in (1, 64):
        x = torch.randn(batch, 3, SIZE, SIZE)

        def detect():
            with torch.inference_mode():
                model.keypoint_predictor(x)

        print(json.dumps({"what": "keypoint detection", "batch": batch, "ms": median_ms(repeats, detect)}), flush=True)
    model.train()
    adam = torch.optim.Adam(model.parameters(), lr=1e-3)
    for batch in (16, 32):
        s, t = torch.randn(batch, 3, SIZE, SIZE), torch.randn(batch, 3, SIZE, SIZE)

        def step():
            adam.zero_grad(set_to_none=True)
            loss = 10 * ((model(s, t) - t) ** 2).mean()
            loss.backward()
            adam.step()

        print(json.dumps({"what": "training step (forward, backward, Adam)", "batch": batch, "ms": median_ms(repeats, step)}), flush=True)


if __name__ == "__main__":
    main()
