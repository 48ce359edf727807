"""The scripted Reach controllers with and without their guard, side by side.

    python benchmarks/reach_guard.py BallReach [--levels 0,0.2,0.4,0.6,0.8] [--episodes 20] [--seed 0]

Per aggressiveness level: the share of episodes that keep the hazard clause of the spec,
that meet its goal clause, that satisfy both (the spec), and the mean return, first with
the guard (``sdt.data.behavior._guard_reach``) and then without it, on the same episodes
(the env's seed ``--seed`` and episode indices; the collection's seed is 0).  A level with
margin <= 0 is not guarded, so its two rows differ only by chance in the action noise.

    python benchmarks/reach_guard.py BallReach --clone 600 [--steps 4000] [--val-seed 100]

``--clone N`` asks whether an offline learner can imitate the guard: N unthinned scripted
episodes (aggressiveness uniform on [0, 1], no bursts or slow episodes; the collection's
seed 0) with the guard on and with it off, BC-safe trained on each (the cpu grid's MLP
budget) and evaluated on the validation seed (20 episodes; never Table 2's seeds 0-2).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import stlrob
from sdt.data.behavior import make_controller
from sdt.data.envs import make_env
from sdt.data.episodes import run_episode
from sdt.data.tasks import get_task
from stlrob import ast


def rollouts(task, level: float, episodes: int, seed: int, guard: bool) -> np.ndarray:
    """Per episode: hazard clause kept, goal clause met (0/1) and the return."""
    spec = stlrob.parse(task.spec)
    if not isinstance(spec, ast.And):
        msg = f"{task.name}: the spec is not a conjunction of a hazard and a goal clause"
        raise ValueError(msg)
    clauses = [stlrob.compile(spec.left), stlrob.compile(spec.right)]
    env = make_env(task.name, seed=seed)
    controller = make_controller(task, level, seed=int(round(level * 100)), guard=guard)
    rows = []
    for e in range(episodes):
        ep = run_episode(env, task, controller, episode_index=e)
        signals = ep.signals()
        rows.append([float(c.robustness(signals) > 0) for c in clauses] + [float(np.sum(ep.rewards))])
    env.close()
    return np.array(rows)


def clone_check(task, episodes: int, steps: int, val_seed: int, workdir: Path) -> list:
    """Per guard setting: the dataset's shares keeping the hazard clause and satisfying
    the spec, and BC-safe's evaluation summary on ``val_seed``."""
    from sdt.data.collect import Preset, collect
    from sdt.data.dataset import load_dataset
    from sdt.evaluate import EvalConfig, evaluate
    from sdt.train import TrainConfig, train

    spec = stlrob.compile(task.spec)
    clause = stlrob.compile(stlrob.parse(task.spec).left)
    rows = []
    for guard in (True, False):
        name = f"scripted-{'guarded' if guard else 'unguarded'}"
        path = workdir / f"{task.name}-{name}.hdf5"
        collect(task.name, Preset(name, episodes=episodes, burst_fraction=0.0, slow_fraction=0.0, guard=guard),
                root=workdir, out=path, progress=False)
        ds = load_dataset(task.name, path=path)
        lengths = ds.episode_lengths
        sat = spec.robustness_batch(np.column_stack([ds.signals[n] for n in spec.signals]), lengths=lengths) > 0
        kept = clause.robustness_batch(np.column_stack([ds.signals[n] for n in clause.signals]), lengths=lengths) > 0
        run = workdir / f"bc-safe-{name}"
        train(TrainConfig(task=task.name, algo="bc-safe", dataset=str(path), steps=steps, threads=1,
                          run_dir=str(run)), progress=False)
        result = evaluate(run, EvalConfig(seeds=(val_seed,), episodes=20, workers=1), progress=False)
        rows.append({"guard": guard, "kept": float(kept.mean()), "satisfied": float(sat.mean()),
                     **result["summary"]})
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--levels", default="0,0.2,0.4,0.6,0.8", help="aggressiveness levels")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per level and setting")
    ap.add_argument("--seed", type=int, default=0, help="the env's seed")
    ap.add_argument("--clone", type=int, metavar="N", help="instead: BC-safe on N scripted episodes, guard on/off")
    ap.add_argument("--steps", type=int, default=4000, help="--clone: BC-safe's gradient steps")
    ap.add_argument("--val-seed", type=int, default=100, help="--clone: the evaluation's seed")
    a = ap.parse_args(argv)
    task = get_task(a.task)
    if task.kind != "reach":
        ap.error(f"{task.name} is not a Reach task")
    t0 = time.perf_counter()
    if a.clone:
        with tempfile.TemporaryDirectory() as tmp:
            rows = clone_check(task, a.clone, a.steps, a.val_seed, Path(tmp))
        print(f"{task.name}: {a.clone} scripted episodes per row; BC-safe {a.steps} steps, evaluated on seed "
              f"{a.val_seed} (20 episodes)\n")
        print("| guard | data: hazard clause | data: spec | BC-safe rate | BC-safe reward | BC-safe cost |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {'on' if r['guard'] else 'off'} | {r['kept']:.2f} | {r['satisfied']:.2f} | {r['rate']:.2f} | "
                  f"{r['reward']:.2f} | {r['cost']:.2f} |")
        print(f"\n{time.perf_counter() - t0:.0f} s")
        return
    print(f"{task.name}, {a.episodes} episodes per row, env seed {a.seed}\n")
    print("| level | margin (m) | guard | hazard clause | goal clause | spec | return |")
    print("|---|---|---|---|---|---|---|")
    for level in (float(x) for x in a.levels.split(",")):
        margin = make_controller(task, level).knobs.margin
        for guard in (True, False):
            r = rollouts(task, level, a.episodes, a.seed, guard)
            print(f"| {level:g} | {margin:.2f} | {'on' if guard else 'off'} | {r[:, 0].mean():.2f} | "
                  f"{r[:, 1].mean():.2f} | {(r[:, 0] * r[:, 1]).mean():.2f} | {r[:, 2].mean():.0f} |")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
