"""The ``sdt`` command.

    sdt collect TASK [--preset small|default] [--workers N] [--seed S]
    sdt relabel TASK [--preset P | --path FILE] [--spec TEXT] [--rule paper|exact]
    sdt data-report TASK [--preset P | --path FILE] [--out DIR]

Every subcommand takes ``--data-dir`` (default ``$SDT_DATA_DIR`` or ``~/.cache/sdt``).
To add a subcommand: write ``cmd_NAME(args) -> int`` and register it in
:func:`build_parser` with ``_add(sub, "NAME", cmd_NAME, help)``.  User errors exit
with status 2 and one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable, Optional, Sequence


class UserError(Exception):
    """A mistake of the user (bad name, missing file): one line, exit status 2."""


def _data_args(p: argparse.ArgumentParser, dataset: bool = True) -> None:
    p.add_argument("--data-dir", default=None, help="data directory (default: $SDT_DATA_DIR or ~/.cache/sdt)")
    if dataset:
        p.add_argument("--preset", default="default", help="dataset preset (default: default)")
        p.add_argument("--path", default=None, help="dataset file instead of <data-dir>/<Task>-<preset>.hdf5 "
                                                    "(also a DSRL file)")


def _apply_data_dir(args) -> None:
    if getattr(args, "data_dir", None):
        os.environ["SDT_DATA_DIR"] = str(args.data_dir)


def _load(args):
    from .data import DatasetError, load_dataset

    try:
        return load_dataset(args.task, preset=args.preset, path=args.path)
    except (FileNotFoundError, DatasetError, KeyError) as err:
        raise UserError(str(err).strip('"')) from None


# ---------------------------------------------------------------------------- subcommands


def cmd_collect(args) -> int:
    from .collect import collect, get_preset

    try:
        get_preset(args.task, args.preset)
    except KeyError as err:
        raise UserError(str(err).strip('"')) from None
    res = collect(args.task, args.preset, seed=args.seed, workers=args.workers, out=args.out,
                  progress=not args.quiet, keep_shards=args.keep_shards)
    m = res.manifest
    thr = m.get("throughput", {})
    print(f"wrote {res.path}: {res.episodes_kept} episodes ({res.episodes_collected} collected), "
          f"{res.transitions} transitions")
    print(f"this run: {res.chunks_run}/{res.chunks_total} chunks, {res.env_steps} env steps in "
          f"{res.wall_seconds:.1f} s = {res.steps_per_second:.0f} steps/s with {args.workers} worker(s) "
          f"({res.worker_steps_per_second:.0f} steps/s per worker); "
          f"whole collection: {thr.get('steps_per_second')} steps/s")
    return 0


def cmd_relabel(args) -> int:
    import time

    from .relabel import relabel

    t0 = time.perf_counter()
    ds = _load(args)
    load_s = time.perf_counter() - t0
    try:
        rel = relabel(ds, spec=args.spec, cost_rule=args.rule, cache=not args.no_cache)
    except (ValueError, KeyError) as err:
        raise UserError(str(err).strip('"')) from None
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


def cmd_data_report(args) -> int:
    from .data import data_dir
    from .report import write_report

    ds = _load(args)
    out = args.out or data_dir() / "reports"
    res = write_report(ds, out, cost_rule=args.rule, cache=not args.no_cache)
    print(res["text"])
    print(f"wrote {res['png']} and {res['markdown']}")
    return 0


# ---------------------------------------------------------------------------- parser


def _add(sub, name: str, fn: Callable, help: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(func=fn)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sdt", description="SDT: offline data, relabeling, training, evaluation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = _add(sub, "collect", cmd_collect, "collect an offline dataset with the behaviour-policy family")
    p.add_argument("task")
    _data_args(p, dataset=False)
    p.add_argument("--preset", default="small", help="small (quick, tests and demo) or default (default: small)")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                   help="worker processes (default: min(2, cores))")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output file (default <data-dir>/<Task>-<preset>.hdf5)")
    p.add_argument("--keep-shards", action="store_true", help="keep the per-chunk shards after merging")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = _add(sub, "relabel", cmd_relabel, "prefix/suffix robustness, returns-to-go and relabeled cost")
    p.add_argument("task")
    _data_args(p)
    p.add_argument("--spec", default=None, help="STL spec (default: the task's)")
    p.add_argument("--rule", choices=("paper", "exact"), default="paper", help="relabeled-cost rule")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the relabel cache")

    p = _add(sub, "data-report", cmd_data_report, "Figure 5, summary table and relabel-claim check")
    p.add_argument("task")
    _data_args(p)
    p.add_argument("--out", default=None, help="output directory (default <data-dir>/reports)")
    p.add_argument("--rule", choices=("paper", "exact"), default="paper", help="relabeled-cost rule")
    p.add_argument("--no-cache", action="store_true")

    from .commands import register

    register(sub, _add)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Sleeping (not spinning) OpenMP waits: when other processes hold the cores, torch's
    # spinning threads were measured 10x slower.  Must be set before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    _apply_data_dir(args)
    if hasattr(args, "task"):
        from .tasks import get_task

        try:
            args.task = get_task(args.task).name
        except KeyError as err:
            print(f"sdt {args.command}: {str(err).strip(chr(34))}", file=sys.stderr)
            return 2
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"sdt {args.command}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sdt {args.command}: interrupted (a rerun resumes where it stopped)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
