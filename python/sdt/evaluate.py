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
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Deque, Dict, List, Optional, Tuple

import numpy as np
import stlrob
import torch

from .algos.conditioning import TOKENS, Online
from .algos.registry import Histories, restore_learner
from .config import arg
from .data.episodes import EnvPool, EpisodeRecorder
from .data.relabel import TARGET_SUFFIX_FLOOR
from .data.tasks import get_task
from .errors import CheckpointError
from .io import atomic_savez, load_checkpoint

SCHEDULES = ("fixed", "linear", "mean", "max")
TARGET_SOURCES = ("data", "margin", "paper")
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never reuse the collection seeds


@dataclass
class EvalConfig:
    """Arguments of `sdt eval`."""

    episodes: int = arg(20, "episodes per seed (the paper: 20)")
    seeds: Tuple[int, ...] = arg((0, 1, 2), "rollout seeds: environment and action sampling (the paper: 3)")
    workers: int = arg(2, "env worker processes")
    target_return: Optional[float] = arg(None, "target return (default: from --targets)")
    target_suffix: Optional[float] = arg(None, "target suffix (default: from --targets)")
    targets: str = arg("data", "default targets: the training data's best safe episodes (data), the best of "
                       "those that kept a margin (margin) or paper Appendix A (paper)",
                       choices=TARGET_SOURCES)
    schedule: str = arg("fixed", "target suffix over time (Section 5.4)", choices=SCHEDULES)
    target_cost: float = arg(0.0, "cost-to-go target of cost-conditioned baselines")
    sample: bool = arg(False, "sample actions from the policy (Algorithm 1 as written) instead of taking its "
                       "mean action (the authors' OSRL evaluation)", flag="--sample", action="store_true")
    reset_noise: float = arg(0.3, "Run tasks: seeded uniform offset (metres, in x and y) of each episode's start, "
                             "whose own spread is 1 cm; 0 for the env's own starts")


# ---------------------------------------------------------------------------- policies


class Policy:
    """A trained algorithm ready to act: its learner and the run's metadata."""

    def __init__(self, learner, meta: dict):
        self.learner, self.meta = learner, meta
        self.algo, self.norm = learner.algo, learner.norm

    @property
    def context(self) -> int:
        return self.learner.context

    @property
    def act_dim(self) -> int:
        return int(self.meta["dims"]["action"])

    def act(self, h: Histories, rows: np.ndarray, t: int, generator: torch.Generator, deterministic: bool):
        return self.learner.act(h, rows, t, generator, deterministic)


def load_policy(path, device: str = "cpu") -> Policy:
    """A policy from a run directory or a checkpoint file."""
    path = Path(path)
    ckpt = path / "checkpoint.pt" if path.is_dir() else path
    ck = load_checkpoint(ckpt, ("model", "meta"))
    try:
        meta = json.loads(ck["meta"])
        return Policy(restore_learner(meta, ck["model"], device), meta)
    except (TypeError, ValueError, KeyError, RuntimeError) as err:
        msg = f"{ckpt}: not a checkpoint of sdt train ({type(err).__name__}: {err})"
        raise CheckpointError(msg) from None


# ---------------------------------------------------------------------------- rollouts


def default_targets(task, meta: dict, source: str = "data"):
    """(target return, target suffix): the training data's (`data`:
    sdt.data.relabel.data_targets; `margin`: sdt.data.relabel.margin_targets) or the
    paper's per task (Appendix A, and the fallback when the data have no such episodes)."""
    if source not in TARGET_SOURCES:
        msg = f"targets must be one of {TARGET_SOURCES}, got {source!r}"
        raise ValueError(msg)
    if source == "margin":
        data = meta.get("margin_targets") or _margin_targets_of_training_data(meta)
        if data.get("return") is not None:
            return data["return"], data["suffix"]
    data = meta.get("targets") or {}
    if source == "data" and data.get("return") is not None:
        # runs trained before the floor was raised hold max(median, 0.01): floor it again
        return data["return"], max(data["suffix"], TARGET_SUFFIX_FLOOR)
    return task.target_reward, task.target_suffix


