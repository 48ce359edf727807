"""SDT training throughput and achieved FLOP rate, against a dense matmul in the same run.

    python benchmarks/train_speed.py                      # cpu and paper presets, 1 and 2 threads
    python benchmarks/train_speed.py --presets cpu --threads 1 --baseline /tmp/sdt-base --rounds 5
    python benchmarks/train_speed.py --presets cpu --layout   # one training on 2 threads, or two on 1?

A row is one model preset, thread count and code tree: ms per full training step
(``learner.sample`` of real K-step windows with `Sequences` when the `--data-preset`
dataset of BallRun is in $SDT_DATA_DIR, synthetic windows of the BallRun shapes
otherwise; then the loss, backward, gradient clip and AdamW step of ``learner.update``),
samples/s, the FLOPs of one step counted by torch's FlopCounterMode, hence GFLOP/s,
beside the GFLOP/s of a dense float32 matmul measured in the same process right before,
and their ratio.  A floor line follows each row group: one step's matrix products,
attention kernels and AdamW update replayed on their own (`kernel_floor`), the least
time any eager implementation of the step on these kernels could take, against what
the goals need.

Every measurement runs in a fresh process.  ``--baseline DIR`` adds the same rows for
another checkout (``git worktree add /tmp/sdt-base dec1012``: the landed code), its
``DIR/python`` first on the path; the trees alternate round by round and each row keeps
the fastest of ``--rounds`` (other jobs on the machine only ever slow a round down).
``--layout`` compares grid throughput: one training on all threads against as many
concurrent one-thread trainings (the experiment runner's ``--workers``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

HERE = Path(__file__).resolve().parent


# ---------------------------------------------------------------------------- one measurement (child process)


def _synthetic_sampler(cfg, B: int):
    import torch

    K = cfg.context
    batch = {"cond": {k: torch.randn(B, K) for k in cfg.tokens}, "states": torch.randn(B, K, cfg.state_dim),
             "actions": torch.rand(B, K, cfg.act_dim) * 1.8 - 0.9, "timesteps": torch.arange(K).repeat(B, 1),
             "valid": torch.ones(B, K, dtype=torch.bool)}
    batch["valid"][: B // 10, : K // 2] = False  # some left padding, as real windows have
    return lambda: batch


def _data_sampler(learner, preset: str, B: int):
    """learner.sample over the BallRun dataset `preset`, or None where it is not collected."""
    import numpy as np
    from sdt.algos.sequences import Normalizer, Sequences, robustness_weights
    from sdt.data.dataset import load_dataset
    from sdt.data.relabel import relabel
    from sdt.data.tasks import get_task

    task = get_task("BallRun")
    try:
        ds = load_dataset(task.name, preset=preset)
    except (FileNotFoundError, OSError, ValueError):
        return None
    rl = relabel(ds)
    norm = Normalizer.fit(ds, rl)
    seqs = Sequences(ds, rl, norm, episode_weights=robustness_weights(rl.robustness, task.sample_offset))
    rng = np.random.default_rng(0)
    return lambda: learner.sample(seqs, rng, B)


def matmul_gflops(n: int = 1024, reps: int = 10) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t, c = time.perf_counter(), time.process_time()
    for _ in range(reps):
        a @ b
    flop = 2 * n ** 3 * reps / 1e9
    return flop / (time.perf_counter() - t), flop / (time.process_time() - c)


# The kernels a step cannot do without in eager PyTorch: its matrix products, attention
# and the AdamW update.
KERNELS = {"gemm": ("mm", "addmm", "bmm", "baddbmm"),
           "attention": ("_scaled_dot_product_flash_attention_for_cpu",
                         "_scaled_dot_product_flash_attention_for_cpu_backward"),
           "optimizer": ("_fused_adamw_",)}


def kernel_floor(update, batch: dict, rounds: int = 5, reps: int = 5) -> dict:
    """Seconds per step of one step's KERNELS alone.  Every call of them in a real step
    (forward, backward and optimizer) is recorded with its inputs and then replayed on
    its own, back to back, keeping the fastest of `rounds`.  Everything else (the
    elementwise ops, layer norms, gradient clipping, the Python) is left out, and the
    replayed inputs stay in cache, so this is a lower bound on the step time of any eager
    float32 implementation of the same model and optimizer."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import FlopCounterMode

    def frozen(a):
        if isinstance(a, (list, tuple)):
            return type(a)(frozen(x) for x in a)
        return a.detach().clone() if isinstance(a, torch.Tensor) else a

    kind_of = {name: kind for kind, names in KERNELS.items() for name in names}

    class Record(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.calls = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            kind = kind_of.get(func.overloadpacket.__name__)
            if kind is not None:
                self.calls.append((kind, func, frozen(args), {k: frozen(v) for k, v in kwargs.items()}))
            return func(*args, **kwargs)

    with Record() as rec:
        update(batch)
    out = {}
    for kind in KERNELS:
        calls = [(f, a, k) for of, f, a, k in rec.calls if of == kind]
        best = float("inf")
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(reps):
                for f, a, k in calls:
                    f(*a, **k)
            best = min(best, (time.perf_counter() - t) / reps)
        with FlopCounterMode(display=False) as fc:
            for f, a, k in calls:
                f(*a, **k)
        out[kind], out[kind + "_calls"], out[kind + "_flops"] = best, len(calls), fc.get_total_flops()
    return out


def measure(preset: str, threads: int, steps: int, batch: int, data_preset: str) -> dict:
    """Time `steps` training steps of the code tree on sys.path; a dict of the results."""
    import torch
    from sdt.algos.model import ModelConfig
    from sdt.algos.registry import build_learner, get_algo
    from sdt.algos.sequences import Normalizer
    from sdt.scales import SCALES, get_scale
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    norm = Normalizer(state_mean=[0.0] * 7, state_std=[1.0] * 7, return_scale=1.0, cost_scale=1.0)
    learner = build_learner(get_algo("sdt"), (7, 2), preset, norm, max_timestep=101)
    budget = get_scale(preset).budget["transformer"]
    learner.setup(budget["lr"], 1e-4, budget["warmup"], 0.25, False)
    sample = _data_sampler(learner, data_preset, batch)
    source = f"BallRun/{data_preset}"
    if sample is None:
        cfg = ModelConfig(state_dim=7, act_dim=2, max_timestep=101, **SCALES[preset].transformer)
        sample, source = _synthetic_sampler(cfg, batch), "synthetic"
    with FlopCounterMode(display=False) as fc:
        learner.update(sample())
    flops = fc.get_total_flops()
    for _ in range(3):  # warm up
        learner.update(sample())
    mm, mm_cpu = matmul_gflops()
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        learner.update(sample())
    sec, cpu = (time.perf_counter() - t) / steps, (time.process_time() - c) / steps
    return {"sec": sec, "cpu": cpu, "flops": flops, "matmul": mm, "matmul_cpu": mm_cpu, "source": source,
            "params": sum(p.numel() for p in learner.module.parameters()),
            "floor": kernel_floor(learner.update, sample())}


# ---------------------------------------------------------------------------- the driver


def _launch(tree: Path, args, preset: str, threads: int) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree / "python"), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, str(HERE / "train_speed.py"), "--child", preset, "--threads", str(threads),
           "--steps", str(args.steps), "--batch", str(args.batch or 0), "--data-preset", args.data_preset]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode:
        msg = f"benchmark child failed with exit code {proc.returncode}"
        raise SystemExit(msg)
    return json.loads(out.strip().splitlines()[-1])


