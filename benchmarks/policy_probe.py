"""Roll out behaviour policies on a task and say which parts of its specification they meet.

    python benchmarks/policy_probe.py CarReach RUN/step-00400000.pt POLICY.npz ... [--episodes 20]

For each policy (a PPO checkpoint or a shipped ``.npz``): the share of episodes that satisfy
the task's specification, their mean return and env cost, and the share that satisfy each
top-level conjunct of the specification on its own (CarReach: the hazard clause and the goal
clause), so that a policy that never satisfies says why.  The episodes are those of the PPO
family of ``sdt collect`` (half with the mean action, half with action noise 0.1; seed 7, one
worker, a scratch data directory).  ``--keep DIR`` keeps each probe's episodes as
``DIR/<run>-<checkpoint>.hdf5`` (for ``tools/circle_starts.py --dataset``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import stlrob
from sdt.data.collect import Preset, collect
from sdt.data.dataset import load_dataset
from sdt.data.relabel import relabel
from stlrob import ast


def conjuncts(formula: ast.Formula) -> list:
    """The top-level conjuncts of ``formula`` (itself if it is no conjunction)."""
    if isinstance(formula, ast.And):
        return conjuncts(formula.left) + conjuncts(formula.right)
    return [formula]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("policies", nargs="+", help="PPO checkpoints (.pt) or exported policies (.npz)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep each probe's dataset in DIR")
    args = ap.parse_args()
    preset = Preset("probe", episodes=args.episodes, ppo_fraction=1.0, burst_fraction=0.0, ppo_noise=(0.0, 0.1),
                    chunk=10)
    for policy in args.policies:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "probe.hdf5"
            if args.keep is not None:
                args.keep.mkdir(parents=True, exist_ok=True)
                out = args.keep / f"{Path(policy).parent.name}-{Path(policy).stem}.hdf5"
            res = collect(args.task, preset, seed=7, root=tmp, out=out, progress=False, checkpoints=[policy])
            ds = load_dataset(path=res.path, task=args.task)
            rel = relabel(ds, cache=False)
            parts = [f"{np.mean(relabel(ds, spec=str(c), cache=False).robustness > 0):.2f}"
                     for c in conjuncts(stlrob.parse(rel.spec))]
            print(f"{Path(policy).parent.name}/{Path(policy).name}: satisfy {rel.satisfied.mean():.2f}, "
                  f"return {rel.episode_return.mean():.0f}, env cost {ds.episode_costs.mean():.1f}, "
                  f"robustness {rel.robustness.mean():+.3f}, each conjunct holds {' / '.join(parts)}", flush=True)


if __name__ == "__main__":
    main()
