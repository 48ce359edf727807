"""SDT training throughput and achieved FLOP rate, against a dense matmul in the same run.

    python benchmarks/train_speed.py                 # cpu and paper model presets, 1 and 2 threads
    python benchmarks/train_speed.py --presets cpu --threads 2 --steps 30

For each model preset and thread count: samples/s of full training steps (sampling,
forward, backward, AdamW) on synthetic windows of the BallRun shapes, the FLOPs of one
step counted by torch's FlopCounterMode, hence GFLOP/s, beside the GFLOP/s of a dense
float32 matmul of similar size measured right before, and their ratio.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from sdt.algos.model import DecisionTransformer, ModelConfig, sdt_loss  # noqa: E402
from sdt.scales import SCALES  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402


def batch_of(cfg: ModelConfig, B: int):
    K = cfg.context
    return {"cond": {k: torch.randn(B, K) for k in cfg.tokens}, "states": torch.randn(B, K, cfg.state_dim),
            "actions": torch.rand(B, K, cfg.act_dim) * 1.8 - 0.9, "timesteps": torch.arange(K).repeat(B, 1),
            "valid": torch.ones(B, K, dtype=torch.bool)}


def step_flops(model, batch) -> int:
    with FlopCounterMode(display=False) as fc:
        loss, _ = sdt_loss(model, batch)
        loss.backward()
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops()


def time_steps(model, batch, steps: int) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    for _ in range(3):  # warm up
        loss, _ = sdt_loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    t = time.perf_counter()
    for _ in range(steps):
        loss, _ = sdt_loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t) / steps


def matmul_gflops(n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batch", type=int, default=None,
                    help="default: 64 (cpu), 256 (paper; the paper uses 2048 on a GPU)")
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {os.cpu_count()} cores, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    print("| preset | params | batch | threads | ms/step | samples/s | GFLOP/step | GFLOP/s | matmul GFLOP/s | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for preset in args.presets.split(","):
        cfg = ModelConfig(state_dim=7, act_dim=2, max_timestep=101, **SCALES[preset].transformer)
        B = args.batch or (64 if preset == "cpu" else 256)
        for threads in [int(t) for t in args.threads.split(",")]:
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            model = DecisionTransformer(cfg)
            batch = batch_of(cfg, B)
            flops = step_flops(model, batch)
            mm = matmul_gflops()
            sec = time_steps(model, batch, args.steps)
            achieved = flops / sec / 1e9
            params = sum(p.numel() for p in model.parameters())
            print(f"| {preset} | {params} | {B} | {threads} | {1e3 * sec:.1f} | {B / sec:.0f} | {flops / 1e9:.2f} "
                  f"| {achieved:.1f} | {mm:.1f} | {achieved / mm:.2f} |", flush=True)


if __name__ == "__main__":
    main()
