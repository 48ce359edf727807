"""Try a collection recipe on one task and print the diversity figures of issue 11.

    python benchmarks/data_recipe.py BallCircle '{"episodes": 600, "keep": 200, "thin_bins": 40,
        "burst_fraction": 0.1, "ppo_fraction": 0.2, "knobs_fraction": 0.7, "margin_range": [0.38, 1.0],
        "ppo_noise": [0.0, 0.1, 0.2, 0.4]}' [--policies DIR]

The JSON holds :class:`sdt.data.collect.Preset` fields; the policies default to the task's
shipped ones.  The dataset goes to a scratch data directory (``--root``), seed 0, one worker.
This is how the presets' recipe was chosen on BallCircle (docs/data.md section 5).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sdt.data.collect import Preset, collect, find_checkpoints
from sdt.data.dataset import load_dataset
from sdt.data.relabel import relabel
from sdt.data.report import diversity


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("preset", help="JSON object of Preset fields (name is set to 'recipe')")
    ap.add_argument("--policies", default=None, help="folder of .npz/.pt policies (default: the shipped ones)")
    ap.add_argument("--root", default="/tmp/sdt-recipe", help="scratch data directory")
    args = ap.parse_args()
    fields = json.loads(args.preset)
    for key in ("margin_range", "ppo_noise"):
        if key in fields:
            fields[key] = tuple(fields[key])
    preset = Preset("recipe", **fields)
    policies = (sorted(Path(args.policies).glob("*.npz")) + sorted(Path(args.policies).glob("*.pt"))
                if args.policies else find_checkpoints(args.task, args.root))
    t0 = time.perf_counter()
    out = Path(args.root) / f"{args.task}-recipe.hdf5"
    res = collect(args.task, preset, seed=0, workers=1, root=args.root, out=out, progress=False, checkpoints=policies)
    ds = load_dataset(path=res.path, task=args.task)
    rl = relabel(ds, cache=False)
    d = diversity(ds, rl)
    print(f"{args.task}: {ds.num_episodes} of {preset.episodes} episodes in {time.perf_counter() - t0:.0f} s, "
          f"families {ds.manifest['family_counts']}, {len(policies)} policies")
    cover = "-" if d["dsrl_coverage"] is None else f"{100 * d['dsrl_coverage']:.0f} %"
    print(f"satisfied {100 * d['satisfaction']:.1f} % (paper {100 * d['paper_satisfaction']:.1f} %), "
          f"satisfying Spearman(return, suffix_0) {d['safe_spearman']:+.2f}, "
          f"satisfying return span {d['safe_return_span']:.2f}, DSRL range covered {cover}")


if __name__ == "__main__":
    main()
