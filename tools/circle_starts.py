"""Where Circle episodes violate the spec, by where they start: for each band of the
start's distance from the centre line (|x| after the first step, in metres), the
episodes, the share that satisfy `G(!(bndry > 0) -> F[1,5] bndry > 0)` and the median
step at which the violating ones first break it (the first t at which the body, an
excursion beyond |x| = 6 m not recovered within 5 steps, is false: stlrob's
`signal` of the body).  Sources: evaluation traces (`sdt eval --traces FILE.npz`) and,
with `--data TASK`, the task's offline dataset (`--min-return R`: its episodes with
return >= R only; `--family F`: one behaviour family's) or, with `--dataset FILE`, any
dataset file of one (`benchmarks/policy_probe.py --keep`); `--pool`: one table for all the
traces files.

    python tools/circle_starts.py --data CarCircle --min-return 250 --pool sdt-seed*.npz
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import stlrob
from sdt.data.tasks import CIRCLE_BOUNDARY_OBS, CIRCLE_SPEC, get_task

BODY = CIRCLE_SPEC[2:-1]  # the spec is G(body)
assert CIRCLE_SPEC == f"G({BODY})"
METRES_PER_OBS = 10.0  # Circle observations hold 0.1 * x
EDGES = (0.0, 1.0, 2.0, 2.5, 3.0, 3.5, 6.0)


def first_violations(traces: Sequence[np.ndarray]) -> List[Optional[int]]:
    """For each bndry trace, the first step at which the spec's body is false (None: never)."""
    body = stlrob.compile(BODY)
    out = []
    for b in traces:
        bad = np.flatnonzero(body.signal({"bndry": np.asarray(b, dtype=np.float64)}) < 0)
        out.append(int(bad[0]) if bad.size else None)
    return out


def _circle_task(name: str, where) -> None:
    if get_task(name).kind != "circle":
        msg = f"{where}: {name} is not a Circle task"
        raise ValueError(msg)


def load_traces(path: Path) -> List[np.ndarray]:
    """The bndry trace of every episode of an `sdt eval --traces` file of a Circle task."""
    with np.load(path, allow_pickle=False) as z:
        _circle_task(str(z["task"]), path)
        names = [str(n) for n in z["names"]]
        rows = z["signals"][:, names.index("bndry")]
        return np.split(rows, np.cumsum(z["lengths"])[:-1])


def data_traces(task: Optional[str], preset: str = "default", min_return: Optional[float] = None,
                family: Optional[str] = None, path: Optional[Path] = None) -> List[np.ndarray]:
    """The bndry trace of every episode of the task's dataset, or of the dataset file
    ``path`` (return >= min_return; of one behaviour family of the collection's manifest,
    e.g. knobs, scripted, ppo)."""
    from sdt.data.dataset import load_dataset

    if path is None:
        _circle_task(task, f"--data {task}")
    ds = load_dataset(task, preset, path=path)
    _circle_task(ds.task, path or f"--data {task}")
    b, r = ds.signals["bndry"], ds.rewards
    keep = np.ones(ds.num_episodes, bool)
    if family is not None:
        families = [str(beh.get("family")) for beh in ds.manifest.get("behaviors", [])]
        if family not in families or ds.episode_behavior is None:
            msg = f"{task} {preset}: no behaviour family {family!r} (families: {', '.join(sorted(set(families)))})"
            raise ValueError(msg)
        keep = np.array([families[i] == family for i in ds.episode_behavior])
    return [b[s:s + n] for s, n, k in zip(ds.episode_starts, ds.episode_lengths, keep)
            if k and (min_return is None or r[s:s + n].sum() >= min_return)]


def table(*traces: np.ndarray, edges: Sequence[float] = EDGES) -> List[Tuple]:
    """(band, episodes, satisfied share or None, median first violation or None) per band."""
    monitor = stlrob.compile(CIRCLE_SPEC)
    start = np.array([METRES_PER_OBS * (CIRCLE_BOUNDARY_OBS - b[0]) for b in traces])
    sat = np.array([monitor.robustness({"bndry": np.asarray(b, dtype=np.float64)}) > 0 for b in traces])
    first = np.array([np.nan if v is None else v for v in first_violations(traces)])
    rows = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == len(edges) - 2  # the last band holds its upper edge
        m = (start >= lo) & ((start < hi) | (last & (start <= hi)))
        v = first[m & ~sat]
        rows.append((f"{lo:g}-{hi:g}", int(m.sum()), float(sat[m].mean()) if m.any() else None,
                     float(np.median(v)) if v.size else None))
    return rows


def _markdown(title: str, rows: List[Tuple]) -> str:
    lines = [title, "", "| start |x| (m) | episodes | satisfied share (count) | median first violation (step) |",
             "|---|---|---|---|"]
    for band, n, sat, first in rows:
        lines.append(f"| {band} | {n} | {'–' if sat is None else f'{sat:.2f} ({round(sat * n)})'} | "
                     f"{'–' if first is None else f'{first:.0f}'} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("traces", nargs="*", type=Path, help="`sdt eval --traces` files")
    ap.add_argument("--data", metavar="TASK", help="also the episodes of this Circle task's dataset")
    ap.add_argument("--dataset", type=Path, metavar="FILE", help="also the episodes of this dataset file")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--min-return", type=float, help="with --data/--dataset: only episodes with at least this return")
    ap.add_argument("--family", help="with --data/--dataset: only this behaviour family's episodes (knobs, ppo, ...)")
    ap.add_argument("--pool", action="store_true", help="one table for all the traces files together")
    ap.add_argument("--edges", default=",".join(f"{e:g}" for e in EDGES), help="band edges in metres")
    args = ap.parse_args(argv)
    try:
        edges = tuple(float(e) for e in args.edges.split(","))
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
            msg = f"--edges must be at least two increasing numbers, got {args.edges}"
            raise ValueError(msg)
        sources = [(str(p), load_traces(p)) for p in args.traces]
        if args.pool and sources:
            sources = [(f"{len(sources)} files pooled", [b for _, traces in sources for b in traces])]
        subset = "" if args.family is None else f", {args.family}"
        subset += "" if args.min_return is None else f", return >= {args.min_return:g}"
        if args.data:
            data = data_traces(args.data, args.preset, args.min_return, args.family)
            sources.append((f"{args.data} {args.preset} data{subset}", data))
        if args.dataset:
            data = data_traces(None, min_return=args.min_return, family=args.family, path=args.dataset)
            sources.append((f"{args.dataset}{subset}", data))
        if not sources:
            msg = "give traces files, --data TASK or --dataset FILE"
            raise ValueError(msg)
    except (OSError, KeyError, ValueError) as e:
        ap.error(str(e))
    for name, traces in sources:
        print(_markdown(f"{name}: {len(traces)} episodes", table(*traces, edges=edges)) + "\n")


if __name__ == "__main__":
    main()
