"""The ``sdt`` command: every subcommand, its arguments derived from a config dataclass.

    sdt collect TASK [--preset small|default|tiny] [--workers N] [--seed S] [--ray [ADDRESS]]
    sdt relabel TASK [--preset P | --path FILE] [--spec TEXT] [--rule paper|exact]
    sdt data-report TASK [--preset P | --path FILE] [--out DIR]
    sdt train TASK [--algo NAME] ...          (every field of sdt.train.TrainConfig)
    sdt eval RUN [--episodes N] ...           (every field of sdt.evaluate.EvalConfig)
    sdt align RUN | sdt experiment NAME [--ray [ADDRESS]] | sdt demo

Each subcommand is a dataclass of arguments (fields declared with
:func:`sdt.config.arg`) and a ``cmd_*`` function; :func:`add_dataclass_args` builds the
parser from ``dataclasses.fields``.  A user error ends with one line on stderr and exit
status 2, from :func:`main` only: :class:`sdt.errors.UserError` (bad datasets,
checkpoints, runs), ``OSError`` (missing or unwritable files), a bad specification, and
the ``ValueError``/``KeyError`` the library raises for unknown names and bad values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple

from .config import arg
from .experiments.grids import EXPERIMENTS

# ---------------------------------------------------------------------------- from dataclasses


def _parse_tuple(kind):
    def parse(text: str):
        try:
            return tuple(kind(x) for x in text.split(",") if x.strip())
        except ValueError:
            msg = f"expected comma-separated {kind.__name__} values, got {text!r}"
            raise argparse.ArgumentTypeError(msg) from None

    parse.__name__ = f"{kind.__name__} list"
    return parse


def add_dataclass_args(p: argparse.ArgumentParser, cls, skip=()) -> None:
    """One argument per field of ``cls``: positional or ``--field-name``, typed by its
    annotation (``Optional[X]`` as X, ``Tuple[X, ...]`` as comma-separated X), helped by
    its metadata."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        meta, kind = f.metadata, hints[f.name]
        kw = {"help": meta.get("help", "")}
        args = typing.get_args(kind)
        if typing.get_origin(kind) is typing.Union:  # Optional[X]
            kind = next(a for a in args if a is not type(None))
            args = typing.get_args(kind)
        if meta.get("positional"):
            p.add_argument(f.name, type=kind, choices=meta.get("choices"), **kw)
            continue
        for key in ("nargs", "const", "metavar"):  # e.g. an optional value: --ray [ADDRESS]
            if key in meta:
                kw[key] = meta[key]
        flag = meta.get("flag", "--" + f.name.replace("_", "-"))
        if kind is bool:
            p.add_argument(flag, dest=f.name, action=meta.get("action", "store_true"), default=f.default, **kw)
            continue
        if typing.get_origin(kind) in (tuple, Tuple):
            kind = _parse_tuple(args[0])
        elif "choices" in meta:
            kw["choices"] = meta["choices"]
        if f.default is not None and "(default" not in kw["help"]:
            shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
            kw["help"] += f" (default {shown})"
        p.add_argument(flag, dest=f.name, type=kind, default=f.default, **kw)


def from_args(cls, args: argparse.Namespace):
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(args).items() if k in names})


# ---------------------------------------------------------------------------- data commands

_DATA_DIR = "data directory (default: $SDT_DATA_DIR or ~/.cache/sdt)"
_RAY = dict(nargs="?", const="", metavar="ADDRESS")  # --ray alone: a local Ray; --ray HOST:PORT: a cluster
_RULES = ("paper", "exact")


@dataclass
class CollectArgs:
    task: str = arg("BallRun", "task name, e.g. BallRun", positional=True)
    preset: str = arg("small", "small (quick, tests and demo), default, or tiny")
    workers: int = arg(max(1, min(2, os.cpu_count() or 1)), "worker processes (default: min(2, cores))")
    seed: int = arg(0, "collection seed")
    out: Optional[str] = arg(None, "output file (default <data-dir>/<Task>-<preset>.hdf5)")
    ppo_fraction: Optional[float] = arg(None, "a variant of the preset with this share of episodes from the PPO "
                                              "policies, the other families' shares scaled to make room (a data "
                                              "ablation; default file <Task>-<preset>-ppo<F>.hdf5)")
    no_thin: bool = arg(False, "a variant of the preset that keeps every collected episode (no density thinning; "
                               "a data ablation; default file <Task>-<preset>-unthinned.hdf5)")
    keep_shards: bool = arg(False, "keep the per-chunk shards after merging")
    quiet: bool = arg(False, "no progress bar")
    data_dir: Optional[str] = arg(None, _DATA_DIR)
    ray: Optional[str] = arg(None, "run the chunks as Ray tasks: on the cluster at ADDRESS (host:port of its head, "
                                   "or auto), or on a local Ray of --workers CPUs; the same data (docs/cluster.md)",
                             **_RAY)


