"""What a small learned segmentation network would cost on the loop's CPU (issue #31: measure before
choosing between it and the appearance model that tuning learns from the rod's own path).

A small encoder-decoder (two poolings, skip connections: the FASTDLO / RT-DLO idea at a CPU's size,
untrained: the cost does not depend on the weights) timed in torch on one thread, as the loop's
process would run it, per frame size and width. Prints CPU p50 / max per frame.

    python bench/segnet_cost.py
"""
from __future__ import annotations

import sys
import time

import torch
from torch import nn


def block(i: int, o: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True))


class TinySeg(nn.Module):
    def __init__(self, c: int = 16):
        super().__init__()
        self.e1 = block(3, c)
        self.e2 = nn.Sequential(nn.MaxPool2d(2), block(c, 2 * c))
        self.e3 = nn.Sequential(nn.MaxPool2d(2), block(2 * c, 4 * c))
        self.up = nn.Upsample(scale_factor=2)
        self.d2 = block(6 * c, 2 * c)
        self.d1 = block(3 * c, c)
        self.out = nn.Conv2d(c, 1, 1)

    def forward(self, x):
        a = self.e1(x)
        b = self.e2(a)
        c = self.e3(b)
        d = self.d2(torch.cat([self.up(c), b], 1))
        return self.out(self.d1(torch.cat([self.up(d), a], 1)))


def main() -> int:
    torch.set_num_threads(1)
    print("frame -> rod probability, one thread, CPU time per frame:")
    for c, (w, h) in [(8, (640, 480)), (8, (320, 240)), (16, (320, 240)), (16, (160, 120))]:
        m = TinySeg(c).eval()
        x = torch.rand(1, 3, h, w)
        with torch.inference_mode():
            for _ in range(3):
                m(x)
            ts = []
            for _ in range(20):
                t = time.thread_time()
                m(x)
                ts.append(1e3 * (time.thread_time() - t))
        ts.sort()
        n = sum(p.numel() for p in m.parameters())
        print(f"  width {c:2d}, {w}x{h}: {n:6d} parameters, p50 {ts[10]:6.1f} ms, max {ts[-1]:6.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
