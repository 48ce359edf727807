"""`sdt train`, `sdt eval`, `sdt align` and `sdt demo` (registered by sdt.cli)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Optional, Sequence

from .data import atomic_write_bytes
from .train import ALGOS, TrainConfig


def _parse_list(text: Optional[str], kind=float):
    return None if text is None else [kind(x) for x in text.split(",") if x.strip()]


# ---------------------------------------------------------------------------- train


def _field_comments(cls) -> dict:
    """`name: type = default  # comment` lines of a dataclass: the comments are the help."""
    import inspect
    import re

    out = {}
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+): [^=]+=.*#\s*(.+)$", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def add_train_args(p: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field (`task` is positional), documented by its comment."""
    helps = _field_comments(TrainConfig)
    p.add_argument("task", help=helps.get("task"))
    for f in dataclasses.fields(TrainConfig):
        if f.name == "task":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action="store_true", default=f.default, help=helps.get(f.name))
        else:
            kind = {"int": int, "float": float, "Optional[int]": int, "Optional[float]": float}.get(str(f.type), str)
            choices = sorted(ALGOS) if f.name == "algo" else None
            p.add_argument(flag, type=kind, default=f.default, choices=choices, help=helps.get(f.name))


def cmd_train(args) -> int:
    from .train import train

    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in vars(args).items() if k in fields})
    run = train(cfg, progress=not args.quiet)
    print(f"trained {cfg.algo} on {cfg.task}: {run}")
    return 0


# ---------------------------------------------------------------------------- eval


def add_eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run directory or checkpoint file")
    p.add_argument("--episodes", type=int, default=20, help="episodes per seed (default 20)")
    p.add_argument("--seeds", default="0,1,2", help="rollout seeds (default 0,1,2)")
    p.add_argument("--workers", type=int, default=2, help="env worker processes (default 2)")
    p.add_argument("--schedule", default="fixed", choices=("fixed", "linear", "mean", "max"),
                   help="target suffix schedule (default fixed)")
    p.add_argument("--targets", default="data", choices=("data", "paper"),
                   help="default targets: the training data's best safe episodes (data) or paper Appendix A")
    p.add_argument("--target-return", type=float, default=None, help="overrides --targets")
    p.add_argument("--target-suffix", type=float, default=None, help="overrides --targets")
    p.add_argument("--target-cost", type=float, default=0.0, help="for cost-conditioned baselines (default 0)")
    p.add_argument("--mean", action="store_true",
                   help="take the policy's mean action (OSRL's evaluation) instead of sampling it (Algorithm 1)")
    p.add_argument("--json", default=None, help="write results here (default RUN/eval-SCHEDULE.json)")


def eval_config(args):
    from .evaluate import EvalConfig

    return EvalConfig(episodes=args.episodes, seeds=tuple(_parse_list(args.seeds, int)), workers=args.workers,
                      target_return=args.target_return, target_suffix=args.target_suffix, targets=args.targets,
                      schedule=args.schedule,
                      target_cost=args.target_cost, sample=not args.mean)


def cmd_eval(args) -> int:
    from .evaluate import evaluate, format_table

    res = evaluate(args.run, eval_config(args))
    run = Path(args.run)
    out = Path(args.json) if args.json else (run if run.is_dir() else run.parent) / f"eval-{args.schedule}.json"
    atomic_write_bytes(out, json.dumps(res, indent=2).encode())
    print(format_table([{"name": f"{res['algo']} ({res['task']})", "summary": res["summary"]}]))
    print(f"monitor share of a rollout step: {100 * res['summary']['monitor_share']:.2f}%   results: {out}")
    return 0


# ---------------------------------------------------------------------------- alignment


def cmd_align(args) -> int:
    from .alignment import alignment_sweep

    res = alignment_sweep(args.run, suffixes=_parse_list(args.suffixes), returns=_parse_list(args.returns),
                          episodes=args.episodes, seeds=tuple(_parse_list(args.seeds, int)), workers=args.workers,
                          out=args.out)
    print(f"wrote {res['png']} and {res['json']}")
    return 0


# ---------------------------------------------------------------------------- demo


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(task=args.task, out=Path(args.out), episodes=args.episodes, seeds=_parse_list(args.seeds, int),
                    steps=args.steps, workers=args.workers, fresh=args.fresh)


def cmd_experiment(args) -> int:
    from . import experiments as ex

    kw = dict(root=Path(args.results), runs=Path(args.runs))
    tasks = _parse_list(args.tasks, str)
    if args.name == "alignment":
        print(f"wrote {ex.run_alignment(args.scale, tasks=tasks, episodes=args.episodes or 5, **kw)}")
        return 0
    if args.name == "data":
        print(f"wrote {ex.run_data(args.scale, root=kw['root'], tasks=tasks)}")
        return 0
    plan = ex.make_plan(args.name, args.scale, tasks=tasks, methods=_parse_list(args.methods, str),
                        seeds=_parse_list(args.seeds, int), **kw)
    pending = plan.pending()
    print(f"{args.name} ({args.scale}): {len(plan.cells)} cells, {len(plan.cells) - len(pending)} done, "
          f"{len(pending)} to run -> {plan.out}", flush=True)
    if not args.report_only:
        ex.run_plan(plan, workers=args.workers, threads=args.threads)
    print(f"wrote {ex.report(plan)}")
    return 0


def register(sub, add) -> None:
    """Add the model subcommands to the `sdt` parser (`add` is sdt.cli._add)."""
    p = add(sub, "train", cmd_train, "train SDT or a baseline on an offline dataset")
    add_train_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add(sub, "eval", cmd_eval, "evaluate a trained policy in the environment (Algorithm 1)")
    add_eval_args(p)
    p = add(sub, "align", cmd_align, "alignment sweep: target suffix/return against achieved (Figure 3)")
    p.add_argument("run")
    p.add_argument("--suffixes", default=None, help="target suffixes (default: around the task's target)")
    p.add_argument("--returns", default=None, help="target returns (default: 3 levels of the safe range)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", default="0")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=None, help="output directory (default RUN/alignment)")
    from .experiments import EXPERIMENTS

    p = add(sub, "experiment", cmd_experiment, "run one of the paper's experiments (resumable grid) and report it")
    p.add_argument("name", choices=EXPERIMENTS)
    p.add_argument("--scale", default="cpu", choices=("cpu", "paper"), help="budget preset (paper: for a GPU)")
    p.add_argument("--workers", type=int, default=2, help="cells trained in parallel (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    p.add_argument("--tasks", default=None, help="comma-separated subset of tasks")
    p.add_argument("--methods", default=None, help="comma-separated subset of methods")
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--episodes", type=int, default=None, help="alignment: episodes per grid point")
    p.add_argument("--results", default="results", help="results root (default results/)")
    p.add_argument("--runs", default="runs", help="training runs root (default runs/)")
    p.add_argument("--report-only", action="store_true", help="only rebuild the report from finished cells")
    p = add(sub, "demo", cmd_demo, "the main job: data, SDT and BC-safe on one task, in minutes on a CPU")
    p.add_argument("--task", default="BallRun")
    p.add_argument("--out", default="runs/demo", help="run directory root (default runs/demo)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per seed (default 20)")
    p.add_argument("--seeds", default="0,1,2", help="evaluation seeds (default 0,1,2)")
    p.add_argument("--steps", type=int, default=None, help="SDT gradient steps (default: the cpu preset's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--fresh", action="store_true", help="retrain even if the demo's runs exist")