@dataclass
class DatasetArgs:
    """A dataset and its relabeling rule (relabel, data-report)."""

    task: str = arg("BallRun", "task name, e.g. BallRun", positional=True)
    preset: str = arg("default", "dataset preset")
    path: Optional[str] = arg(None, "dataset file instead of <data-dir>/<Task>-<preset>.hdf5 (also a DSRL file)")
    rule: str = arg("paper", "relabeled-cost rule", choices=_RULES)
    no_cache: bool = arg(False, "neither read nor write the relabel cache")
    data_dir: Optional[str] = arg(None, _DATA_DIR)


@dataclass
class RelabelArgs(DatasetArgs):
    spec: Optional[str] = arg(None, "STL spec (default: the task's)")


@dataclass
class DataReportArgs(DatasetArgs):
    out: Optional[str] = arg(None, "output directory (default <data-dir>/reports)")


def _load(a):
    from .data.dataset import load_dataset

    return load_dataset(a.task, preset=a.preset, path=a.path)


def with_ppo_fraction(preset, fraction: float):
    """``preset`` with ``fraction`` of its episodes from the PPO policies: the knobs
    family's share and the rest (bursts, plain scripted) scaled by the same factor."""
    if not 0.0 <= fraction <= 1.0:
        msg = f"--ppo-fraction must be in [0, 1], got {fraction:g}"
        raise ValueError(msg)
    scale = (1.0 - fraction) / (1.0 - preset.ppo_fraction) if preset.ppo_fraction < 1.0 else 0.0
    return dataclasses.replace(preset, name=f"{preset.name}-ppo{fraction:g}", ppo_fraction=fraction,
                               knobs_fraction=preset.knobs_fraction * scale)


def without_thinning(preset):
    """``preset`` keeping every episode it collects (no density thinning)."""
    return dataclasses.replace(preset, name=f"{preset.name}-unthinned", keep=None)


def cmd_collect(a: CollectArgs) -> int:
    from .data.collect import collect, get_preset

    preset = get_preset(a.task, a.preset)
    if a.ppo_fraction is not None:
        preset = with_ppo_fraction(preset, a.ppo_fraction)
    if a.no_thin:
        preset = without_thinning(preset)
    res = collect(a.task, preset, seed=a.seed, workers=a.workers, out=a.out, progress=not a.quiet,
                  keep_shards=a.keep_shards, ray=a.ray)
    thr = res.manifest.get("throughput", {})
    print(f"wrote {res.path}: {res.episodes_kept} episodes ({res.episodes_collected} collected), "
          f"{res.transitions} transitions")
    print(f"this run: {res.chunks_run}/{res.chunks_total} chunks, {res.env_steps} env steps in "
          f"{res.wall_seconds:.1f} s = {res.steps_per_second:.0f} steps/s with {a.workers} worker(s) "
          f"({res.worker_steps_per_second:.0f} steps/s per worker); "
          f"whole collection: {thr.get('steps_per_second')} steps/s")
    return 0


def cmd_relabel(a: RelabelArgs) -> int:
    import time

    from .data.relabel import relabel

    t0 = time.perf_counter()
    ds = _load(a)
    load_s = time.perf_counter() - t0
    rel = relabel(ds, spec=a.spec, cost_rule=a.rule, cache=not a.no_cache)
    out = {
        "task": rel.task, "episodes": int(rel.satisfied.size), "transitions": int(rel.prefix.size),
        "spec": rel.spec, "cost_rule": rel.cost_rule, "satisfaction": round(rel.satisfaction, 4),
        "reward_range_satisfying": [rel.reward_min, rel.reward_max],
        "episodes_with_relabeled_cost_0": int((rel.episode_cost == 0).sum()),
        "from_cache": rel.from_cache, "key": rel.key,
        "timings_s": {"load": round(load_s, 4), **{k: round(v, 4) for k, v in rel.timings.items()}},
    }
    print(json.dumps(out, indent=1))
    return 0


def cmd_data_report(a: DataReportArgs) -> int:
    from .data.dataset import data_dir
    from .data.report import write_report

    res = write_report(_load(a), a.out or data_dir() / "reports", cost_rule=a.rule, cache=not a.no_cache)
    print(res["text"])
    print(f"wrote {res['png']} and {res['markdown']}")
    return 0


