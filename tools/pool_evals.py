"""Pool the episodes of several evaluation results (`sdt eval --json` files or experiment
cells) and print each file's rate and the pooled reward / cost / rate, mean return and
robustness: the figures docs/results.md gives over several runs or several data builds.

    python tools/pool_evals.py results/replication/val100/BallCircle-sdt-seed*-val100-mean.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import List, Sequence

from sdt.evaluate import summarize


def pooled(paths: Sequence[Path]) -> dict:
    """Per file rates and the summary of all their episodes together."""
    episodes: List[dict] = []
    rates = []
    for p in paths:
        eps = json.loads(Path(p).read_text())["episodes"]
        if not eps:
            msg = f"{p}: no episodes"
            raise ValueError(msg)
        rates.append(sum(bool(e["satisfied"]) for e in eps) / len(eps))
        episodes += eps
    return {"rates": rates, "summary": summarize(episodes)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path)
    out = pooled(ap.parse_args(argv).files)
    s = out["summary"]
    print(f"episodes {s['episodes']}; rate per file " + ", ".join(f"{r:.2f}" for r in out["rates"]))
    print(f"reward {s['reward']:.3f}  cost {s['cost']:.2f}  rate {s['rate']:.3f}  "
          f"return {s['return']:.0f}  robustness {s['robustness']:+.4f}")


if __name__ == "__main__":
    main()
