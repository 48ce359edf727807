"""`sdt eval` rollout speed against raw env stepping, in the same run.

    python benchmarks/eval_speed.py                         # BallRun, a fresh cpu-scale SDT model
    python benchmarks/eval_speed.py --run runs/BallRun/sdt/seed0 --episodes 16 --workers 1,2

Rows (env steps per second of wall time, the fastest of ``--rounds``):

- raw: ``env.step`` on random actions in this process, one env after another, with no
  policy, recording or monitor: what the env alone costs;
- pool: the same lock-step stepping through :class:`sdt.data.episodes.EnvPool` with
  ``--workers`` worker processes (the IPC, without a policy);
- sdt eval: :func:`sdt.evaluate.evaluate` of the policy (its windows, forward pass, the
  episode recorders and the online monitor), one seed of ``--episodes`` episodes, start-up
  (worker processes, one env per slot) included;
- rollout: the same rollout once the pool's envs exist (a second seed in one pool);
- policy-bound: that rollout's steps over the time spent in ``policy.act`` alone (its
  windows and forward passes), a bound on the rollout however the env stepping overlaps.

The goal is rollout >= 0.7 of raw.  Without ``--run`` a cpu-scale SDT is trained for a few
steps on the BallRun ``--data-preset`` dataset in $SDT_DATA_DIR (its weights do not
matter to the speed: BallRun episodes always run to the time limit).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sdt.data.envs import make_env  # noqa: E402
from sdt.data.episodes import EnvPool  # noqa: E402
from sdt.evaluate import EvalConfig, evaluate, load_policy, rollout  # noqa: E402
from sdt.train import TrainConfig, train  # noqa: E402


def raw_rate(task: str, episodes: int, seed: int = 0) -> float:
    """Env steps/s of `episodes` whole episodes on random actions, in this process."""
    env = make_env(task, seed)
    rng = np.random.default_rng(seed)
    steps, t = 0, time.perf_counter()
    for e in range(episodes):
        env.reset(seed=seed, options={"episode_index": e})
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            steps += 1
            done = term or trunc
    env.close()
    return steps / (time.perf_counter() - t)


def pool_rate(task: str, episodes: int, workers: int) -> float:
    """Env steps/s of lock-step episodes through EnvPool (all slots at once), no policy."""
    with EnvPool(task, workers, slots=episodes) as pool:
        obs = pool.reset({i: (0, i) for i in range(episodes)})
        act_dim = make_env(task).action_space.shape
        rng = np.random.default_rng(0)
        active, steps, t = set(obs), 0, time.perf_counter()
        while active:
            out = pool.step({i: rng.uniform(-1, 1, act_dim).astype(np.float32) for i in sorted(active)})
            steps += len(out)
            active -= {i for i, r in out.items() if r[2] or r[3]}
        return steps / (time.perf_counter() - t)


def timed_act(policy) -> list:
    """Make `policy.act` add its wall time to the returned one-element list."""
    act, spent = policy.act, [0.0]

    def timed(*args, **kwargs):
        t = time.perf_counter()
        out = act(*args, **kwargs)
        spent[0] += time.perf_counter() - t
        return out

    policy.act = timed
    return spent


def eval_rates(run: Path, episodes: int, workers: int):
    """(whole `evaluate` call, its rollouts once the envs exist, the policy alone) in env steps/s.

    The first number is what `sdt eval` gives: it includes starting the workers and
    building an env per slot (each pybullet env takes a few tenths of a second).  The
    second is the lock-step rollout of a second seed in the same pool.  The third is
    that rollout's steps over the time its process spent choosing actions (the policy's
    windows and forward passes): the rollout can be no faster, however well the env
    stepping overlaps with it."""
    cfg = EvalConfig(episodes=episodes, seeds=(0,), workers=workers)
    res = evaluate(run, cfg, progress=False)
    whole = sum(e["length"] for e in res["episodes"]) / res["wall_s"]
    policy = load_policy(run)
    spent = timed_act(policy)
    with EnvPool("BallRun", workers, slots=episodes, reset_noise=cfg.reset_noise) as pool:
        rollout(policy, cfg, 0, pool, list(range(episodes)))  # builds the envs
        spent[0] = 0.0
        t = time.perf_counter()
        records = rollout(policy, cfg, 1, pool, list(range(episodes)))
        steps = sum(r["length"] for r in records)
        steady = steps / (time.perf_counter() - t)
    return whole, steady, steps / spent[0]


def trained_run(data_preset: str, where: Path) -> Path:
    cfg = TrainConfig(task="BallRun", data_preset=data_preset, steps=20, run_dir=str(where / "run"),
                      log_every=20, checkpoint_every=20)
    return train(cfg, progress=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=None, help="a run directory of `sdt train` (default: train one)")
    ap.add_argument("--data-preset", default="small", help="BallRun dataset for the fresh run")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per measurement (eval batches up to 16)")
    ap.add_argument("--workers", default="1,2", help="env worker processes, comma-separated")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the policy")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {os.cpu_count()} cores, load average {load:.1f} at the start, "
          f"{args.episodes} episodes, {args.threads} policy thread(s), fastest of {args.rounds} rounds")
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run or trained_run(args.data_preset, Path(tmp))
        task = "BallRun"
        print("| workers | raw env steps/s (1 process) | pool steps/s | sdt eval steps/s (with start-up) "
              "| rollout steps/s (envs built) | rollout / raw | rollout / pool | policy-bound steps/s "
              "| policy-bound / raw |")
        print("|---|---|---|---|---|---|---|---|---|")
        for workers in [int(w) for w in args.workers.split(",")]:
            best = {"raw": 0.0, "pool": 0.0, "whole": 0.0, "steady": 0.0, "policy": 0.0}
            for _ in range(args.rounds):  # interleaved, so that a busy spell hits all of them alike
                best["raw"] = max(best["raw"], raw_rate(task, max(2, args.episodes // 4)))
                best["pool"] = max(best["pool"], pool_rate(task, args.episodes, workers))
                for key, rate in zip(("whole", "steady", "policy"), eval_rates(run, args.episodes, workers)):
                    best[key] = max(best[key], rate)
            print(f"| {workers} | {best['raw']:.0f} | {best['pool']:.0f} | {best['whole']:.0f} | {best['steady']:.0f} "
                  f"| {best['steady'] / best['raw']:.2f} | {best['steady'] / best['pool']:.2f} "
                  f"| {best['policy']:.0f} | {best['policy'] / best['raw']:.2f} |", flush=True)

if __name__ == "__main__":
    main()
