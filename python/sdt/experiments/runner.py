"""`sdt experiment NAME`: the paper's tables and figures with one resumable runner.

An experiment is a grid of cells (task x method x seed).  A cell trains a run (shared
between experiments: the SDT of `table2` is also the one of `ablation-suffix` and
`alignment`) and evaluates it; its result is written atomically as one JSON file, and a
rerun skips finished cells, so an interrupted grid resumes where it stopped (training
itself resumes from its last checkpoint).  Runs are trained in parallel worker
processes.  When the grid is done (or with `--report-only`), the experiment's report is
written: markdown tables beside the paper's numbers and PNG plots.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from ..io import atomic_write_bytes, load_checkpoint
from ..scales import get_scale
from .grids import ALL_TASKS, EXPERIMENTS, GRIDS, Cell

# ---------------------------------------------------------------------------- running


@dataclass
class Plan:
    name: str
    scale: str
    out: Path  # results/<scale>/<name>
    runs: Path  # runs/<scale>
    cells: List[Cell] = field(default_factory=list)

    def result_path(self, cell: Cell) -> Path:
        return self.out / "cells" / cell.result_name()

    def pending(self) -> List[Cell]:
        return [c for c in self.cells if not self.result_path(c).is_file()]


def make_plan(name: str, scale: str = "cpu", root: Path = Path("results"), runs: Path = Path("runs"),
              tasks: Optional[Sequence[str]] = None, methods: Optional[Sequence[str]] = None,
              seeds: Optional[Sequence[int]] = None) -> Plan:
    if name not in GRIDS:
        msg = f"unknown experiment {name!r}; choose from {EXPERIMENTS}"
        raise ValueError(msg)
    cells = GRIDS[name](tuple(seeds) if seeds else get_scale(scale).experiment["seeds"])
    if tasks:
        cells = [c for c in cells if c.task in set(tasks)]
    if methods:
        cells = [c for c in cells if c.method in set(methods) or c.algo in set(methods)]
    return Plan(name, scale, Path(root) / scale / name, Path(runs) / scale, cells)


def _run_group(plan_dict: dict, cells: List[dict], threads: int) -> List[str]:
    """Worker: train one run (or resume it) and evaluate every cell that uses it."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from ..evaluate import EvalConfig, evaluate

    torch.set_num_threads(max(1, threads))
    plan = Plan(plan_dict["name"], plan_dict["scale"], Path(plan_dict["out"]), Path(plan_dict["runs"]))
    cells = [Cell(**{**c, "train": tuple(map(tuple, c["train"])), "eval": tuple(map(tuple, c["eval"]))}) for c in cells]
    scale = get_scale(plan.scale).experiment
    t0 = time.perf_counter()
    cfg = ensure_trained(cells[0], plan.scale, plan.runs)
    train_s = time.perf_counter() - t0
    done = []
    for cell in cells:
        t1 = time.perf_counter()
        ecfg = replace(EvalConfig(episodes=scale["episodes"], seeds=(cell.seed,), workers=1), **dict(cell.eval))
        res = evaluate(cfg.run_dir, ecfg, progress=False)
        res.update({"cell": asdict(cell), "run_dir": cfg.run_dir, "train_s": train_s,
                    "eval_s": time.perf_counter() - t1, "finished": time.strftime("%Y-%m-%d %H:%M:%S")})
        path = plan.result_path(cell)
        atomic_write_bytes(path, json.dumps(res, indent=1, default=float).encode())
        done.append(str(path))
    return done


def ensure_trained(cell: Cell, scale: str, runs: Path):
    """Train the cell's run unless it is complete (resuming a partial one); its config."""
    from ..algos.registry import ALGOS
    from ..train import TrainConfig, train

    budget = get_scale(scale).experiment
    steps = budget["steps"].get(ALGOS[cell.algo].kind)
    cfg = TrainConfig(task=cell.task, algo=cell.algo, seed=cell.seed, scale=scale, steps=steps,
                      data_preset=budget["data_preset"], run_dir=str(Path(runs) / cell.run_name()),
                      **dict(cell.train)).resolved()
    ckpt = Path(cfg.run_dir) / "checkpoint.pt"
    if not ckpt.is_file() or int(load_checkpoint(ckpt)["step"]) < cfg.steps:
        train(replace(cfg, resume=ckpt.is_file()), progress=False)
    return cfg


