"""`sdt experiment NAME`: the paper's tables and figures with one resumable runner.

An experiment is a grid of cells (task x method x seed).  A cell trains a run (shared
between experiments: the SDT of `table2` is also the one of `ablation-suffix` and
`alignment`) and evaluates it; its result is written atomically as one JSON file, and a
rerun skips finished cells, so an interrupted grid resumes where it stopped (training
itself resumes from its last checkpoint).  Each training run and the evaluations of the
cells that use it are one job; the jobs run in parallel worker processes of this machine
or, with `--ray [ADDRESS]`, as tasks of a Ray cluster (:mod:`sdt.data.backends`, the same
runner for both: a job computes, the driver writes every result as it arrives, see
docs/cluster.md).  When the grid is done (or with `--report-only`), the experiment's
report is written: markdown tables beside the paper's numbers and PNG plots.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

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


def _run_group(plan_dict: dict, cells: List[dict], threads: int, device: str = "cpu") -> List[dict]:
    """A job: train one run (or resume it) and evaluate every cell that uses it; the
    cells' results, for the driver to write.  Paths arrive absolute: a Ray worker's
    working directory is not the driver's."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if plan_dict.get("data_dir"):
        os.environ["SDT_DATA_DIR"] = plan_dict["data_dir"]
    import torch

    from ..evaluate import EvalConfig, evaluate

    torch.set_num_threads(max(1, threads))
    cells = [Cell(**{**c, "train": tuple(map(tuple, c["train"])), "eval": tuple(map(tuple, c["eval"]))}) for c in cells]
    scale = get_scale(plan_dict["scale"]).experiment
    t0 = time.perf_counter()
    cfg = ensure_trained(cells[0], plan_dict["scale"], Path(plan_dict["runs"]), device=device)
    train_s = time.perf_counter() - t0
    results = []
    for cell in cells:
        t1 = time.perf_counter()
        ecfg = replace(EvalConfig(episodes=scale["episodes"], seeds=(cell.seed,), workers=1), **dict(cell.eval))
        res = evaluate(cfg.run_dir, ecfg, progress=False)
        res.update({"cell": asdict(cell), "train_s": train_s, "eval_s": time.perf_counter() - t1,
                    "finished": time.strftime("%Y-%m-%d %H:%M:%S")})
        results.append(res)
    return results


def ensure_trained(cell: Cell, scale: str, runs: Path, device: str = "cpu"):
    """Train the cell's run unless it is complete (resuming a partial one); its config."""
    from ..algos.registry import ALGOS
    from ..train import TrainConfig, train

    budget = get_scale(scale).experiment
    steps = budget["steps"].get(ALGOS[cell.algo].kind)
    cfg = TrainConfig(task=cell.task, algo=cell.algo, seed=cell.seed, scale=scale, steps=steps,
                      data_preset=budget["data_preset"], run_dir=str(Path(runs) / cell.run_name()),
                      device=device, **dict(cell.train)).resolved()
    ckpt = Path(cfg.run_dir) / "checkpoint.pt"
    if not ckpt.is_file() or int(load_checkpoint(ckpt)["step"]) < cfg.steps:
        train(replace(cfg, resume=ckpt.is_file()), progress=False)
    return cfg


