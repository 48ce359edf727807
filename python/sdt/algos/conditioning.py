"""The conditioning tokens, each defined once: its offline array and its online update.

A token is a scalar per step that a policy is conditioned on.  ``offline(d)`` gives its
(N,) array for the training data and ``online(s)`` its value at one step of an
evaluation episode; both are normalized with the run's :class:`~sdt.algos.sequences.Normalizer`.
Conventions (docs/sdt.md): when the policy chooses a_t it has seen s_0..s_t, so its prefix
token is ``prefix[t-1]`` (+clip at t = 0, the empty past) and its suffix token ``suffix[t]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict

import numpy as np


@dataclass
class Offline:
    """What the offline arrays are made of (per step, N rows)."""

    norm: object  # the Normalizer
    relabeled: object  # sdt.data.relabel.Relabeled
    rewards: np.ndarray  # (N,) float64
    starts: np.ndarray  # (E,) first row of each episode
    lengths: np.ndarray  # (E,)
    remaining: np.ndarray  # (N,) steps left in the episode, this one included


@dataclass
class Online:
    """The state of a batch of evaluation episodes at step t (arrays over the batch)."""

    norm: object
    target_suffix: float  # the schedule's value at t (raw robustness)
    prefix: np.ndarray  # robustness of s_1..s_t by the online monitor (+inf at t = 0)
    target_return: float
    rewards: np.ndarray  # rewards received so far
    target_cost: float
    costs: np.ndarray  # relabeled cost so far
    remaining: int  # T - t


@dataclass(frozen=True)
class Token:
    name: str
    offline: Callable[[Offline], np.ndarray]
    online: Callable[[Online], np.ndarray]
    about: str
    needs_cost: bool = False  # the online update needs the relabeled cost so far


def shifted_prefix(prefix: np.ndarray, starts: np.ndarray, empty: float) -> np.ndarray:
    """prefix[t-1] within each episode, `empty` at each episode's first step."""
    out = np.empty_like(prefix)
    out[1:] = prefix[:-1]
    out[starts] = empty
    return out


def reward_prefix(rewards: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Sum of the rewards before step t within its episode (paper Appendix C)."""
    cum = np.cumsum(rewards, dtype=np.float64)
    before = cum - rewards
    episode_offset = np.repeat(before[starts], lengths)
    return before - episode_offset


TOKENS: Dict[str, Token] = {t.name: t for t in [
    Token("suffix", lambda d: d.norm.robustness(d.relabeled.suffix),
          lambda s: s.norm.robustness(s.target_suffix), "robustness of what is to come (target schedule)"),
    Token("prefix", lambda d: shifted_prefix(d.norm.robustness(d.relabeled.prefix), d.starts, d.norm.clip),
          lambda s: s.norm.robustness(s.prefix), "robustness of the past (the online monitor)"),
    Token("rtg", lambda d: d.norm.returns(d.relabeled.returns_to_go),
          lambda s: s.norm.returns(s.target_return - s.rewards), "return to go"),
    Token("ctg", lambda d: d.norm.costs(d.relabeled.cost_to_go),
          lambda s: s.norm.costs(s.target_cost - s.costs), "relabeled cost to go", needs_cost=True),
    Token("reward_prefix", lambda d: d.norm.returns(reward_prefix(d.rewards, d.starts, d.lengths)),
          lambda s: s.norm.returns(s.rewards), "rewards so far (paper Appendix C)"),
    Token("avg_reward", lambda d: d.norm.returns(d.relabeled.returns_to_go / d.remaining),
          lambda s: s.norm.returns((s.target_return - s.rewards) / s.remaining),
          "mean future reward (RvS)"),
]}