def _batch(args, preset: str) -> int:
    return args.batch or (64 if preset == "cpu" else 256)


def table(args, trees: dict) -> None:
    print("| code | preset | params | batch | threads | data | ms/step | samples/s | GFLOP/step | GFLOP/s "
          "| matmul GFLOP/s | ratio | CPU ms/step | ratio in CPU time |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    best: dict = {}
    for preset in args.presets.split(","):
        for threads in [int(t) for t in args.threads.split(",")]:
            for _ in range(args.rounds):
                for name, tree in trees.items():
                    r = _result(_launch(tree, args, preset, threads))
                    key = (name, preset, threads)
                    # the fastest round, and the matmul rate of that same process
                    if key not in best or r["sec"] < best[key]["sec"]:
                        best[key] = r
            for name in trees:
                r, B = best[(name, preset, threads)], _batch(args, preset)
                flops = r["flops"]  # what this tree computes per step
                achieved = flops / r["sec"] / 1e9
                print(f"| {name} | {preset} | {r['params']} | {B} | {threads} | {r['source']} | {1e3 * r['sec']:.1f} "
                      f"| {B / r['sec']:.0f} | {flops / 1e9:.2f} | {achieved:.1f} | {r['matmul']:.1f} "
                      f"| {achieved / r['matmul']:.2f} | {1e3 * r['cpu']:.1f} "
                      f"| {flops / r['cpu'] / 1e9 / r['matmul_cpu']:.2f} |", flush=True)
            r = best[("current", preset, threads)]
            if "baseline" in trees:
                old = best[("baseline", preset, threads)]
                print(f"|  | {preset}, {threads} thread(s): current / baseline samples/s = "
                      f"{old['sec'] / r['sec']:.2f}, "
                      f"in CPU time {old['cpu'] / r['cpu']:.2f} (goal >= 2) |||||||||||||", flush=True)
            ratio, ratio_cpu = r["flops"] / r["sec"] / 1e9 / r["matmul"], r["flops"] / r["cpu"] / 1e9 / r["matmul_cpu"]
            if preset == "cpu":
                print(f"|  | cpu, {threads} thread(s): FLOP rate / matmul rate = {ratio:.2f}, in CPU time "
                      f"{ratio_cpu:.2f} (goal >= 0.5) |||||||||||||", flush=True)
            print(_floor_line(preset, threads, r, best.get(("baseline", preset, threads))), flush=True)


def _floor_line(preset: str, threads: int, r: dict, baseline: Optional[dict] = None) -> str:
    """What the kernel floor (kernel_floor) of the current tree allows, against the goals."""
    f = r["floor"]
    floor = sum(f[kind] for kind in KERNELS)
    best_ratio = r["flops"] / floor / 1e9 / r["matmul"]
    goal = r["flops"] / 1e9 / (0.5 * r["matmul"])  # the step time at half the matmul rate
    parts = ", ".join(f"{f[kind + '_calls']} {kind} {1e3 * f[kind]:.1f}" for kind in KERNELS)
    gemm_rate = f["gemm_flops"] / f["gemm"] / 1e9
    text = (f"|  | {preset}, {threads} thread(s), floor: the step's kernels alone (calls, kind, ms: {parts}) take "
            f"{1e3 * floor:.1f} ms, so FLOP rate / matmul rate <= {best_ratio:.2f} "
            f"(0.5 needs <= {1e3 * goal:.1f} ms/step); its GEMMs alone run at {gemm_rate:.0f} GFLOP/s "
            f"({gemm_rate / r['matmul']:.2f} of the matmul rate)")
    if baseline is not None:
        text += f"; 2x the baseline needs <= {0.5e3 * baseline['sec']:.1f} ms/step"
    return text + " |||||||||||||"


def layout(args, tree: Path) -> None:
    """Samples/s of the whole machine: one training on n threads, or n trainings on 1."""
    n = os.cpu_count() or 1
    print("| preset | layout | samples/s per training | samples/s in all |\n|---|---|---|---|")
    for preset in args.presets.split(","):
        B = _batch(args, preset)
        best = {"one": 0.0, "many": 0.0}
        for _ in range(args.rounds):
            best["one"] = max(best["one"], B / _result(_launch(tree, args, preset, n))["sec"])
            procs = [_launch(tree, args, preset, 1) for _ in range(n)]
            best["many"] = max(best["many"], sum(B / _result(p)["sec"] for p in procs))
        print(f"| {preset} | 1 training x {n} threads | {best['one']:.0f} | {best['one']:.0f} |")
        print(f"| {preset} | {n} trainings x 1 thread | {best['many'] / n:.0f} | {best['many']:.0f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batch", type=int, default=None,
                    help="default: 64 (cpu), 256 (paper; the paper uses 2048 on a GPU)")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per round")
    ap.add_argument("--rounds", type=int, default=3, help="fresh processes per row; the fastest is kept")
    ap.add_argument("--data-preset", default="small", help="BallRun dataset to sample windows from, if collected")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to time beside this one")
    ap.add_argument("--layout", action="store_true", help="compare thread layouts instead")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        B = args.batch or _batch(args, args.child)
        print(json.dumps(measure(args.child, int(args.threads), args.steps, B, args.data_preset)))
        return
    import torch

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {os.cpu_count()} cores, load average {load:.1f} at the start, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, fastest of {args.rounds} rounds")
    current = HERE.parent
    if args.layout:
        layout(args, current)
        return
    trees = {"current": current}
    if args.baseline is not None:
        trees["baseline"] = args.baseline
    table(args, trees)


if __name__ == "__main__":
    main()