def run_plan(plan: Plan, workers: int = 2, threads: int = 1, progress: bool = True, ray: Optional[str] = None,
             device: str = "cpu") -> None:
    """Run the pending cells, one job per training run.

    ``ray`` None: ``workers`` local processes at a time.  Otherwise each job is a Ray task
    of ``threads`` CPUs (and one GPU when ``device`` is CUDA) on the cluster at ``ray``
    ("" or "local": a new local Ray of ``workers * threads`` CPUs).  The driver writes each
    cell's result atomically as its job returns, so a killed worker or driver loses no
    finished cell; a rerun skips them.  Jobs that failed are reported at the end (after the
    others have finished and been written) with their first error."""
    from ..data.backends import ProcessPool, RayPool

    groups: Dict[str, List[Cell]] = {}
    for c in plan.pending():
        groups.setdefault(c.run_name(), []).append(c)
    if not groups:
        return
    plan_dict = {"scale": plan.scale, "runs": str(Path(plan.runs).resolve())}
    if ray is None:
        pool = ProcessPool(workers)
    else:
        from ..data.dataset import data_dir

        plan_dict["data_dir"] = str(data_dir().resolve())  # the same path on every node (docs/cluster.md)
        gpus = 1 if device.startswith("cuda") else 0
        pool = RayPool(ray, local_cpus=max(1, workers) * max(1, threads), num_cpus=max(1, threads),
                       num_gpus=gpus)
    jobs = [(plan_dict, [asdict(c) for c in cells], threads, device) for cells in groups.values()]
    names = list(groups)
    failed: List[Tuple[str, BaseException]] = []
    t0 = time.perf_counter()
    with pool:
        _ensure_data(sorted({c.task for c in plan.pending()}), get_scale(plan.scale).experiment["data_preset"],
                     ray=ray)
        if progress:
            print(f"{len(jobs)} training runs on {pool.describe()}", flush=True)
        for n, (i, results, err) in enumerate(pool.map(_run_group, jobs), 1):
            if err is not None:
                failed.append((names[i], err))
                if progress:
                    print(f"[{n}/{len(jobs)}] {names[i]} FAILED: {type(err).__name__}: {err}", flush=True)
                continue
            for cell, res in zip(groups[names[i]], results):
                res["run_dir"] = str(Path(plan.runs) / cell.run_name())  # as the user named it
                atomic_write_bytes(plan.result_path(cell), json.dumps(res, indent=1, default=float).encode())
            if progress:
                cells = ", ".join(c.result_name() for c in groups[names[i]])
                print(f"[{n}/{len(jobs)}] {cells} (after {time.perf_counter() - t0:.0f} s)", flush=True)
    if failed:
        name, err = failed[0]
        msg = (f"{len(failed)} of {len(jobs)} training runs failed (the finished cells are saved; a rerun "
               f"resumes), first {name}: {type(err).__name__}: {err}")
        raise RuntimeError(msg) from err


def _ensure_data(tasks: Sequence[str], preset: str, ray: Optional[str] = None) -> None:
    from ..data.dataset import dataset_path

    for task in tasks:
        if not dataset_path(task, preset).is_file():
            from ..data.collect import collect

            print(f"collecting the {preset} {task} dataset (once; resumable) ...", flush=True)
            collect(task, preset=preset, workers=2, seed=0, ray=ray)


def run_data(scale: str = "cpu", root: Path = Path("results"), tasks: Optional[Sequence[str]] = None,
             ray: Optional[str] = None) -> Path:
    """Figure 5 and the dataset statistics beside DSRL's and the paper's."""
    from ..data.dataset import load_dataset
    from ..data.report import coverage_header, coverage_row, write_report
    from ..data.tasks import get_task

    preset = get_scale(scale).experiment["data_preset"]
    out = Path(root) / scale / "data"
    tasks = list(tasks or ALL_TASKS)
    _ensure_data(tasks, preset, ray=ray)
    lines = [f"# data ({preset} preset)", "",
             "Diversity (issue 11): satisfying share within 1.5x of the paper's; reward range covering >= 80 % "
             "of DSRL's; among satisfying episodes abs(Spearman(return, suffix_0)) <= 0.5 and returns spanning "
             ">= 60 % of the whole return range.", "",
             "| task | episodes | transitions | reward range | DSRL reward range | max cost | DSRL max cost "
             "| satisfying | paper (family) | DSRL range covered | safe Spearman | safe return span |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    figures, coverage = [], []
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
        coverage.append(f"| {task} " + coverage_row(res["targets"]))
    lines += ["", "Where the evaluation targets (`sdt.data.relabel.data_targets`) sit in the data, and the "
              "targets the data hold (`sdt.data.relabel.margin_targets`, `--targets margin`):", "",
              *coverage_header("task"), *coverage, ""] + figures
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path