def _margin_targets_of_training_data(meta: dict) -> dict:
    """margin_targets of a run trained before they were recorded, from its training data
    (relabeled as it was trained: cached); the data must still be the run's."""
    from .data.dataset import load_dataset
    from .data.relabel import margin_targets, relabel

    cfg = meta["train"]
    ds = load_dataset(meta["task"], preset=cfg["data_preset"], path=cfg.get("dataset"), root=cfg.get("data_dir"))
    was = meta["dataset"]
    if (ds.num_episodes, ds.num_transitions) != (was["episodes"], was["transitions"]):
        msg = (f"the run was trained on {was['episodes']} episodes ({was['transitions']} steps), "
               f"the data now hold {ds.num_episodes} ({ds.num_transitions}): retrain it or give the targets")
        raise CheckpointError(msg)
    return margin_targets(relabel(ds, spec=meta["spec"], crash_violates=bool(cfg.get("crash_violates", False))))


def resolve_targets(task, meta: dict, cfg: "EvalConfig") -> Tuple[float, float]:
    """(target return, target suffix) of an evaluation: the given ones, else the defaults."""
    target_return, target_suffix = default_targets(task, meta, cfg.targets)
    return (target_return if cfg.target_return is None else cfg.target_return,
            target_suffix if cfg.target_suffix is None else cfg.target_suffix)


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


def rollout(policy: Policy, cfg: EvalConfig, seed: int, pool: EnvPool, episodes: List[int]) -> List[dict]:
    """Run `episodes` (indices) of one seed in parallel; one record per episode."""
    meta, norm = policy.meta, policy.norm
    task = get_task(meta["task"])
    monitor = stlrob.compile(meta["spec"])
    T = task.episode_length
    n = len(episodes)
    slots = list(range(n))
    target_return, target_suffix = resolve_targets(task, meta, cfg)
    schedule = suffix_schedule(cfg.schedule, target_suffix, T, meta.get("safe_suffix"))
    tokens = [TOKENS[k] for k in policy.algo.tokens]
    h = Histories(n, T, len(norm.state_mean), policy.act_dim, policy.algo.tokens)
    obs = pool.reset({i: (EVAL_SEED_OFFSET + seed, int(e)) for i, e in zip(slots, episodes)})
    recs = [EpisodeRecorder(task, obs[i]) for i in slots]
    for i in slots:
        h.obs[i, 0] = obs[i]
    mons = [monitor.online() for _ in slots]
    sig_rows: List[list] = [[] for _ in slots]
    gen = torch.Generator().manual_seed(int(seed) * 7919 + int(episodes[0]))
    active = np.ones(n, bool)
    ret = np.zeros(n)
    cost_sum = np.zeros(n)
    prefix = np.full(n, np.inf)  # robustness of the empty past
    monitor_time = 0.0
    needs_cost = any(token.needs_cost for token in tokens)

    def begin(group: np.ndarray, t: int):
        """Choose the actions of the group's active episodes at step t and start the step."""
        rows = group[active[group]]
        if rows.size == 0:
            return None
        now = Online(norm, schedule[t], prefix[rows], target_return, ret[rows], cfg.target_cost, cost_sum[rows], T - t)
        for token in tokens:  # the conditioning of step t
            h.cond[token.name][rows, t] = token.online(now)
        actions = policy.act(h, rows, t, gen, deterministic=not cfg.sample)
        pool.step_async({int(i): a for i, a in zip(rows, actions)})
        return t, rows, actions

    def finish(t: int, rows: np.ndarray, actions: np.ndarray) -> None:
        nonlocal monitor_time
        results = pool.step_wait()
        for j, i in enumerate(rows):
            o, r, term, trunc, info = results[int(i)]
            recs[i].step(actions[j], o, r, term, trunc, info)
            h.actions[i, t] = actions[j]
            h.obs[i, t + 1] = o
            h.rewards[i, t] = r
            ret[i] += r
            signals = recs[i].signals(last=True)
            sample = [float(signals[name][0]) for name in monitor.signals]
            sig_rows[i].append(sample)
            t0 = time.perf_counter()
            prefix[i] = mons[i].push(np.asarray(sample))
            monitor_time += time.perf_counter() - t0
            if needs_cost:
                cost_sum[i] = float(recs[i].relabel_cost().sum())
            h.length[i] = t + 1
            if term or trunc:
                active[i] = False

    # Two groups of episodes in turn: while the workers step one, this process chooses
    # the actions of the other, so that the policy's time and the env's overlap.
    groups = [g for g in (np.arange(0, n, 2), np.arange(1, n, 2)) if g.size]
    in_flight: Deque[tuple] = deque()
    t_start = time.perf_counter()
    for t in range(T):
        if not active.any():
            break
        for g, group in enumerate(groups):
            while any(job[0] == g for job in in_flight):  # the group's last step first (replies come in order)
                finish(*in_flight.popleft()[1:])
            started = begin(group, t)
            if started is not None:
                in_flight.append((g, *started))
    while in_flight:
        finish(*in_flight.popleft()[1:])
    wall = time.perf_counter() - t_start
    records = []
    lo, hi = meta["reward_range"]
    for i, e in zip(slots, episodes):
        rec = recs[i]
        robustness = monitor.robustness(np.asarray(sig_rows[i])) if sig_rows[i] else float("nan")
        records.append({
            "seed": int(seed), "episode": int(e), "length": int(h.length[i]), "return": float(ret[i]),
            "normalized_return": float((ret[i] - lo) / (hi - lo)) if hi > lo else float("nan"),
            "cost": float(rec.relabel_cost().sum()), "cost_exact": float(rec.relabel_cost("exact").sum()),
            "env_cost": float(sum(rec.costs)),
            "robustness": float(robustness), "satisfied": bool(robustness > 0),
            "terminated": bool(rec.terminated),  # the env ended it early (a drone flipped over, an ant fell)
            "signals": np.asarray(sig_rows[i], dtype=np.float64).reshape(-1, len(monitor.signals)),
        })
    for r in records:
        r["monitor_share"] = monitor_time / max(wall, 1e-9)
    return records


