"""Collection throughput (env steps/s) per task, with the real behaviour family.

    python benchmarks/collect_speed.py [TASK ...] [--steps N] [--workers 1 2]

For every task runs ``sdt.data.collect.collect`` on a throwaway preset of about N env
steps (default 6000) into a temporary data dir, once per worker count, and prints
steps/s of the whole call (process start-up, env construction and shard writes
included) and per worker.  Also lists the throughput recorded in the manifests of
the datasets already in the data dir.
"""

import argparse
import json
import sys
import tempfile

from sdt.data.collect import Preset, collect
from sdt.data.dataset import data_dir
from sdt.data.tasks import TASKS, get_task


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tasks", nargs="*", default=list(TASKS))
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    args = p.parse_args(argv)
    print(f"{'task':12s} {'workers':>7s} {'episodes':>8s} {'steps':>7s} {'seconds':>7s} {'steps/s':>8s} "
          f"{'per worker':>10s}")
    for name in args.tasks:
        task = get_task(name)
        episodes = max(4, args.steps // task.episode_length)
        for w in args.workers:
            preset = Preset("bench", episodes=episodes, chunk=max(1, episodes // (2 * w)))
            with tempfile.TemporaryDirectory() as tmp:
                r = collect(task, preset, seed=0, workers=w, root=tmp, progress=False)
            print(f"{task.name:12s} {w:7d} {episodes:8d} {r.env_steps:7d} {r.wall_seconds:7.1f} "
                  f"{r.steps_per_second:8.0f} {r.worker_steps_per_second:10.0f}")
    found = sorted(data_dir().glob("*.json"))
    if found:
        print(f"\nrecorded in {data_dir()}:")
        for f in found:
            m = json.loads(f.read_text())
            t = m.get("throughput", {})
            runs = t.get("runs", [])
            print(f"  {f.stem:24s} {t.get('env_steps')} steps, {t.get('steps_per_second')} steps/s "
                  f"({t.get('per_worker_steps_per_second')} per worker, workers {[r['workers'] for r in runs]})")


if __name__ == "__main__":
    sys.exit(main())
