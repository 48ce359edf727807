"""Pool alignment grids (`sdt align ... --out DIR`, DIR/alignment.json) of several runs of
one task and method over the same grid, and print the grid of the mean rate / achieved
return / achieved robustness over the runs, with the runs' rates at each point and the
episodes that ended early there (a drone that flipped over).

    python tools/pool_align.py results/cpu/diagnostics/align-mse/DroneRun/seed*/alignment.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from sdt.experiments.alignment import grid_table

KEYS = ("rate", "return", "robustness")


def _grid(path: Path) -> dict:
    try:
        res = json.loads(Path(path).read_text())
        cells = {(float(c["target_return"]), float(c["target_suffix"])): c["summary"] for c in res["cells"]}
        return {"task": res["task"], "algo": res["algo"], "cells": cells}
    except (KeyError, TypeError, ValueError) as e:
        msg = f"{path}: not an alignment result ({type(e).__name__}: {e})"
        raise ValueError(msg) from e


def _total(counts) -> Optional[int]:
    """The runs' counts summed; None when a grid was written before they were kept."""
    counts = list(counts)
    return None if None in counts else int(sum(counts))


def pool(paths: Sequence[Path]) -> dict:
    """The grids' mean at every point (the runs must share task, method and grid), and
    each point's per-run rates under "rates" and the episodes that ended early, summed over
    the runs, under "ended_early"."""
    grids = [_grid(p) for p in paths]
    first = grids[0]
    for p, g in zip(paths[1:], grids[1:]):
        if (g["task"], g["algo"], set(g["cells"])) != (first["task"], first["algo"], set(first["cells"])):
            msg = f"{p}: another task, method or grid than {paths[0]}"
            raise ValueError(msg)
    cells = [{"target_return": R, "target_suffix": S,
              "summary": {k: float(np.mean([g["cells"][(R, S)][k] for g in grids])) for k in KEYS},
              "rates": [g["cells"][(R, S)]["rate"] for g in grids],
              "ended_early": _total(g["cells"][(R, S)].get("ended_early") for g in grids)}
             for (R, S) in first["cells"]]
    return {"task": first["task"], "algo": first["algo"], "runs": len(grids), "cells": cells}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="alignment.json files of one task and method")
    a = ap.parse_args(argv)
    try:
        res = pool(a.files)
    except (OSError, ValueError) as e:
        msg = f"error: {e}"
        raise SystemExit(msg) from None
    print(f"{res['algo']} on {res['task']}, mean of {res['runs']} runs: rate / achieved return / achieved robustness")
    print(grid_table(res))
    print("\nper-run rates:")
    for c in sorted(res["cells"], key=lambda c: (c["target_return"], c["target_suffix"])):
        early = "" if c["ended_early"] is None else f"; ended early {c['ended_early']}"
        print(f"  return {c['target_return']:g}, suffix {c['target_suffix']:g}: "
              + ", ".join(f"{r:.2f}" for r in c["rates"]) + early)


if __name__ == "__main__":
    main()