# ---------------------------------------------------------------------------- model commands


@dataclass
class TrainArgs:
    quiet: bool = arg(False, "no progress bar")


def cmd_train(a) -> int:
    from .evaluate import periodic_eval
    from .train import TrainConfig, train

    cfg = from_args(TrainConfig, a)
    run = train(cfg, progress=not a.quiet, eval_callback=periodic_eval(cfg.eval_episodes))
    print(f"trained {cfg.algo} on {cfg.task}: {run}")
    return 0


@dataclass
class EvalArgs:
    run: str = arg("", "run directory or checkpoint file", positional=True)
    json: Optional[str] = arg(None, "write results here (default RUN/eval-SCHEDULE.json)")
    traces: Optional[str] = arg(None, "also write every episode's signals (what the monitor saw) to this .npz: "
                                "signals (the episodes' rows, concatenated), lengths, seed, episode, robustness, "
                                "names, task")


def cmd_eval(a) -> int:
    from .evaluate import EvalConfig, evaluate, format_table, save_traces
    from .io import atomic_write_bytes

    res = evaluate(a.run, from_args(EvalConfig, a), traces=bool(a.traces))
    run = Path(a.run)
    out = Path(a.json) if a.json else (run if run.is_dir() else run.parent) / f"eval-{a.schedule}.json"
    if a.traces:
        save_traces(a.traces, res)
        del res["traces"]
    atomic_write_bytes(out, json.dumps(res, indent=2).encode())
    print(format_table([{"name": f"{res['algo']} ({res['task']})", "summary": res["summary"]}]))
    print(f"monitor share of a rollout step: {100 * res['summary']['monitor_share']:.2f}%   results: {out}")
    return 0


@dataclass
class AlignArgs:
    run: str = arg("", "run directory or checkpoint file", positional=True)
    suffixes: Optional[Tuple[float, ...]] = arg(None, "target suffixes (default: around the task's target)")
    returns: Optional[Tuple[float, ...]] = arg(None, "target returns (default: 3 levels of the safe range)")
    episodes: int = arg(10, "episodes per grid point")
    seeds: Tuple[int, ...] = arg((0,), "rollout seeds")
    workers: int = arg(2, "env worker processes")
    out: Optional[str] = arg(None, "output directory (default RUN/alignment)")


def cmd_align(a: AlignArgs) -> int:
    from .experiments.alignment import alignment_sweep, grid_table

    res = alignment_sweep(a.run, suffixes=a.suffixes, returns=a.returns, episodes=a.episodes, seeds=a.seeds,
                          workers=a.workers, out=a.out)
    print(f"{res['algo']} on {res['task']}: rate / achieved return / achieved robustness\n{grid_table(res)}")
    print(f"wrote {res['png']} and {res['json']}")
    return 0


@dataclass
class ExperimentArgs:
    name: str = arg("table2", "the experiment", positional=True, choices=EXPERIMENTS)
    scale: str = arg("cpu", "budget preset (paper: for a GPU)", choices=("cpu", "paper", "smoke"))
    workers: int = arg(2, "cells trained in parallel")
    threads: int = arg(1, "torch threads per worker")
    tasks: Optional[Tuple[str, ...]] = arg(None, "comma-separated subset of tasks")
    methods: Optional[Tuple[str, ...]] = arg(None, "comma-separated subset of methods")
    seeds: Optional[Tuple[int, ...]] = arg(None, "comma-separated seeds (default 0,1,2)")
    episodes: Optional[int] = arg(None, "alignment: episodes per grid point")
    results: str = arg("results", "results root")
    runs: str = arg("runs", "training runs root")
    report_only: bool = arg(False, "only rebuild the report from finished cells")
    ray: Optional[str] = arg(None, "run each training run as a Ray task: on the cluster at ADDRESS (host:port of "
                                   "its head, or auto), or on a local Ray of --workers x --threads CPUs "
                                   "(docs/cluster.md)", **_RAY)
    device: str = arg("cpu", "where the cells train: cpu, or cuda (a Ray task then asks for one GPU)")