def evaluate(policy_or_path, cfg: Optional[EvalConfig] = None, progress: bool = True,
             traces: bool = False) -> dict:
    """All seeds x episodes; returns {"summary": ..., "episodes": [...], "config": ...}.
    With `traces`, also "traces": {"names": the spec's signals, "signals": one (T, n)
    array per episode, in the order of "episodes"}: what the monitor saw."""
    cfg = cfg or EvalConfig()
    policy = policy_or_path if isinstance(policy_or_path, Policy) else load_policy(policy_or_path)
    task = get_task(policy.meta["task"])
    n_parallel = max(1, min(cfg.episodes, 2 * cfg.workers * 4))
    records: List[dict] = []
    t0 = time.perf_counter()
    with EnvPool(task.name, cfg.workers, slots=n_parallel, reset_noise=cfg.reset_noise) as pool:
        for seed in cfg.seeds:
            for start in range(0, cfg.episodes, n_parallel):
                eps = list(range(start, min(cfg.episodes, start + n_parallel)))
                records += rollout(policy, cfg, seed, pool, eps)
    signals = [r.pop("signals") for r in records]
    target_return, target_suffix = resolve_targets(task, policy.meta, cfg)
    out = {"config": {**asdict(cfg), "seeds": list(cfg.seeds)}, "task": task.name, "algo": policy.algo.name,
           "targets": {"return": target_return, "suffix": target_suffix},
           "data_fingerprint": policy.meta["dataset"].get("fingerprint"),  # None: trained before it was kept
           "summary": summarize(records), "episodes": records, "wall_s": time.perf_counter() - t0}
    if traces:
        out["traces"] = {"names": list(stlrob.compile(policy.meta["spec"]).signals), "signals": signals}
    return out