def run_plan(plan: Plan, workers: int = 2, threads: int = 1, progress: bool = True) -> None:
    """Run the pending cells, one job per training run, `workers` jobs at a time."""
    groups: Dict[str, List[Cell]] = {}
    for c in plan.pending():
        groups.setdefault(c.run_name(), []).append(c)
    if not groups:
        return
    plan_dict = {"name": plan.name, "scale": plan.scale, "out": str(plan.out), "runs": str(plan.runs)}
    jobs = [[asdict(c) for c in cells] for cells in groups.values()]
    _ensure_data(sorted({c.task for c in plan.pending()}), get_scale(plan.scale).experiment["data_preset"])
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_run_group, plan_dict, job, threads) for job in jobs]
        for i, fut in enumerate(as_completed(futures), 1):
            paths = fut.result()
            if progress:
                print(f"[{i}/{len(futures)}] " + ", ".join(Path(p).relative_to(plan.out / "cells").as_posix()
                                                        for p in paths), flush=True)


def _ensure_data(tasks: Sequence[str], preset: str) -> None:
    from ..data.dataset import dataset_path

    for task in tasks:
        if not dataset_path(task, preset).is_file():
            from ..data.collect import collect

            print(f"collecting the {preset} {task} dataset (once; resumable) ...", flush=True)
            collect(task, preset=preset, workers=2, seed=0)


def run_data(scale: str = "cpu", root: Path = Path("results"), tasks: Optional[Sequence[str]] = None) -> Path:
    """Figure 5 and the dataset statistics beside DSRL's and the paper's."""
    from ..data.dataset import load_dataset
    from ..data.report import write_report
    from ..data.tasks import get_task

    preset = get_scale(scale).experiment["data_preset"]
    out = Path(root) / scale / "data"
    tasks = list(tasks or ALL_TASKS)
    _ensure_data(tasks, preset)
    lines = [f"# data ({preset} preset)", "",
             "Diversity (issue 11): satisfying share within 1.5x of the paper's; reward range covering >= 80 % "
             "of DSRL's; among satisfying episodes abs(Spearman(return, suffix_0)) <= 0.5 and returns spanning "
             ">= 60 % of the whole return range.", "",
             "| task | episodes | transitions | reward range | DSRL reward range | max cost | DSRL max cost "
             "| satisfying | paper (family) | DSRL range covered | safe Spearman | safe return span |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    figures = []
    for task in tasks:
        t = get_task(task)
        ds = load_dataset(task, preset=preset)
        res = write_report(ds, out / task)
        s = res["summary"]
        dsrl = f"{t.dsrl_reward_range[0]:g}-{t.dsrl_reward_range[1]:g}" if t.dsrl_reward_range else "–"
        dsrl_cost = f"{t.dsrl_max_cost:g}" if t.dsrl_max_cost is not None else "–"
        d = res["diversity"]
        cover = "–" if d["dsrl_coverage"] is None else f"{100 * d['dsrl_coverage']:.0f}%"
        lines.append(f"| {task} | {s['episodes']} | {s['transitions']} | {s['reward_min']:.0f}-{s['reward_max']:.0f} "
                     f"| {dsrl} | {s['cost_max']:.0f} | {dsrl_cost} | {100 * s['satisfaction']:.1f}% "
                     f"| {100 * d['paper_satisfaction']:.1f}% | {cover} | {d['safe_spearman']:+.2f} "
                     f"| {d['safe_return_span']:.2f} |")
        figures.append(f"![{task}]({task}/{Path(res['png']).name})")
    lines += [""] + figures
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path
