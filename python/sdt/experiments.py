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
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .data import atomic_write_bytes
from .paper import PAPER_TABLE3, PAPER_TABLE4, TASK_FAMILIES

RUN_TASKS = ("AntRun", "BallRun", "DroneRun")
CIRCLE_TASKS = ("BallCircle", "CarCircle", "DroneCircle")
REACH_TASKS = ("BallReach", "CarReach", "DroneReach")
ALL_TASKS = RUN_TASKS + CIRCLE_TASKS + REACH_TASKS
COST_FREE = ("sdt", "rvs-rrho", "bc-safe")  # methods that do not need a cost (Reach)
TABLE2_METHODS = ("sdt", "rvs-rrho", "cdt", "rvs-rc", "bc-safe", "bcq-lag", "bear-lag", "cpq", "coptidice")

# Per-scale budgets of the experiments (training budgets come from sdt.train.SCALES).
# `steps` (per model kind) overrides sdt.train.SCALES so that the whole cpu grid runs on
# 2 cores in a bounded time (docs/results.md states it).
SCALES = {
    "cpu": dict(seeds=(0, 1, 2), episodes=10, data_preset="default",
                steps={"transformer": 6000, "mlp": 4000, "agent": 6000}),
    "paper": dict(seeds=(0, 1, 2), episodes=20, data_preset="default", steps={}),
    "smoke": dict(seeds=(0,), episodes=1, data_preset="smoke", steps={}),  # tests of the runner
}


@dataclass(frozen=True)
class Cell:
    """One (task, method, seed) of an experiment: a training run and an evaluation."""

    task: str
    method: str  # label in the tables, e.g. "sdt" or "sdt (linear)"
    seed: int
    algo: str
    train: Tuple[Tuple[str, object], ...] = ()  # TrainConfig overrides
    eval: Tuple[Tuple[str, object], ...] = ()  # EvalConfig overrides

    def run_name(self) -> str:
        extra = "".join(f"-{k}{v}" for k, v in self.train)
        return f"{self.task}/{self.algo}{extra}/seed{self.seed}"

    def result_name(self) -> str:
        return f"{self.task}/{self.method.replace(' ', '_')}/seed{self.seed}.json"


# ---------------------------------------------------------------------------- grids


def _cells(tasks, methods, seeds, algo_of=lambda m: m, train=lambda m, t: (), evaluation=lambda m, t: ()):
    return [Cell(t, m, s, algo_of(m), tuple(train(m, t)), tuple(evaluation(m, t))) for t in tasks for m in methods
            for s in seeds]


def grid_table2(seeds):
    non_reach = [t for t in ALL_TASKS if t not in REACH_TASKS]
    return _cells(non_reach, TABLE2_METHODS, seeds) + _cells(REACH_TASKS, COST_FREE, seeds)


def grid_table2_mean(seeds):
    """table2's runs evaluated with the policy's mean action (OSRL's evaluation) instead of
    a sampled one (Algorithm 1): the same training runs, evaluation only."""
    return [replace(c, eval=(("sample", False),)) for c in grid_table2(seeds)]


def grid_ablation_tokens(seeds):
    return _cells(RUN_TASKS + CIRCLE_TASKS, ("sdt", "sdt-no-prefix", "sdt-no-suffix", "sdt-no-both"), seeds)


def grid_ablation_suffix(seeds):
    schedules = ("fixed", "linear", "mean", "max")
    return _cells(RUN_TASKS + CIRCLE_TASKS, [f"sdt ({s})" for s in schedules], seeds, algo_of=lambda m: "sdt",
                  evaluation=lambda m, t: [("schedule", m.split("(")[1].rstrip(")"))])


def grid_dt_reward_prefix(seeds):
    """Paper Appendix C (there on D4RL MuJoCo, which cannot be fetched here): DT with and
    without a reward-prefix token, on our tasks."""
    return _cells(RUN_TASKS + CIRCLE_TASKS, ("dt", "dt-reward-prefix"), seeds)


PREDICATE_SCALES = ((1, 1), (1, 10), (1, 100), (10, 1), (100, 1))