def cmd_experiment(a: ExperimentArgs) -> int:
    from .experiments import alignment, report, runner

    kw = dict(root=Path(a.results), runs=Path(a.runs))
    if a.name == "alignment" and a.ray is not None:
        msg = "--ray: the alignment experiment runs on this machine only"
        raise ValueError(msg)
    if a.name == "alignment":
        print(f"wrote {alignment.run_alignment(a.scale, tasks=a.tasks, episodes=a.episodes or 5, **kw)}")
        return 0
    if a.name == "data":
        print(f"wrote {runner.run_data(a.scale, root=kw['root'], tasks=a.tasks, ray=a.ray)}")
        return 0
    plan = runner.make_plan(a.name, a.scale, tasks=a.tasks, methods=a.methods, seeds=a.seeds, **kw)
    pending = plan.pending()
    print(f"{a.name} ({a.scale}): {len(plan.cells)} cells, {len(plan.cells) - len(pending)} done, "
          f"{len(pending)} to run -> {plan.out}", flush=True)
    if not a.report_only:
        runner.run_plan(plan, workers=a.workers, threads=a.threads, ray=a.ray, device=a.device)
    # The report covers every finished cell of the experiment, not only this run's
    # --tasks/--methods: filling in one cell must not drop the others from the table.
    whole = runner.make_plan(a.name, a.scale, seeds=a.seeds, **kw)
    print(f"wrote {report.report(whole)}")
    return 0


@dataclass
class DemoArgs:
    task: str = arg("BallRun", "task name")
    out: str = arg("runs/demo", "run directory root")
    episodes: int = arg(20, "evaluation episodes per seed")
    seeds: Tuple[int, ...] = arg((0, 1, 2), "evaluation seeds")
    steps: Optional[int] = arg(8000, "SDT gradient steps (the demo's budget: within 10 minutes on 2 cores; "
                                     "the cpu scale trains 24k; the last quarter of either decays the rate)")
    workers: int = arg(2, "env worker processes")
    fresh: bool = arg(False, "retrain even if the demo's runs exist")


def cmd_demo(a: DemoArgs) -> int:
    from .experiments.demo import run_demo

    return run_demo(task=a.task, out=Path(a.out), episodes=a.episodes, seeds=a.seeds, steps=a.steps,
                    workers=a.workers, fresh=a.fresh)


# ---------------------------------------------------------------------------- the parser


def _train_config():
    from .train import TrainConfig

    return TrainConfig


def _eval_config():
    from .evaluate import EvalConfig

    return EvalConfig


# name: (help, function, argument dataclasses)
COMMANDS: Dict[str, Tuple[str, Callable, Tuple[Callable, ...]]] = {
    "collect": ("collect an offline dataset with the behaviour-policy family", cmd_collect, (lambda: CollectArgs,)),
    "relabel": ("prefix/suffix robustness, returns-to-go and relabeled cost", cmd_relabel, (lambda: RelabelArgs,)),
    "data-report": ("Figure 5, summary table and relabel-claim check", cmd_data_report, (lambda: DataReportArgs,)),
    "train": ("train SDT or a baseline on an offline dataset", cmd_train, (_train_config, lambda: TrainArgs)),
    "eval": ("evaluate a trained policy in the environment (Algorithm 1)", cmd_eval,
             (lambda: EvalArgs, _eval_config)),
    "align": ("alignment sweep: target suffix/return against achieved (Figure 3)", cmd_align, (lambda: AlignArgs,)),
    "experiment": ("run one of the paper's experiments (resumable grid) and report it", cmd_experiment,
                   (lambda: ExperimentArgs,)),
    "demo": ("the main job: data, SDT and BC-safe on one task, in minutes on a CPU", cmd_demo, (lambda: DemoArgs,)),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sdt", description="SDT: offline data, relabeling, training, evaluation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (help, fn, classes) in COMMANDS.items():
        p = sub.add_parser(name, help=help, description=help)
        p.set_defaults(func=fn, classes=classes)
        for cls in classes:
            add_dataclass_args(p, cls())
    return parser


def _user_errors() -> tuple:
    """The exceptions that are the user's mistakes (one line, exit 2)."""
    from stlrob import STLSyntaxError

    from .errors import UserError

    return (UserError, OSError, KeyError, STLSyntaxError, ValueError)


def _one_line(err: BaseException) -> str:
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        text = f"{err.filename}: {err.strerror}"
    return " ".join(text.split()) or type(err).__name__


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Sleeping (not spinning) OpenMP waits: when other processes hold the cores, torch's
    # spinning threads were measured 10x slower.  Must be set before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    if getattr(args, "data_dir", None):
        os.environ["SDT_DATA_DIR"] = str(args.data_dir)
    try:
        if hasattr(args, "task"):
            from .data.tasks import get_task

            args.task = get_task(args.task).name
        a = args if len(args.classes) > 1 else from_args(args.classes[0](), args)
        return int(args.func(a) or 0)
    except KeyboardInterrupt:
        print(f"sdt {args.command}: interrupted (a rerun resumes where it stopped)", file=sys.stderr)
        return 130
    except _user_errors() as err:
        print(f"sdt {args.command}: {_one_line(err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
