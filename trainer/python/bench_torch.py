"""Training throughput and batch-1 latency of a pushgen architecture in PyTorch from Python.

The counterpart of `pushgen-trainer bench` (which runs this script itself with
`--compare-python`): the same layer list, batch, thread count, Adam (torch.optim.Adam,
default settings but the learning rate) and MSE loss, on a fixed synthetic batch shaped
like real observations. Prints one JSON object.

    .venv/bin/python trainer/python/bench_torch.py --arch arch.json --batch 64 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pushgen_model import PushNet  # noqa: E402


def synthetic_batch(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rectangles of a few hundred set pixels with x/y in the tens of cm (like bench.rs)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 2, 100, 100), dtype=np.float32)
    y = np.zeros((n, 2), dtype=np.float32)
    for i in range(n):
        r0, c0 = rng.integers(20, 70, size=2)
        h, w = rng.integers(8, 20), rng.integers(8, 25)
        dx, dy = rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.3)
        cols = np.arange(w, dtype=np.float32) * 0.0076
        rows = (h - np.arange(h, dtype=np.float32)) * 0.0076
        x[i, 0, r0 : r0 + h, c0 : c0 + w] = dx + cols[None, :]
        x[i, 1, r0 : r0 + h, c0 : c0 + w] = dy + rows[:, None]
        y[i] = (rng.uniform(-0.02, 0.02), rng.uniform(0.0, 0.03))
    return x, y


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", required=True, help="JSON file with the architecture (layer list)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--infer-iters", type=int, default=200)
    p.add_argument("--lr", type=float, default=1e-3)
    a = p.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(1)
    with open(a.arch) as f:
        arch = json.load(f)
    norm = {
        "input_mean": [0.0, 0.002],
        "input_std": [0.02, 0.02],
        "output_mean": [0.0, 0.015],
        "output_std": [0.01, 0.01],
    }
    model = PushNet(arch, norm)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    xs, ys = synthetic_batch(a.batch, 7)
    x, y = torch.from_numpy(xs), torch.from_numpy(ys)

    def step() -> float:
        opt.zero_grad()
        # Same as the Rust side: MSE between normalised prediction and normalised target.
        pred = model.forward_normalised((x - model.input_mean) / model.input_std)
        loss = torch.nn.functional.mse_loss(pred, (y - model.output_mean) / model.output_std)
        loss.backward()
        opt.step()
        return loss.item()

    for _ in range(a.warmup):
        step()
    rounds = []
    for _ in range(a.rounds):
        t = time.perf_counter()
        for _ in range(a.steps):
            step()
        rounds.append(a.steps * a.batch / (time.perf_counter() - t))

    model.eval()
    one = xs[:1].copy()
    lat = []
    with torch.no_grad():
        for _ in range(10):
            model(torch.from_numpy(one)).numpy()
        for _ in range(a.infer_iters):
            t = time.perf_counter()
            model(torch.from_numpy(one)).numpy()
            lat.append((time.perf_counter() - t) * 1e3)
    lat.sort()
    print(
        json.dumps(
            {
                "train_images_per_s": sorted(rounds)[len(rounds) // 2],
                "train_images_per_s_rounds": rounds,
                "infer_ms_batch1": lat[len(lat) // 2],
                "batch": a.batch,
                "threads": torch.get_num_threads(),
                "torch_version": torch.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
