"""The training of a PPO-Lagrangian sweep, one row per run, from each run's `log.jsonl`:
mean training-episode return / env cost over the `--window` epochs up to each checkpoint,
the largest multiplier, the mean over the whole run and its training time (the sum of
the epochs' seconds), as the markdown tables of docs/data.md section 7.

    python tools/ppo_runs.py ~/.cache/sdt/ppo-runs/CarCircle [--window 10]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import List


def read_run(run: Path) -> dict:
    """A run folder's cost limit, checkpoint interval and per-epoch log."""
    cfg = json.loads((run / "config.json").read_text())
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    if not rows:
        msg = f"{run}: log.jsonl has no epochs"
        raise ValueError(msg)
    return {"limit": float(cfg["cost_limit"]), "every": int(cfg["checkpoint_every"]), "rows": rows}


def summary(run: dict, window: int) -> dict:
    """Per checkpoint step: (mean return, mean cost) over the ``window`` epochs up to it;
    the largest multiplier, the whole run's means and its seconds."""
    rows, every = run["rows"], run["every"]

    def means(epochs):
        return (sum(x["ep_return"] for x in epochs) / len(epochs), sum(x["ep_cost"] for x in epochs) / len(epochs))

    at = {r["steps"]: means(rows[max(0, i + 1 - window): i + 1]) for i, r in enumerate(rows) if r["steps"] % every == 0}
    return {"at": at, "lagrange": max(r["lagrange"] for r in rows), "mean": means(rows),
            "seconds": sum(r["seconds"] for r in rows)}


def markdown(runs: List[dict], window: int) -> str:
    runs = sorted(runs, key=lambda r: (math.isfinite(r["limit"]), r["limit"]))
    sums = [summary(r, window) for r in runs]
    steps = sorted({s for x in sums for s in x["at"]})
    head = ["limit", *(f"{s // 1000}k" if s % 1000 == 0 else str(s) for s in steps), "largest multiplier", "mean",
            "seconds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run, x in zip(runs, sums):
        cells = [f"{x['at'][s][0]:.0f} / {x['at'][s][1]:.0f}" if s in x["at"] else "–" for s in steps]
        lam = "-" if not math.isfinite(run["limit"]) else f"{x['lagrange']:.1f}"
        lines.append(f"| {run['limit']:g} | " + " | ".join(cells)
                     + f" | {lam} | {x['mean'][0]:.0f} / {x['mean'][1]:.0f} | {x['seconds']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, help="a sweep's folder of runs (<data_dir>/ppo-runs/<Task>)")
    ap.add_argument("--window", type=int, default=10, help="epochs averaged up to each checkpoint")
    args = ap.parse_args(argv)
    try:
        if args.window < 1:
            msg = f"--window must be >= 1, got {args.window}"
            raise ValueError(msg)
        folders = sorted(p for p in args.runs.iterdir() if (p / "log.jsonl").is_file())
        if not folders:
            msg = f"{args.runs}: no run folders (with a log.jsonl)"
            raise ValueError(msg)
        runs = [read_run(p) for p in folders]
    except (OSError, KeyError, ValueError) as e:
        ap.error(str(e))
    print(f"{args.runs}: {len(runs)} runs, means over the {args.window} epochs up to each checkpoint "
          "(training-episode return / env cost)\n")
    print(markdown(runs, args.window))


if __name__ == "__main__":
    main()
