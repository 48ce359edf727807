"""Pool the episodes of several evaluation results (`sdt eval --json` files or experiment
cells) and print each file's rate (with their mean and standard error over files, the
spread of training seeds when each file is one run) and the pooled reward / cost / rate,
mean return and robustness: the figures docs/results.md gives over several runs or builds;
and how many episodes the env ended early (a drone that flipped over, an ant that fell) and how many of those
satisfied the spec on what was flown.

    python tools/pool_evals.py results/replication/val100/BallCircle-sdt-seed*-val100-mean.json

With `--paired BASE... --`, file i is compared with BASE i episode by episode (matched by
seed and episode index, so both must hold the same starts): the rate difference, its
paired standard error and the reward difference.

    python tools/pool_evals.py --paired val/*-fixed.json -- val/*-mean.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
from sdt.data.tasks import get_task
from sdt.evaluate import summarize


def _episodes(path: Path) -> List[dict]:
    """A result's episodes; those written before ``terminated`` was kept get it from their
    length against the task's."""
    try:
        result = json.loads(Path(path).read_text())
        eps = result["episodes"]
        length = get_task(result["task"]).episode_length if "task" in result else None
    except (KeyError, TypeError, ValueError) as e:
        msg = f"{path}: not an evaluation result ({type(e).__name__}: {e})"
        raise ValueError(msg) from e
    if not eps:
        msg = f"{path}: no episodes"
        raise ValueError(msg)
    missing = {"seed", "episode", "satisfied", "normalized_return"} - set.intersection(*(set(e) for e in eps))
    if missing:
        msg = f"{path}: episodes without {', '.join(sorted(missing))}"
        raise ValueError(msg)
    for e in eps:
        if "terminated" not in e and length is not None and "length" in e:
            e["terminated"] = int(e["length"]) < length
    return eps


def _rate(eps: Sequence[dict]) -> float:
    return sum(bool(e["satisfied"]) for e in eps) / len(eps)


def pooled(paths: Sequence[Path]) -> dict:
    """Per file rates and the summary of all their episodes together."""
    per_file = [_episodes(p) for p in paths]
    return {"rates": [_rate(eps) for eps in per_file], "summary": summarize([e for eps in per_file for e in eps])}


def paired(base: Sequence[Path], paths: Sequence[Path]) -> dict:
    """Episode-by-episode comparison of each file with its base file (same order)."""
    if len(base) != len(paths):
        msg = f"--paired has {len(base)} files, against {len(paths)}"
        raise ValueError(msg)
    sat, reward, per_file = [], [], []
    for b, p in zip(base, paths):
        old = {(e["seed"], e["episode"]): e for e in _episodes(b)}
        new = {(e["seed"], e["episode"]): e for e in _episodes(p)}
        if old.keys() != new.keys():
            msg = f"{p} and {b} do not hold the same (seed, episode) starts"
            raise ValueError(msg)
        keys = sorted(old)
        sat += [float(new[k]["satisfied"]) - float(old[k]["satisfied"]) for k in keys]
        reward += [new[k]["normalized_return"] - old[k]["normalized_return"] for k in keys]
        per_file.append(_rate([new[k] for k in keys]) - _rate([old[k] for k in keys]))
    d = np.asarray(sat)
    if len(d) < 2:
        msg = "a paired standard error needs at least 2 paired episodes"
        raise ValueError(msg)
    return {"pairs": len(d), "rate_diff": float(d.mean()), "rate_diff_se": float(d.std(ddof=1) / np.sqrt(len(d))),
            "rate_diff_per_file": per_file, "reward_diff": float(np.mean(reward))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument("--paired", nargs="+", type=Path, metavar="BASE",
                    help="compare each file with these, in order (end the list with --)")
    args = ap.parse_args(argv)
    try:
        _report(args.files, args.paired)
    except (OSError, ValueError) as e:
        ap.error(str(e))


def _report(files: Sequence[Path], base: Optional[Sequence[Path]]) -> None:
    for name, paths in (("base", base), ("files", files)):
        if paths is None:
            continue
        out = pooled(paths)
        s = out["summary"]
        rates = np.asarray(out["rates"])
        spread = ""
        if len(rates) > 1:
            spread = f" (mean {rates.mean():.3f}, SE over files {rates.std(ddof=1) / np.sqrt(len(rates)):.3f})"
        print(f"{name}: episodes {s['episodes']}; rate per file " + ", ".join(f"{r:.2f}" for r in rates) + spread)
        print(f"reward {s['reward']:.3f}  cost {s['cost']:.2f}  rate {s['rate']:.3f}  "
              f"return {s['return']:.0f}  robustness {s['robustness']:+.4f}")
        early = [e for p in paths for e in _episodes(p) if e.get("terminated")]
        if early:
            print(f"ended early (the env ended them before the time limit) {len(early)}, "
                  f"{sum(bool(e['satisfied']) for e in early)} of them satisfied")
    if base:
        d = paired(base, files)
        print(f"files - base over {d['pairs']} paired episodes: rate {d['rate_diff']:+.3f} "
              f"(paired SE {d['rate_diff_se']:.3f}; per file " + ", ".join(f"{r:+.2f}" for r in d["rate_diff_per_file"])
              + f"), reward {d['reward_diff']:+.3f}")


if __name__ == "__main__":
    main()