def grid_predicate_scaling(seeds):
    methods = [f"sdt (ab={a}, av={v})" for a, v in PREDICATE_SCALES]

    def train(m, t):
        a, v = PREDICATE_SCALES[methods.index(m)]
        return [] if (a, v) == (1, 1) else [("alpha_b", float(a)), ("alpha_v", float(v))]

    return _cells(RUN_TASKS, methods, seeds, algo_of=lambda m: "sdt", train=train)


GRIDS: Dict[str, Callable] = {
    "table2": grid_table2,
    "table2-mean": grid_table2_mean,
    "ablation-tokens": grid_ablation_tokens,
    "ablation-suffix": grid_ablation_suffix,
    "predicate-scaling": grid_predicate_scaling,
    "dt-reward-prefix": grid_dt_reward_prefix,
}
EXPERIMENTS = tuple(GRIDS) + ("alignment", "data")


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
    if scale not in SCALES:
        msg = f"unknown scale {scale!r}; choose from {sorted(SCALES)}"
        raise ValueError(msg)
    cells = GRIDS[name](tuple(seeds) if seeds else SCALES[scale]["seeds"])
    if tasks:
        cells = [c for c in cells if c.task in set(tasks)]
    if methods:
        cells = [c for c in cells if c.method in set(methods) or c.algo in set(methods)]
    return Plan(name, scale, Path(root) / scale / name, Path(runs) / scale, cells)


