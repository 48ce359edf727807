"""STL relabeling of an offline dataset (paper Definition 1 and Section 5).

``relabel(dataset, spec=None, cost_rule="paper")`` returns, for every step,

* ``prefix[t]  = rho(s_0..s_t, 0, phi)`` and ``suffix[t] = rho(s_t..s_{T-1}, 0, phi)``
  of the step's episode (Definition 1), computed by ``stlrob``'s batch API on the
  dataset's ``signals`` (sample t is computed on s_{t+1}, see :mod:`sdt.tasks`);
* ``returns_to_go[t] = sum_{t' >= t} r_t'`` within the episode;
* ``relabeled_cost[t]``, the paper's ``c'_t`` (``cost_rule="paper"``) or the rule
  that matches the spec exactly (``"exact"``), see :meth:`sdt.tasks.Task.relabel_cost`;
* ``cost_to_go[t] = sum_{t' >= t} c'_t'``;

and for every episode its return, relabeled cost, ``robustness`` (rho at t = 0 of
the whole episode, i.e. ``suffix`` at its first step, which equals ``prefix`` at
its last step) and ``satisfied = robustness > 0``, plus the reward normalization
range of paper Section 5: the min and max episode return among the episodes that
satisfy the spec.

With ``crash_violates``, an episode that the env ended before its time limit (a drone
that flipped over, an ant that fell: ``terminals``) violates the spec however it flew:
its suffix at every step and its prefix at its last step are capped at
:data:`CRASH_ROBUSTNESS`.  That is the robustness of ``phi & G(alive)`` for a signal
``alive`` that is never binding in flight and is ``CRASH_ROBUSTNESS`` at the step that
ended the episode.  By default (Definition 1 as written) an episode is judged on what it flew,
so a drone that flips inside the circle satisfies a Circle spec with a wide margin.

The result is a function of (signals, rewards, cost components, episode lengths,
spec, rule, crash_violates and, with it, the terminals) only and is cached on disk
under ``<data_dir>/relabel/`` by a hash of exactly those inputs (atomic writes), so a
second call with the same data and spec is a file read.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from ..io import PathLike, atomic_savez
from .dataset import Dataset, data_dir
from .tasks import RELABEL_WINDOW, get_task

__all__ = ["Relabeled", "relabel", "relabel_costs", "episode_to_go", "run_lengths", "cache_key", "RELABEL_VERSION",
           "CRASH_ROBUSTNESS", "TARGET_SUFFIX_FLOOR", "data_targets", "margin_targets"]

#: Bump when the meaning of a cached field changes.
RELABEL_VERSION = 1
#: The robustness of a crash under ``crash_violates``: the token clip (docs/sdt.md,
#: "Conventions": robustness x 10, clipped to [-10, 10]), the worst a token can say.
CRASH_ROBUSTNESS = -1.0
COST_RULES = ("paper", "exact")
_STEP_FIELDS = ("prefix", "suffix", "returns_to_go", "relabeled_cost", "cost_to_go")
_EPISODE_FIELDS = ("episode_return", "episode_cost", "robustness", "satisfied")


@dataclass
class Relabeled:
    """Per-step and per-episode relabeling of one dataset."""

    task: str
    spec: str
    cost_rule: str
    key: str  #: cache key (hash of the inputs)
    prefix: np.ndarray  #: (N,) float64
    suffix: np.ndarray  #: (N,) float64
    returns_to_go: np.ndarray  #: (N,) float64
    relabeled_cost: np.ndarray  #: (N,) float64, 0./1.
    cost_to_go: np.ndarray  #: (N,) float64
    episode_return: np.ndarray  #: (E,) float64
    episode_cost: np.ndarray  #: (E,) float64, sum of relabeled cost
    robustness: np.ndarray  #: (E,) float64, suffix at the episode's first step
    satisfied: np.ndarray  #: (E,) bool
    reward_min: float  #: min episode return among satisfying episodes (nan if none)
    reward_max: float  #: max episode return among satisfying episodes (nan if none)
    crash_violates: bool = False  #: episodes the env ended early violate the spec
    from_cache: bool = False
    timings: Dict[str, float] = field(default_factory=dict)

    @property
    def reward_range(self):
        return (self.reward_min, self.reward_max)

    @property
    def satisfaction(self) -> float:
        return float(self.satisfied.mean()) if self.satisfied.size else float("nan")

    def normalize_return(self, value):
        """Paper Section 5: (R - r_min) / (r_max - r_min) over the satisfying episodes."""
        span = self.reward_max - self.reward_min
        return (np.asarray(value, dtype=np.float64) - self.reward_min) / (span if span > 0 else 1.0)


# ---------------------------------------------------------------------------- pieces


def run_lengths(flags: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``out[t]`` = consecutive True flags ending at t, counted within t's episode.

    Vectorized over all episodes (``starts``: first row of each episode)."""
    flags = np.asarray(flags, dtype=bool)
    n = flags.size
    t = np.arange(n, dtype=np.int64)
    brk = np.where(flags, np.int64(-1), t)
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size:
        brk[starts] = np.where(flags[starts], starts - 1, starts)
    return t - np.maximum.accumulate(brk)


