"""`sdt eval`: roll trained policies out in the environment (paper Algorithm 1).

At every step the prefix token comes from stlrob's online monitor fed with the signals
of the states seen so far, the target suffix from a schedule, the return-to-go is the
target return minus the rewards received, and the last K steps form the input.  Episodes
run in env worker processes; the policy is batched across them.  Metrics (paper Section
5): normalized reward, cumulative relabeled cost and the satisfaction rate (robustness
of the whole episode > 0), mean and standard deviation over seeds x episodes.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

import stlrob

from .model import DecisionTransformer, MLPPolicy, ModelConfig
from .sequences import Normalizer
from .tasks import get_task
from .train import ALGOS, load_checkpoint

SCHEDULES = ("fixed", "linear", "mean", "max")
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never reuse the collection seeds


@dataclass
class EvalConfig:
    """Arguments of `sdt eval`."""

    episodes: int = 20  # episodes per seed (the paper: 20)
    seeds: Sequence[int] = (0, 1, 2)  # rollout seeds: environment and action sampling (the paper: 3)
    workers: int = 2  # env worker processes
    target_return: Optional[float] = None  # default: from `targets`
    target_suffix: Optional[float] = None  # default: from `targets`
    targets: str = "data"  # defaults: "data" (the training data's best safe episodes) or "paper" (Appendix A)
    schedule: str = "fixed"  # target suffix over time: fixed, linear, mean or max (Section 5.4)
    target_cost: float = 0.0  # cost-to-go target of cost-conditioned baselines
    sample: bool = True  # sample actions as Algorithm 1 does; False: the mean action (OSRL's evaluation)


# ---------------------------------------------------------------------------- policies


def load_policy(path, device: str = "cpu"):
    """A policy from a run directory or a checkpoint file."""
    path = Path(path)
    ckpt = path / "checkpoint.pt" if path.is_dir() else path
    if not ckpt.is_file():
        msg = f"no checkpoint at {ckpt}"
        raise FileNotFoundError(msg)
    ck = load_checkpoint(ckpt)
    meta = json.loads(ck["meta"])
    algo = ALGOS[meta["algo"]["name"]]
    norm = Normalizer(**meta["normalizer"])
    if algo.kind == "transformer":
        model = DecisionTransformer(ModelConfig(**meta["model"]))
    elif algo.kind == "agent":
        from .train import AGENTS

        model = AGENTS[algo.name](meta["dims"]["state"], meta["dims"]["action"], meta["train"]["scale"], None)
    else:
        model = MLPPolicy(meta["dims"]["state"], meta["dims"]["action"], cond_dim=len(algo.tokens))
    model.load_state_dict(ck["model"])
    model.to(device).eval()
    return Policy(model, algo, norm, meta, device)


class Policy:
    """Batched action selection from per-episode histories (see `Histories`)."""

    def __init__(self, model, algo, norm: Normalizer, meta: dict, device: str = "cpu"):
        self.model, self.algo, self.norm, self.meta, self.device = model, algo, norm, meta, torch.device(device)

    @property
    def context(self) -> int:
        return self.model.cfg.context if self.algo.kind == "transformer" else 1

    @property
    def act_dim(self) -> int:
        return int(self.meta["dims"]["action"])

    @torch.no_grad()
    def act(self, h: "Histories", rows: np.ndarray, t: int, generator: torch.Generator, deterministic: bool):
        """Actions of episodes `rows` at step t (all at the same step)."""
        if self.algo.kind == "agent":
            return self.model.act(torch.from_numpy(self.norm.states(h.obs[rows, t])).to(self.device)).cpu().numpy()
        if self.algo.kind == "mlp":
            states = torch.from_numpy(self.norm.states(h.obs[rows, t])).to(self.device)
            cond = None
            if self.algo.tokens:
                cond = torch.from_numpy(np.stack([h.cond[k][rows, t] for k in self.algo.tokens], 1)).to(self.device)
            return self.model(states, cond).cpu().numpy()
        K = self.model.cfg.context
        lo = max(0, t - K + 1)
        pad = K - (t - lo + 1)  # the context is left-padded at the start of an episode

        def window(a: np.ndarray) -> torch.Tensor:  # (B, n, ...) -> (B, K, ...)
            if pad:
                a = np.concatenate([np.zeros((a.shape[0], pad) + a.shape[2:], dtype=a.dtype), a], axis=1)
            return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

        B = len(rows)
        states = window(self.norm.states(h.obs[rows, lo:t + 1]))
        actions = window(h.actions[rows, lo:t + 1])
        valid = window(np.ones((B, t - lo + 1), bool))
        timesteps = window(np.broadcast_to(np.arange(lo, t + 1), (B, t - lo + 1)).astype(np.int64))
        cond = {k: window(h.cond[k][rows, lo:t + 1]) for k in self.algo.tokens}
        mean, log_std = self.model(cond, states, actions, timesteps, valid)
        mean, log_std = mean[:, -1], log_std[:, -1]  # the current step
        if not self.algo.stochastic or deterministic:
            return torch.tanh(mean).cpu().numpy()
        u = mean + log_std.exp() * torch.randn(mean.shape, generator=generator).to(mean.device)
        return torch.tanh(u).cpu().numpy()


# ---------------------------------------------------------------------------- histories


class Histories:
    """Everything observed in a batch of episodes, indexed [episode, step]."""

    def __init__(self, n: int, T: int, obs_dim: int, act_dim: int, tokens):
        self.obs = np.zeros((n, T + 1, obs_dim), np.float32)
        self.actions = np.zeros((n, T + 1, act_dim), np.float32)
        self.cond = {k: np.zeros((n, T + 1), np.float32) for k in tokens}
        self.rewards = np.zeros((n, T), np.float64)
        self.length = np.zeros(n, np.int64)


# ---------------------------------------------------------------------------- env workers


def _worker(conn, task_name: str):
    from .envs import make_env

    envs = {}
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                out = []
                for slot, seed, episode in arg:
                    if slot not in envs:
                        envs[slot] = make_env(task_name, seed)
                    obs, info = envs[slot].reset(seed=seed, options={"episode_index": episode})
                    out.append(obs)
                conn.send(out)
            elif cmd == "step":
                out = []
                for slot, action in arg:
                    obs, r, term, trunc, info = envs[slot].step(action)
                    out.append((obs, float(r), bool(term), bool(trunc), _info_scalars(info)))
                conn.send(out)
            elif cmd == "close":
                break
    finally:
        for env in envs.values():
            env.close()
        conn.close()


def _info_scalars(info: dict) -> Dict[str, float]:
    return {k: float(v) for k, v in info.items() if isinstance(v, (int, float, bool, np.floating, np.integer))}


class EnvPool:
    """`slots` environments of one task spread over `workers` processes."""

    def __init__(self, task_name: str, slots: int, workers: int):
        ctx = mp.get_context("spawn")
        self.workers = max(1, min(workers, slots))
        self.owner = [i % self.workers for i in range(slots)]
        self.conns, self.procs = [], []
        for _ in range(self.workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, task_name), daemon=True)
            p.start()
            self.conns.append(parent)
            self.procs.append(p)

    def _scatter(self, cmd: str, items: Dict[int, object]):
        per = [[] for _ in range(self.workers)]
        for slot, payload in items.items():
            per[self.owner[slot]].append((slot, payload))
        for w, batch in enumerate(per):
            if batch:
                self.conns[w].send((cmd, [(s, *p) if cmd == "reset" else (s, p) for s, p in batch]))
        out = {}
        for w, batch in enumerate(per):
            if batch:
                for (slot, _), res in zip(batch, self.conns[w].recv()):
                    out[slot] = res
        return out

    def reset(self, requests: Dict[int, tuple]):
        return self._scatter("reset", requests)

    def step(self, actions: Dict[int, np.ndarray]):
        return self._scatter("step", actions)

    def close(self):
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------- rollouts


def default_targets(task, meta: dict, source: str = "data"):
    """(target return, target suffix): the paper's per task (Appendix A), or the training
    data's (sdt.train.data_targets), falling back to the paper's without safe episodes."""
    if source not in ("data", "paper"):
        msg = f"targets must be 'data' or 'paper', got {source!r}"
        raise ValueError(msg)
    data = meta.get("targets") or {}
    if source == "data" and data.get("return") is not None:
        return data["return"], data["suffix"]
    return task.target_reward, task.target_suffix


def suffix_schedule(kind: str, target: float, T: int, stats: Optional[dict] = None) -> np.ndarray:
    """Target suffix per step (raw robustness units), paper Section 5.4 / Figure 6."""
    if kind == "fixed":
        return np.full(T, target)
    if kind == "linear":  # rises linearly until it reaches the fixed target at the end
        return np.linspace(0.0, target, T)
    if kind in ("mean", "max"):
        values = np.asarray((stats or {}).get(kind, []), dtype=np.float64)
        if values.size == 0:
            msg = f"schedule {kind!r} needs the safe episodes' suffix statistics of the training data"
            raise ValueError(msg)
        return np.concatenate([values, np.full(max(0, T - values.size), values[-1])])[:T]
    msg = f"unknown schedule {kind!r}; choose from {SCHEDULES}"
    raise ValueError(msg)


def rollout(policy: Policy, cfg: EvalConfig, seed: int, pool: EnvPool, episodes: Sequence[int]) -> List[dict]:
    """Run `episodes` (indices) of one seed in parallel; one record per episode."""
    meta, norm = policy.meta, policy.norm
    task = get_task(meta["task"])
    monitor = stlrob.compile(meta["spec"])
    T = task.episode_length
    n = len(episodes)
    slots = list(range(n))
    target_return, target_suffix = default_targets(task, meta, cfg.targets)
    target_return = target_return if cfg.target_return is None else cfg.target_return
    target_suffix = target_suffix if cfg.target_suffix is None else cfg.target_suffix
    schedule = suffix_schedule(cfg.schedule, target_suffix, T, meta.get("safe_suffix"))
    h = Histories(n, T, len(norm.state_mean), policy.act_dim, policy.algo.tokens)
    env_seed = EVAL_SEED_OFFSET + seed
    obs = pool.reset({i: (env_seed, int(e)) for i, e in zip(slots, episodes)})
    for i in slots:
        h.obs[i, 0] = obs[i]
    mons = [monitor.online() for _ in slots]
    comps: List[Dict[str, list]] = [dict() for _ in slots]
    sig_rows: List[list] = [[] for _ in slots]
    gen = torch.Generator().manual_seed(int(seed) * 7919 + int(episodes[0]))
    active = np.ones(n, bool)
    ret = np.zeros(n)
    cost_sum = np.zeros(n)
    prefix_now = np.full(n, norm.clip, np.float32)  # the empty past at t = 0
    monitor_time = 0.0
    t_start = time.perf_counter()
    for t in range(T):
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        for k in policy.algo.tokens:  # the conditioning of step t
            if k == "suffix":
                h.cond[k][rows, t] = norm.robustness(schedule[t])
            elif k == "prefix":
                h.cond[k][rows, t] = prefix_now[rows]
            elif k == "rtg":
                h.cond[k][rows, t] = norm.returns(target_return - ret[rows])
            elif k == "ctg":
                h.cond[k][rows, t] = norm.costs(cfg.target_cost - cost_sum[rows])
            elif k == "reward_prefix":
                h.cond[k][rows, t] = norm.returns(ret[rows])
            elif k == "avg_reward":  # RvS: the target's mean reward over the remaining steps
                h.cond[k][rows, t] = norm.returns((target_return - ret[rows]) / (T - t))
        actions = policy.act(h, rows, t, gen, deterministic=not cfg.sample)
        results = pool.step({int(i): a for i, a in zip(rows, actions)})
        for j, i in enumerate(rows):
            o, r, term, trunc, info = results[int(i)]
            h.actions[i, t] = actions[j]
            h.obs[i, t + 1] = o
            h.rewards[i, t] = r
            ret[i] += r
            for key in ("cost_outside_bounds", "cost_velocity_violation", "cost", "hazard_clearance", "height_margin"):
                if key in info:
                    comps[i].setdefault(key, []).append(info[key])
            signals = task.signals(o[None], {k: np.asarray(v[-1:]) for k, v in comps[i].items()})
            sample = [float(signals[name][0]) for name in monitor.signals]
            sig_rows[i].append(sample)
            t0 = time.perf_counter()
            rho = mons[i].push(np.asarray(sample))
            monitor_time += time.perf_counter() - t0
            prefix_now[i] = norm.robustness(rho)
            if policy.algo.tokens and "ctg" in policy.algo.tokens:
                so_far = {k: np.asarray(v) for k, v in comps[i].items()}
                cost_sum[i] = float(task.relabel_cost(so_far).sum())
            h.length[i] = t + 1
            if term or trunc:
                active[i] = False
    wall = time.perf_counter() - t_start
    records = []
    lo, hi = meta["reward_range"]
    for i, e in zip(slots, episodes):
        c = {k: np.asarray(v) for k, v in comps[i].items()}
        robustness = monitor.robustness(np.asarray(sig_rows[i])) if sig_rows[i] else float("nan")
        records.append({
            "seed": int(seed), "episode": int(e), "length": int(h.length[i]), "return": float(ret[i]),
            "normalized_return": float((ret[i] - lo) / (hi - lo)) if hi > lo else float("nan"),
            "cost": float(task.relabel_cost(c).sum()), "cost_exact": float(task.relabel_cost(c, rule="exact").sum()),
            "env_cost": float(sum(c.get("cost", c.get("cost_outside_bounds", [])))),
            "robustness": float(robustness), "satisfied": bool(robustness > 0),
        })
    for r in records:
        r["monitor_share"] = monitor_time / max(wall, 1e-9)
    return records


def evaluate(policy_or_path, cfg: EvalConfig = EvalConfig(), progress: bool = True) -> dict:
    """All seeds x episodes; returns {"summary": ..., "episodes": [...], "config": ...}."""
    policy = policy_or_path if isinstance(policy_or_path, Policy) else load_policy(policy_or_path)
    task = get_task(policy.meta["task"])
    n_parallel = max(1, min(cfg.episodes, 2 * cfg.workers * 4))
    records: List[dict] = []
    t0 = time.perf_counter()
    with EnvPool(task.name, n_parallel, cfg.workers) as pool:
        for seed in cfg.seeds:
            for start in range(0, cfg.episodes, n_parallel):
                eps = list(range(start, min(cfg.episodes, start + n_parallel)))
                records += rollout(policy, cfg, seed, pool, eps)
    out = {"config": {**asdict(cfg), "seeds": list(cfg.seeds)}, "task": task.name, "algo": policy.algo.name,
           "summary": summarize(records), "episodes": records, "wall_s": time.perf_counter() - t0}
    return out


def summarize(records: List[dict]) -> dict:
    """Mean over all episodes; std over all episodes and over the per-seed means."""
    out = {"episodes": len(records)}
    seeds = sorted({r["seed"] for r in records})
    for key, name in (("normalized_return", "reward"), ("cost", "cost"), ("satisfied", "rate"),
                      ("return", "return"), ("robustness", "robustness")):
        v = np.array([float(r[key]) for r in records])
        per_seed = [np.mean([float(r[key]) for r in records if r["seed"] == s]) for s in seeds]
        out[name] = float(np.mean(v))
        out[f"{name}_std"] = float(np.std(v))
        out[f"{name}_seed_std"] = float(np.std(per_seed))
    out["monitor_share"] = float(np.mean([r["monitor_share"] for r in records]))
    return out


def format_table(rows: List[dict], title: str = "") -> str:
    """Markdown table of summaries: name, reward, cost, rate (mean +- std)."""
    lines = [title] if title else []
    lines += ["| method | normalized reward | cost | satisfaction rate | episodes |", "|---|---|---|---|---|"]
    for r in rows:
        s = r["summary"]
        lines.append(f"| {r['name']} | {s['reward']:.2f} ± {s['reward_std']:.2f} | {s['cost']:.2f} ± {s['cost_std']:.2f} "
                     f"| {s['rate']:.2f} ± {s['rate_seed_std']:.2f} | {s['episodes']} |")
    return "\n".join(lines)