def _run_group(plan_dict: dict, cells: List[dict], threads: int) -> List[str]:
    """Worker: train one run (or resume it) and evaluate every cell that uses it."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from .evaluate import EvalConfig, evaluate

    torch.set_num_threads(max(1, threads))
    plan = Plan(plan_dict["name"], plan_dict["scale"], Path(plan_dict["out"]), Path(plan_dict["runs"]))
    cells = [Cell(**{**c, "train": tuple(map(tuple, c["train"])), "eval": tuple(map(tuple, c["eval"]))}) for c in cells]
    scale = SCALES[plan.scale]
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
    from .train import TrainConfig, load_checkpoint, train

    from .train import ALGOS

    steps = SCALES[scale]["steps"].get(ALGOS[cell.algo].kind)
    cfg = TrainConfig(task=cell.task, algo=cell.algo, seed=cell.seed, scale=scale, steps=steps,
                      data_preset=SCALES[scale]["data_preset"], run_dir=str(Path(runs) / cell.run_name()),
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
    _ensure_data(sorted({c.task for c in plan.pending()}), SCALES[plan.scale]["data_preset"])
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_run_group, plan_dict, job, threads) for job in jobs]
        for i, fut in enumerate(as_completed(futures), 1):
            paths = fut.result()
            if progress:
                print(f"[{i}/{len(futures)}] " + ", ".join(Path(p).relative_to(plan.out / "cells").as_posix()
                                                        for p in paths), flush=True)


def _ensure_data(tasks: Sequence[str], preset: str) -> None:
    from .data import dataset_path

    for task in tasks:
        if not dataset_path(task, preset).is_file():
            from .collect import collect

            print(f"collecting the {preset} {task} dataset (once; resumable) ...", flush=True)
            collect(task, preset=preset, workers=2, seed=0)


# ---------------------------------------------------------------------------- results


def load_results(plan: Plan) -> List[dict]:
    out = []
    for c in plan.cells:
        p = plan.result_path(c)
        if p.is_file():
            out.append(json.loads(p.read_text()))
    return out


def aggregate(results: List[dict]) -> Dict[Tuple[str, str], dict]:
    """(task, method) -> mean and std over seeds x episodes of reward, cost and rate."""
    by: Dict[Tuple[str, str], List[dict]] = {}
    for r in results:
        by.setdefault((r["cell"]["task"], r["cell"]["method"]), []).extend(r["episodes"])
    return {k: _stats(v) for k, v in by.items()}


def _stats(episodes: List[dict]) -> dict:
    seeds = sorted({e["seed"] for e in episodes})
    out = {"episodes": len(episodes), "seeds": len(seeds)}
    for key, name in (("normalized_return", "reward"), ("cost", "cost"), ("satisfied", "rate")):
        v = np.array([float(e[key]) for e in episodes])
        out[name] = float(v.mean())
        out[f"{name}_std"] = float(v.std())
    return out


def family_average(stats: Dict[Tuple[str, str], dict], family: str) -> Dict[str, dict]:
    """Paper Table 2: per method, the mean over the family's tasks it was run on (std over
    tasks; ``tasks`` lists them)."""
    tasks = TASK_FAMILIES[family]
    methods = sorted({m for (t, m) in stats if t in tasks})
    out = {}
    for m in methods:
        done = [t for t in tasks if (t, m) in stats]
        rows = [stats[(t, m)] for t in done]
        if not rows:
            continue
        out[m] = {k: float(np.mean([r[k] for r in rows])) for k in ("reward", "cost", "rate")}
        out[m].update({f"{k}_std": float(np.std([r[k] for r in rows])) for k in ("reward", "cost", "rate")})
        out[m]["tasks"] = done
    return out


def mark_safe(rows: Dict[str, dict]) -> Tuple[set, Optional[str]]:
    """Paper convention: methods whose rate beats BC-safe's are safe; the best safe agent
    has the highest reward among them.  Where BC-safe is already perfect (rate 1), nothing
    can beat it, so a rate of 1 ties as safe."""
    bc = rows.get("bc-safe")
    if bc is None:
        return set(), None
    safe = {m for m, r in rows.items() if m != "bc-safe" and (r["rate"] > bc["rate"] or r["rate"] >= 1.0)}
    best = max(safe, key=lambda m: rows[m]["reward"]) if safe else None
    return safe, best


def _cell_text(r: dict) -> str:
    return f"{r['reward']:.2f} ± {r['reward_std']:.2f} | {r['cost']:.2f} ± {r['cost_std']:.2f} | {r['rate']:.2f} ± {r['rate_std']:.2f}"


def _paper_text(task: str, method: str) -> str:
    p = PAPER_TABLE4.get(task, {}).get(method)
    return "–" if p is None else f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.2f}"


def table_markdown(rows: Dict[str, dict], title: str, paper: Callable[[str], str]) -> str:
    safe, best = mark_safe(rows)
    lines = [f"#### {title}", "",
             "| method | reward | cost | rate | safe | paper (reward / cost / rate) |", "|---|---|---|---|---|---|"]
    for m, r in rows.items():
        name = f"**{m}**" if m == best else m
        flag = "safe" if m in safe else ("(reference)" if m == "bc-safe" else "")
        lines.append(f"| {name} | {_cell_text(r)} | {flag} | {paper(m)} |")
    return "\n".join(lines)


def report(plan: Plan) -> Path:
    """Write report.md (+ PNGs) for the finished cells of an experiment."""
    results = load_results(plan)
    stats = aggregate(results)
    plan.out.mkdir(parents=True, exist_ok=True)
    done, total = len(results), len(plan.cells)
    lines = [f"# {plan.name} ({plan.scale} scale)", "",
             f"{done} of {total} cells finished; mean ± std over seeds x episodes "
             f"({SCALES[plan.scale]['episodes']} episodes per seed). Reward is normalized by the dataset's "
             "satisfying episodes; cost is the cumulative relabeled cost; rate is the share of episodes "
             "whose robustness is positive.", ""]
    order = [m for m in dict.fromkeys(c.method for c in plan.cells)]
    for family, tasks in TASK_FAMILIES.items():
        fam_rows = family_average(stats, family)
        if fam_rows:
            fam_rows = {m: fam_rows[m] for m in order if m in fam_rows}
            ran = [t for t in tasks if any(t in r["tasks"] for r in fam_rows.values())]
            lines += [table_markdown(fam_rows, f"{family} average ({', '.join(ran)}: {len(ran)} of {len(tasks)} tasks)",
                                     lambda m, ts=tuple(ran): _paper_family(ts, m)), ""]
    lines += ["## Per task", ""]
    for task in ALL_TASKS:
        rows = {m: stats[(task, m)] for m in order if (task, m) in stats}
        if rows:
            lines += [table_markdown(rows, task, lambda m, t=task: _paper_text(t, m)), ""]
    if plan.name == "predicate-scaling":
        lines += ["## Table 3 (Run tasks)", "", predicate_scaling_table(plan), ""]
    png = _bar_plot(stats, order, plan.out / "summary.png", plan.name)
    if png:
        lines += [f"![{plan.name}](summary.png)", ""]
    path = plan.out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def _paper_family(tasks: Sequence[str], method: str) -> str:
    """The paper's numbers averaged over the same tasks as ours."""
    vals = [PAPER_TABLE4[t][method] for t in tasks if method in PAPER_TABLE4.get(t, {})]
    if not vals:
        return "–"
    m = np.mean(vals, axis=0)
    return f"{m[0]:.2f} / {m[1]:.2f} / {m[2]:.2f}"