def _first_in_episode(n: int, starts: np.ndarray) -> np.ndarray:
    first = np.zeros(n, dtype=bool)
    first[starts] = True
    return first


def _recovery_flags(flags, starts, lengths, rule: str, window: int = RELABEL_WINDOW) -> np.ndarray:
    runs = run_lengths(flags, starts)
    n = runs.size
    if rule == "paper":  # flags[t-window .. t-1] all True, within the episode
        prev = np.zeros(n, dtype=bool)
        prev[1:] = runs[:-1] >= window
        prev &= ~_first_in_episode(n, starts)
        return prev
    out = runs >= window + 1  # exact: violated on t-window .. t
    last = starts + lengths - 1
    out[last] |= flags[last]  # violated at the last step: no time left to recover
    return out


def relabel_costs(dataset: Dataset, rule: str = "paper") -> np.ndarray:
    """Per-step relabeled cost of every episode (vectorized :meth:`Task.relabel_cost`)."""
    if rule not in COST_RULES:
        msg = f"cost_rule must be one of {COST_RULES}, got {rule!r}"
        raise ValueError(msg)
    task = get_task(dataset.task)
    starts, lengths = dataset.episode_starts, dataset.episode_lengths

    def comp(name):
        if name == "cost":
            return dataset.costs > 0.5
        if name in dataset.cost_components:
            return dataset.cost_components[name] > 0.5
        signal = {"cost_outside_bounds": "bndry", "cost_velocity_violation": "vel"}[name]
        return dataset.signals[signal] <= 0  # same sign as the env's cost (docs/envs.md)

    if task.kind == "run":
        out = comp("cost_outside_bounds") | _recovery_flags(comp("cost_velocity_violation"), starts, lengths, rule)
    elif task.kind == "circle":
        out = _recovery_flags(comp("cost_outside_bounds"), starts, lengths, rule)
    else:
        out = _recovery_flags(comp("cost"), starts, lengths, rule)
    return out.astype(np.float64)