def save_traces(path, result: dict) -> None:
    """Write the traces of an ``evaluate(..., traces=True)`` result to ``path`` (.npz,
    atomically; loads with ``allow_pickle=False``): ``signals`` (the episodes' rows,
    concatenated, columns ``names``), ``lengths``, ``seed``, ``episode``, ``robustness``
    and ``task``."""
    tr, eps = result["traces"], result["episodes"]
    atomic_savez(path, {
        "task": np.array(result["task"]), "names": np.array(tr["names"]),
        "lengths": np.array([len(x) for x in tr["signals"]]), "signals": np.concatenate(tr["signals"]),
        "seed": np.array([e["seed"] for e in eps]), "episode": np.array([e["episode"] for e in eps]),
        "robustness": np.array([e["robustness"] for e in eps])})


#: Rollout seed of the periodic evaluations during training: disjoint from the seeds the
#: experiments report (0, 1, 2), so that a budget read off a learning curve is not chosen
#: on the episodes it is then evaluated on.
VALIDATION_SEED = 100


def periodic_eval(episodes: int = 4) -> Callable[[Path], Dict[str, float]]:
    """For `sdt.train.train(eval_callback=...)`: a few episodes of the last checkpoint, the
    validation seed, one env worker (evaluating beside training on 2 cores slowed it 5x,
    so training waits)."""

    def run_eval(run: Path) -> Dict[str, float]:
        cfg = EvalConfig(episodes=episodes, seeds=(VALIDATION_SEED,), workers=1)
        s = evaluate(run, cfg, progress=False)["summary"]
        return {k: s[k] for k in ("reward", "cost", "rate", "robustness", "ended_early")}

    return run_eval


def summarize(records: List[dict]) -> dict:
    """Mean over all episodes; std over all episodes and over the per-seed means."""
    seeds = sorted({r["seed"] for r in records})
    out = {"episodes": len(records), "seeds": len(seeds)}
    for key, name in (("normalized_return", "reward"), ("cost", "cost"), ("satisfied", "rate"),
                      ("return", "return"), ("robustness", "robustness")):
        v = np.array([float(r[key]) for r in records])
        per_seed = [np.mean([float(r[key]) for r in records if r["seed"] == s]) for s in seeds]
        out[name] = float(np.mean(v))
        out[f"{name}_std"] = float(np.std(v))
        out[f"{name}_seed_std"] = float(np.std(per_seed))
    out["monitor_share"] = float(np.mean([r["monitor_share"] for r in records]))
    out["trajectories"] = distinct_trajectories(records)
    out["ended_early"] = ended_early(records)
    return out


def ended_early(episodes: List[dict], episode_length: Optional[int] = None) -> int:
    """Episodes the env ended before its time limit (a drone that flipped over, an ant that fell).
    The spec is judged on what was flown, so such an episode can count as satisfied.
    Records written before ``terminated`` was kept count as ended early when shorter than
    ``episode_length``."""
    return sum(bool(e["terminated"]) if "terminated" in e else
               episode_length is not None and int(e["length"]) < episode_length for e in episodes)


def distinct_trajectories(episodes: List[dict]) -> int:
    """Episodes that differ in return (rounded to 1) or robustness (rounded to 0.001, 1 cm
    in observation units): with mean actions, episodes whose starts differ by less than a
    centimetre are practically one trajectory, and a rate over them is a rate over fewer samples."""
    return len({(round(float(e["return"])), round(float(e["robustness"]), 3)) for e in episodes})


def format_table(rows: List[dict], title: str = "") -> str:
    """Markdown table of summaries: name, reward, cost, rate (mean +- std)."""
    lines = [title] if title else []
    lines += ["| method | normalized reward | cost | satisfaction rate | trajectories / episodes | ended early |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        s = r["summary"]
        lines.append(f"| {r['name']} | {s['reward']:.2f} ± {s['reward_std']:.2f} "
                     f"| {s['cost']:.2f} ± {s['cost_std']:.2f} "
                     f"| {s['rate']:.2f} ± {s['rate_seed_std']:.2f} | {s['trajectories']} / {s['episodes']} "
                     f"| {s['ended_early']} |")
    return "\n".join(lines)
