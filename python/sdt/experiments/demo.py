"""`sdt demo`: the project's main job, on a fresh machine with nothing to download.

Collects the small dataset of one task (the DSRL-like recipe of sdt.data.collect), relabels it
with stlrob, trains SDT (`cpu` scale) and BC-safe on it, evaluates both with the same
evaluator and prints the paper's metrics side by side.  Finished steps are reused on a
rerun (the dataset, the relabeling cache and complete runs), so an interrupted demo
resumes.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np


def _done(run: Path, steps: int) -> bool:
    ck = run / "checkpoint.pt"
    if not ck.is_file():
        return False
    from ..io import load_checkpoint

    return int(load_checkpoint(ck)["step"]) >= steps


def seed_standard_error(summary: dict, key: str) -> float:
    """Standard error of the mean over evaluation seeds (sample std of the per-seed means)."""
    n = int(summary.get("seeds", 0))
    return float(summary[f"{key}_seed_std"] / np.sqrt(n - 1)) if n > 1 else float("inf")


def verdict(sdt: dict, bc: dict) -> str:
    """The paper's reading (Section 5), with the noise of the seeds: SDT wins when it is at
    least as safe as BC-safe (rate) and earns more reward by more than 2 standard errors of
    the difference of their per-seed means."""
    gap = sdt["reward"] - bc["reward"]
    se = float(np.hypot(seed_standard_error(sdt, "reward"), seed_standard_error(bc, "reward")))
    text = (f"rate {sdt['rate']:.2f} vs {bc['rate']:.2f}, reward {sdt['reward']:.2f} vs {bc['reward']:.2f} "
            f"(difference {gap:+.2f}, 2 standard errors over seeds {2 * se:.2f})")
    if sdt["rate"] >= bc["rate"] and gap > 2 * se:
        return f"SDT beats BC-safe: as safe or safer and more reward beyond the seed noise: {text}."
    if sdt["rate"] > bc["rate"]:
        return f"SDT is safer than BC-safe: {text}."
    return f"SDT does not beat BC-safe here: {text}."


def run_demo(task: str = "BallRun", out: Path = Path("runs/demo"), episodes: int = 20,
             seeds: Optional[Sequence[int]] = None, steps: Optional[int] = None, workers: int = 2,
             fresh: bool = False) -> int:
    from ..data.dataset import dataset_path, load_dataset
    from ..data.relabel import relabel
    from ..data.tasks import get_task
    from ..evaluate import EvalConfig, evaluate, format_table
    from ..io import atomic_write_bytes
    from ..train import TrainConfig, train

    t_start = time.perf_counter()
    task = get_task(task)
    seeds = tuple(seeds or (0, 1, 2))
    out = Path(out) / task.name
    timings = {}

    # 1. Data: the small preset, collected once (resumable) and cached.
    t0 = time.perf_counter()
    if not dataset_path(task.name, "small").is_file():
        from ..data.collect import collect

        print(f"[1/4] collecting the small {task.name} dataset ...", flush=True)
        collect(task.name, preset="small", workers=workers, seed=0)
    ds = load_dataset(task.name, preset="small")
    rl = relabel(ds)
    timings["data"] = time.perf_counter() - t0
    print(f"[1/4] data: {ds.num_episodes} episodes, {ds.num_transitions} steps, "
          f"{100 * rl.satisfaction:.1f}% satisfy {rl.spec}", flush=True)

    # 2-3. SDT and BC-safe, same data, resumed or reused when already trained.
    results = []
    for algo in ("sdt", "bc-safe"):
        cfg = TrainConfig(task=task.name, algo=algo, data_preset="small", run_dir=str(out / algo),
                          steps=steps if algo == "sdt" else None)
        cfg = cfg.resolved()
        run = Path(cfg.run_dir)
        if fresh and run.exists():
            shutil.rmtree(run)
        t0 = time.perf_counter()
        if not _done(run, cfg.steps):
            step = "[2/4]" if algo == "sdt" else "[3/4]"
            print(f"{step} training {algo} ({cfg.steps} steps, batch {cfg.batch_size}) ...", flush=True)
            cfg.resume = (run / "checkpoint.pt").is_file()
            train(cfg, data=(task, ds, rl))
        timings[f"train {algo}"] = time.perf_counter() - t0

    # 4. Evaluation: Algorithm 1, seeds x episodes.
    for algo in ("sdt", "bc-safe"):
        t0 = time.perf_counter()
        print(f"[4/4] evaluating {algo}: {len(seeds)} seeds x {episodes} episodes ...", flush=True)
        res = evaluate(out / algo, EvalConfig(episodes=episodes, seeds=seeds, workers=workers))
        atomic_write_bytes(out / algo / "eval-fixed.json", json.dumps(res, indent=2).encode())
        results.append({"name": "SDT" if algo == "sdt" else "BC-safe", "summary": res["summary"]})
        timings[f"eval {algo}"] = time.perf_counter() - t0

    print()
    print(format_table(results, title=f"{task.name}, small dataset, cpu scale (normalized reward: "
                                      f"safe episodes of the data span {rl.reward_min:.0f}-{rl.reward_max:.0f})"))
    sdt, bc = results[0]["summary"], results[1]["summary"]
    print(f"\n{verdict(sdt, bc)}")
    total = time.perf_counter() - t_start
    print(f"Wall time {total / 60:.1f} min (" +
          ", ".join(f"{k} {v:.0f}s" for k, v in timings.items()) + f").  Runs in {out}")
    atomic_write_bytes(out / "demo.json", json.dumps({"results": results, "timings": timings, "wall_s": total},
                                                     indent=2).encode())
    return 0