def episode_to_go(values: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``out[t] = sum of values[t .. end of t's episode]`` (float64)."""
    csum = np.concatenate([[0.0], np.cumsum(np.asarray(values, dtype=np.float64))])
    ends = np.repeat(starts + lengths, lengths)
    return csum[ends] - csum[:-1]


def _hash_array(h, name: str, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    h.update(f"|{name}:{a.dtype.str}{a.shape}|".encode())
    h.update(memoryview(a).cast("B"))


def cache_key(dataset: Dataset, spec: str, cost_rule: str, crash_violates: bool = False) -> str:
    """Hash of everything the relabeling depends on."""
    h = hashlib.blake2b(digest_size=16)
    fields = {"v": RELABEL_VERSION, "task": get_task(dataset.task).name, "spec": spec, "rule": cost_rule}
    if crash_violates:  # the keys of the default relabeling stay as they were
        fields["crash_violates"] = True
        _hash_array(h, "terminals", np.asarray(dataset.terminals, dtype=bool))
    h.update(json.dumps(fields, sort_keys=True).encode())
    _hash_array(h, "lengths", dataset.episode_lengths)
    _hash_array(h, "rewards", dataset.rewards)
    _hash_array(h, "costs", dataset.costs)
    for group, arrays in (("signals", dataset.signals), ("components", dataset.cost_components)):
        for name in sorted(arrays):
            _hash_array(h, f"{group}/{name}", arrays[name])
    return h.hexdigest()


# ---------------------------------------------------------------------------- relabel


def _compute(dataset: Dataset, spec: str, cost_rule: str, key: str, threads: Optional[int],
             crash_violates: bool = False) -> Relabeled:
    import stlrob

    timings = {}
    starts, lengths = dataset.episode_starts, dataset.episode_lengths
    t0 = time.perf_counter()
    monitor = stlrob.compile(spec)
    missing = [s for s in monitor.signals if s not in dataset.signals]
    if missing:
        msg = f"the spec uses signals {missing}; the dataset has {sorted(dataset.signals)}"
        raise KeyError(msg)
    sig = {s: dataset.signals[s] for s in monitor.signals}
    prefix = np.asarray(monitor.prefix_batch(sig, lengths=lengths, threads=threads), dtype=np.float64)
    suffix = np.asarray(monitor.suffix_batch(sig, lengths=lengths, threads=threads), dtype=np.float64)
    if crash_violates and starts.size:
        last = starts + lengths - 1
        crashed = np.asarray(dataset.terminals, dtype=bool)[last]
        suffix = np.where(np.repeat(crashed, lengths), np.minimum(suffix, CRASH_ROBUSTNESS), suffix)
        crash_step = np.zeros(prefix.shape, dtype=bool)
        crash_step[last[crashed]] = True
        prefix = np.where(crash_step, np.minimum(prefix, CRASH_ROBUSTNESS), prefix)
    timings["robustness_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cost = relabel_costs(dataset, cost_rule)
    rtg = episode_to_go(dataset.rewards, starts, lengths)
    ctg = episode_to_go(cost, starts, lengths)
    robustness = suffix[starts] if starts.size else np.zeros(0)
    satisfied = robustness > 0
    returns = rtg[starts] if starts.size else np.zeros(0)
    safe = returns[satisfied]
    timings["costs_and_to_go_s"] = time.perf_counter() - t0
    return Relabeled(
        task=get_task(dataset.task).name, spec=spec, cost_rule=cost_rule, key=key,
        prefix=prefix, suffix=suffix, returns_to_go=rtg, relabeled_cost=cost, cost_to_go=ctg,
        episode_return=returns, episode_cost=ctg[starts] if starts.size else np.zeros(0),
        robustness=robustness, satisfied=satisfied,
        reward_min=float(safe.min()) if safe.size else float("nan"),
        reward_max=float(safe.max()) if safe.size else float("nan"),
        crash_violates=crash_violates, timings=timings,
    )


def _save(r: Relabeled, path: Path) -> None:
    arrays = {k: getattr(r, k) for k in _STEP_FIELDS + _EPISODE_FIELDS}
    head = {k: getattr(r, k) for k in ("task", "spec", "cost_rule", "key", "reward_min", "reward_max",
                                       "crash_violates")}
    arrays["header"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    atomic_savez(path, arrays)


def _load(path: Path, key: str) -> Optional[Relabeled]:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            head = json.loads(bytes(z["header"]).decode())
            arrays = {k: z[k] for k in _STEP_FIELDS + _EPISODE_FIELDS}
    except (OSError, ValueError, KeyError, EOFError):
        return None
    if head.get("key") != key:
        return None
    return Relabeled(**head, **arrays, from_cache=True)


def relabel(
    dataset: Dataset,
    spec: Optional[str] = None,
    cost_rule: str = "paper",
    cache: bool = True,
    cache_dir: Optional[PathLike] = None,
    threads: Optional[int] = None,
    crash_violates: bool = False,
) -> Relabeled:
    """Relabel ``dataset`` with ``spec`` (default: the task's) and ``cost_rule``;
    ``crash_violates``: episodes the env ended early violate the spec (module docstring).

    ``cache``: read/write ``<cache_dir or data_dir()/relabel>/<Task>-<key>.npz``.
    ``threads``: stlrob worker threads (default: all cores).
    ``timings`` of the result split the wall time into ``robustness_s`` (stlrob),
    ``costs_and_to_go_s``, ``hash_s`` and ``cache_io_s``.
    """
    if cost_rule not in COST_RULES:
        msg = f"cost_rule must be one of {COST_RULES}, got {cost_rule!r}"
        raise ValueError(msg)
    task = get_task(dataset.task)
    spec = spec if spec is not None else dataset.manifest.get("spec", task.spec)
    if dataset.num_episodes == 0:
        msg = "the dataset has no episodes"
        raise ValueError(msg)
    t0 = time.perf_counter()
    key = cache_key(dataset, spec, cost_rule, crash_violates)
    hash_s = time.perf_counter() - t0
    path = None
    if cache:
        root = Path(cache_dir) if cache_dir is not None else data_dir() / "relabel"
        path = root / f"{task.name}-{key}.npz"
        t0 = time.perf_counter()
        hit = _load(path, key) if path.exists() else None
        if hit is not None:
            hit.timings = {"hash_s": hash_s, "cache_io_s": time.perf_counter() - t0}
            return hit
    out = _compute(dataset, spec, cost_rule, key, threads, crash_violates)
    out.timings["hash_s"] = hash_s
    if path is not None:
        t0 = time.perf_counter()
        _save(out, path)
        out.timings["cache_io_s"] = time.perf_counter() - t0
    return out


#: The smallest data target suffix: a margin inside the safe set.  Chosen on BallCircle
#: (validation seed, the 24k checkpoint's alignment grid at the data's target return:
#: rate 0.7 / 0.9 / 0.8 / 0.4 at target suffix 0.014 / 0.05 / 0.1 / 0.2; docs/results.md)
#: and applied unchanged to every task; on the data it is near the mean suffix of the
#: satisfying episodes (BallCircle 0.033, BallRun 0.054).
TARGET_SUFFIX_FLOOR = 0.05


def _median_pair(R: np.ndarray, S: np.ndarray, top: float):
    """The episodes (returns R, suffixes S) whose return is in the top `top` share of R:
    their mask, median return and median suffix."""
    best = R >= np.quantile(R, 1 - top)
    return best, float(np.median(R[best])), float(np.median(S[best]))


def data_targets(rl, top: float = 0.2, floor: float = TARGET_SUFFIX_FLOOR) -> dict:
    """Evaluation targets from the data, both from the same episodes: the satisfying
    episodes whose return is in the top `top` share of the satisfying returns.  The target
    return is their median return, the target suffix their median robustness (suffix at
    t = 0), floored at `floor` (a positive margin, :data:`TARGET_SUFFIX_FLOOR`).  So the
    pair asks for what those episodes did together, at least a margin inside the safe
    set.  The paper's per-task targets were chosen for DSRL's datasets (`--targets paper`)."""
    R, S = rl.episode_return[rl.satisfied], rl.robustness[rl.satisfied]
    if R.size == 0:
        return {"return": None, "suffix": None, "rule": "no satisfying episodes"}
    best, ret, suffix = _median_pair(R, S, top)
    return {"return": ret, "suffix": max(suffix, floor), "episodes": int(best.sum()),
            "rule": f"median return and median suffix (floored at {floor:g}) of the top {int(100 * top)}% "
                    f"(by return) of the satisfying episodes"}


def margin_targets(rl, top: float = 0.2, floor: float = TARGET_SUFFIX_FLOOR) -> dict:
    """Evaluation targets that some episodes of the data reached together (`--targets
    margin`): of the satisfying episodes whose robustness is at least `floor`, those whose
    return is in the top `top` share; their median return and median suffix.  Where the
    data's high-return episodes all end near the boundary (:func:`data_targets` then asks
    for a margin none of them kept), this pair has a lower return and lies in the data."""
    keep = rl.satisfied & (rl.robustness >= floor)
    if not keep.any():
        return {"return": None, "suffix": None, "rule": f"no satisfying episodes with suffix >= {floor:g}"}
    best, ret, suffix = _median_pair(rl.episode_return[keep], rl.robustness[keep], top)
    return {"return": ret, "suffix": suffix, "episodes": int(best.sum()),
            "rule": f"median return and median suffix of the top {int(100 * top)}% (by return) of the "
                    f"satisfying episodes with suffix >= {floor:g}"}