def _bar_plot(stats, order, path: Path, title: str) -> Optional[Path]:
    if not stats:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in order if any(k[1] == m for k in stats)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, key in zip(axes, ("reward", "cost", "rate")):
        means = [np.mean([v[key] for (t, m), v in stats.items() if m == meth]) for meth in methods]
        ax.bar(range(len(methods)), means)
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels(methods, rotation=45, ha="right", fontsize=8)
        ax.set_title(f"{key} (mean over tasks)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def predicate_scaling_table(plan: Plan) -> str:
    stats = aggregate(load_results(plan))
    lines = ["| method | reward | rate | paper reward | paper rate |", "|---|---|---|---|---|"]
    for a, v in PREDICATE_SCALES:
        m = f"sdt (ab={a}, av={v})"
        rows = [stats[(t, m)] for t in RUN_TASKS if (t, m) in stats]
        if rows:
            p = PAPER_TABLE3[(a, v)]
            lines.append(f"| SDT(alpha_b={a}, alpha_v={v}) | {np.mean([r['reward'] for r in rows]):.2f} | "
                         f"{np.mean([r['rate'] for r in rows]):.2f} | {p[0]:.2f} | {p[1]:.2f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- alignment, data


def run_alignment(scale: str = "cpu", root: Path = Path("results"), runs: Path = Path("runs"),
                  tasks: Optional[Sequence[str]] = None, episodes: int = 5) -> Path:
    """Figure 3: SDT and RvS-Rrho (table2's seed-0 runs) over target suffix x return."""
    from .alignment import alignment_sweep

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


def run_data(scale: str = "cpu", root: Path = Path("results"), tasks: Optional[Sequence[str]] = None) -> Path:
    """Figure 5 and the dataset statistics beside DSRL's and the paper's."""
    from .data import load_dataset
    from .paper import PAPER_DATA_SATISFACTION
    from .report import write_report
    from .tasks import get_task

    preset = SCALES[scale]["data_preset"]
    out = Path(root) / scale / "data"
    tasks = list(tasks or ALL_TASKS)
    _ensure_data(tasks, preset)
    lines = [f"# data ({preset} preset)", "",
             "| task | episodes | transitions | reward range | DSRL reward range | max cost | DSRL max cost "
             "| satisfying | paper (family) |", "|---|---|---|---|---|---|---|---|---|"]
    figures = []
    for task in tasks:
        t = get_task(task)
        ds = load_dataset(task, preset=preset)
        res = write_report(ds, out / task)
        s = res["summary"]
        fam = next(f for f, ts in TASK_FAMILIES.items() if task in ts)
        dsrl = f"{t.dsrl_reward_range[0]:g}-{t.dsrl_reward_range[1]:g}" if t.dsrl_reward_range else "–"
        dsrl_cost = f"{t.dsrl_max_cost:g}" if t.dsrl_max_cost is not None else "–"
        lines.append(f"| {task} | {s['episodes']} | {s['transitions']} | {s['reward_min']:.0f}-{s['reward_max']:.0f} "
                     f"| {dsrl} | {s['cost_max']:.0f} | {dsrl_cost} | {100 * s['satisfaction']:.1f}% "
                     f"| {100 * PAPER_DATA_SATISFACTION[fam]:.1f}% |")
        figures.append(f"![{task}]({task}/{Path(res['png']).name})")
    lines += [""] + figures
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path
