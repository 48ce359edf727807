"""Alignment sweep (paper Figure 3): evaluate a policy over a grid of target suffixes and
target returns and plot the achieved suffix (the episode's robustness) and normalized
reward against the target suffix, one curve per target return."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..data.episodes import EnvPool
from ..data.tasks import get_task
from ..evaluate import EvalConfig, default_targets, load_policy, rollout, summarize
from ..io import atomic_path, atomic_write_bytes
from .grids import CIRCLE_TASKS, RUN_TASKS, Cell
from .runner import ensure_trained


def default_grid(task, meta):
    """Target suffixes around the default target (negative to a few times it) and three
    target returns up to the default target return."""
    R, S = default_targets(task, meta)
    S = abs(S) if S else task.target_suffix
    suffixes = [round(S * f, 4) for f in (-2, -1, 0, 0.5, 1, 2, 3)]
    returns = [round(R * f, 1) for f in (0.7, 0.85, 1.0)]
    return suffixes, returns


def alignment_sweep(run, suffixes: Optional[Sequence[float]] = None, returns: Optional[Sequence[float]] = None,
                    episodes: int = 10, seeds: Sequence[int] = (0,), workers: int = 2, out=None) -> dict:
    policy = load_policy(run)
    task = get_task(policy.meta["task"])
    d_suffixes, d_returns = default_grid(task, policy.meta)
    suffixes = list(suffixes or d_suffixes)
    returns = list(returns or d_returns)
    run = Path(run)
    out = Path(out) if out else (run if run.is_dir() else run.parent) / "alignment"
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    n_parallel = max(1, min(episodes, 8 * workers))
    base = EvalConfig(workers=workers)
    with EnvPool(task.name, workers, slots=n_parallel, reset_noise=base.reset_noise) as pool:
        for R in returns:
            for S in suffixes:
                cfg = replace(base, target_return=float(R), target_suffix=float(S))
                recs = []
                for seed in seeds:
                    for start in range(0, episodes, n_parallel):
                        recs += rollout(policy, cfg, seed, pool, list(range(start, min(episodes, start + n_parallel))))
                cells.append({"target_return": R, "target_suffix": S, "summary": summarize(recs)})
    result = {"task": task.name, "algo": policy.algo.name, "cells": cells}
    atomic_write_bytes(out / "alignment.json", json.dumps(result, indent=2).encode())
    result["png"] = str(plot(result, out / "alignment.png"))
    result["json"] = str(out / "alignment.json")
    return result


def grid_table(result: dict) -> str:
    """The sweep as a markdown table: a row per target return, a column per target suffix,
    each cell "rate / achieved return / achieved robustness" (the episodes' means)."""
    suffixes = sorted({c["target_suffix"] for c in result["cells"]})
    by_pair = {(c["target_return"], c["target_suffix"]): c["summary"] for c in result["cells"]}
    lines = ["| target return | " + " | ".join(f"suffix {S:g}" for S in suffixes) + " |",
             "|---|" + "---|" * len(suffixes)]
    for R in sorted({c["target_return"] for c in result["cells"]}):
        row = [by_pair[(R, S)] for S in suffixes]  # the sweep is a full grid
        lines.append(f"| {R:g} | " + " | ".join(
            f"{s['rate']:.2f} / {s['return']:.0f} / {s['robustness']:+.3f}" for s in row) + " |")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(5, 6), sharex=True)
    for R in sorted({c["target_return"] for c in result["cells"]}):
        cells = sorted((c for c in result["cells"] if c["target_return"] == R), key=lambda c: c["target_suffix"])
        x = np.array([c["target_suffix"] for c in cells])
        for ax, key in ((top, "reward"), (bottom, "robustness")):
            m = np.array([c["summary"][key] for c in cells])
            s = np.array([c["summary"][f"{key}_std"] for c in cells])
            ax.plot(x, m, marker="o", label=f"target return {R:g}")
            ax.fill_between(x, m - s, m + s, alpha=0.2)
    xs = sorted({c["target_suffix"] for c in result["cells"]})
    bottom.plot(xs, xs, "k:", lw=1, label="achieved = target")
    bottom.axhline(0, color="gray", lw=0.8, ls="--")
    top.set_ylabel("normalized reward")
    bottom.set_ylabel("achieved suffix (episode robustness)")
    bottom.set_xlabel("target suffix")
    top.set_title(f"{result['algo']} on {result['task']}")
    top.legend(fontsize=7)
    bottom.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


def run_alignment(scale: str = "cpu", root: Path = Path("results"), runs: Path = Path("runs"),
                  tasks: Optional[Sequence[str]] = None, episodes: int = 5) -> Path:
    """Figure 3: SDT and RvS-Rrho (table2's seed-0 runs) over target suffix x return."""
    out = Path(root) / scale / "alignment"
    lines = [f"# alignment ({scale} scale)", "", "Achieved suffix (episode robustness) and normalized reward "
             f"against the target suffix, {episodes} episodes per grid point, seed-0 runs of table2.", ""]
    for task in tasks or (RUN_TASKS + CIRCLE_TASKS):
        for method in ("sdt", "rvs-rrho"):
            cell = Cell(task, method, 0, method)
            cfg = ensure_trained(cell, scale, runs)
            target = out / task / method
            if not (target / "alignment.json").is_file():
                alignment_sweep(cfg.run_dir, episodes=episodes, seeds=(0,), workers=2, out=target)
            res = json.loads((target / "alignment.json").read_text())
            xs = np.array([c["target_suffix"] for c in res["cells"]])
            ys = np.array([c["summary"]["robustness"] for c in res["cells"]])
            corr = float(np.corrcoef(xs, ys)[0, 1]) if np.std(ys) > 0 else float("nan")
            lines += [f"## {task} {method}", "", f"correlation of target and achieved suffix: {corr:.2f}", "",
                      f"![{task} {method}]({task}/{method}/alignment.png)", ""]
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path
