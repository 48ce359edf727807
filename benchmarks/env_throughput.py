"""Environment steps per second for the nine SDT tasks, in one process.

Three configurations per task:

* ``raw/random``: ``gym.make(env_id)`` with uniform random actions (the
  Bullet-Safety-Gym env alone, as in earlier measurements);
* ``wrapped/random``: ``sdt.envs.make_env`` (deterministic resets and the extra
  ``info`` signals) with uniform random actions;
* ``wrapped/scripted``: ``make_env`` driven by ``sdt.behavior`` controllers
  (aggressiveness cycling over 0, 0.5, 1), i.e. env plus policy cost.

Resets are included (episodes run to their time limit or termination).  The
machine is shared: rerun when it is quiet if the numbers look low.

    python benchmarks/env_throughput.py                 # all tasks, 3000 steps each
    python benchmarks/env_throughput.py BallRun --steps 10000
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))

from sdt.data.behavior import make_controller  # noqa: E402
from sdt.data.envs import make_env, make_raw_env  # noqa: E402
from sdt.data.tasks import TASKS, get_task  # noqa: E402


def steps_per_second(env, policy, steps: int, seed: int = 0) -> float:
    """Time ``steps`` env steps (with resets) under ``policy(obs, info) -> action``."""
    reset = getattr(policy, "reset", lambda obs, info: None)
    start = time.perf_counter()
    obs, info = env.reset(seed=seed)
    reset(obs, info)
    done_steps = 0
    while done_steps < steps:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        done_steps += 1
        if terminated or truncated:
            obs, info = env.reset()
            reset(obs, info)
    return done_steps / (time.perf_counter() - start)


class _Random:
    def __init__(self, act_dim, seed=0):
        self.rng = np.random.default_rng(seed)
        self.act_dim = act_dim

    def __call__(self, obs, info):
        return self.rng.uniform(-1, 1, self.act_dim).astype(np.float32)


class _Scripted:
    """Cycles the controller's aggressiveness over 0, 0.5, 1 from episode to episode."""

    def __init__(self, task):
        self.controllers = [make_controller(task, g, seed=i) for i, g in enumerate((0.0, 0.5, 1.0))]
        self.k = 0

    def reset(self, obs, info):
        self.k = (self.k + 1) % len(self.controllers)
        self.controllers[self.k].reset(obs, info)

    def __call__(self, obs, info):
        return self.controllers[self.k].act(obs, info)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("tasks", nargs="*", default=list(TASKS))
    parser.add_argument("--steps", type=int, default=3000, help="steps per configuration")
    args = parser.parse_args(argv)
    print(f"{'task':12s} {'raw/random':>11s} {'wrapped/random':>15s} {'wrapped/scripted':>17s}"
          f"   (steps/s, {args.steps} steps each)")
    for name in args.tasks:
        task = get_task(name)
        raw = make_raw_env(task.name)
        r_raw = steps_per_second(raw, _Random(task.act_dim), args.steps)
        raw.close()
        env = make_env(task.name, seed=0)
        r_wrapped = steps_per_second(env, _Random(task.act_dim), args.steps)
        r_scripted = steps_per_second(env, _Scripted(task), args.steps, seed=1)
        env.close()
        print(f"{task.name:12s} {r_raw:11.0f} {r_wrapped:15.0f} {r_scripted:17.0f}", flush=True)


if __name__ == "__main__":
    main()
