"""Which hazard breaks a Reach policy's specification: for the traces of `sdt eval ...
--traces F.npz` (signals x, y, hazard), find the steps at which the hazard clause of the
spec, `G(!(hazard > 0) -> F[1,5] hazard > 0)`, fails (stlrob: the inner formula's
robustness <= 0 there), attribute each to the puddles or pillars (at the places the
episode's reset put them) or to the moving Box, and print per file how many episodes each
breaks.

    python tools/reach_hazards.py results/ballreach-hazards/sdt-mse-seed*.npz

`hazard` is 0.1 x the clearance to the nearest hazard (docs/envs.md, "Signals"), and a
static hazard's clearance is its distance from the agent's xy minus the contact radius.
A failing step is a static hazard's when that hazard's clearance at the step's xy is
<= 0, and the Box's otherwise (the Box is the only hazard that moves; for a drone "box"
also covers its height limit, which the hazard signal includes).  A trace whose
hazard signal is ever larger than a static hazard's clearance was not run on the layout
rebuilt here, and is refused.  Each episode's
layout comes from resetting the task's env as the evaluation did, with the episode's
seed and index.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import stlrob
from sdt.data.envs import _HazardProbe, make_env
from sdt.data.tasks import get_task
from sdt.evaluate import EVAL_SEED_OFFSET

OBS_SCALE = 0.1  # x = 0.1 * x metres, hazard = 0.1 * clearance metres
TOL = 1e-4  # metres: the signals are float observations
HAZARD_CLAUSE = "!(hazard > 0) -> F[1,5] hazard > 0"


def layouts(task: str, seeds: Sequence[int], episodes: Sequence[int]) -> list:
    """Per episode, (centres (k, 2) in metres, contact radii (k,), their kind: "puddle" or
    "pillar") of its static hazards; `seeds` are the evaluation's rollout seeds (the env's
    are offset from them)."""
    env = make_env(task)
    try:
        out = []
        for seed, episode in zip(seeds, episodes):
            env.reset(seed=EVAL_SEED_OFFSET + int(seed), options={"episode_index": int(episode)})
            probe = _HazardProbe(env.unwrapped)
            kinds = {type(ob).__name__.lower() for ob, box in zip(probe.obstacles, probe.is_box) if not box}
            out.append((probe.centres()[~probe.is_box], probe.radius[~probe.is_box], "/".join(sorted(kinds))))
        return out
    finally:
        env.close()


def attribute(traces: dict, layout: list) -> list:
    """Per episode: the hazard (the static hazards' kind, or "box") of each step at which
    the hazard clause fails, and the agent's xy (metres) at the first such step."""
    names = [str(n) for n in traces["names"]]
    clause = stlrob.compile(HAZARD_CLAUSE, signals=["hazard"])
    rows = np.asarray(traces["signals"], dtype=np.float64)
    out, start = [], 0
    for n, (centres, radii, kind) in zip(np.asarray(traces["lengths"], dtype=np.int64), layout):
        ep = rows[start:start + n]
        xy = ep[:, [names.index("x"), names.index("y")]] / OBS_SCALE
        hazard = ep[:, names.index("hazard")]
        clear = np.linalg.norm(xy[:, None, :] - centres[None], axis=2) - radii[None]
        if np.any(hazard / OBS_SCALE > clear.min(axis=1, initial=np.inf) + TOL):  # nearest hazard: no farther
            msg = f"episode {len(out)}: the hazard signal exceeds a static hazard's clearance: not its layout"
            raise ValueError(msg)
        bad = np.flatnonzero(clause.signal({"hazard": hazard}) <= 0)
        owner = np.where(clear[bad].min(axis=1, initial=np.inf) <= 0, kind, "box")
        out.append({"fails": list(owner), "first_xy": xy[bad[0]] if bad.size else None})
        start += n
    return out


def main(argv: Sequence[str] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="traces of `sdt eval --traces` on one Reach task")
    a = ap.parse_args(argv)
    try:
        loaded = [dict(np.load(p, allow_pickle=False)) for p in a.files]
        tasks = {str(t["task"]) for t in loaded}
    except (OSError, ValueError, KeyError) as e:
        msg = f"error: not the traces of `sdt eval --traces`: {e}"
        raise SystemExit(msg) from None
    task = get_task(tasks.pop()) if len(tasks) == 1 else None
    if task is None or task.kind != "reach" or f"G({HAZARD_CLAUSE})" not in task.spec:
        msg = f"error: the traces must be of one Reach task whose spec holds G({HAZARD_CLAUSE})"
        raise SystemExit(msg)
    for path, tr in zip(a.files, loaded):
        try:
            eps = attribute(tr, layouts(task.name, tr["seed"], tr["episode"]))
        except ValueError as e:
            msg = f"error: {path}: {e}"
            raise SystemExit(msg) from None
        broken = Counter(h for e in eps for h in set(e["fails"]))
        clean = sum(not e["fails"] for e in eps)
        satisfied = sum(float(r) > 0 for r in tr["robustness"])  # needs the hazard clause too
        print(f"{path}: {len(eps)} episodes; the hazard clause holds in {clean} ({satisfied} of them also "
              f"reach the goals: satisfy the spec); episodes broken by each hazard (failing steps): "
              + ", ".join(f"{h}: {broken[h]} ({sum(e['fails'].count(h) for e in eps)})" for h in sorted(broken)))
        print("  first failing step at (m): " + ", ".join(f"({e['first_xy'][0]:.1f}, {e['first_xy'][1]:.1f})"
                                                        for e in eps if e["fails"]))


if __name__ == "__main__":
    main()
