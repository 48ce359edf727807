"""Model inputs from a relabeled dataset: normalization and K-step training windows.

Conventions (docs/sdt.md): step t of an episode is the transition (s_t, a_t, r_t, s_{t+1});
the specification's signals are sampled on s_{t+1} (as the env's cost), so `prefix[t]` and
`suffix[t]` of the relabeling cover the consequences of a_0..a_t and a_t..a_{T-1}. When
the policy chooses a_t it has seen s_0..s_t, so its prefix token is `prefix[t-1]` (the
robustness of what its past actions caused; +clip at t = 0, the empty past) and its
suffix token `suffix[t]` (what its action and the following ones are to achieve).
Robustness is multiplied by `rob_scale` (observation units are small) and clipped to
[-clip, clip]; returns and costs to go are divided by per-dataset scales.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, Optional

import numpy as np
import torch

from ..errors import DatasetError
from .conditioning import TOKENS, Offline

ACTION_LIMIT = 0.995  # dataset actions are clipped into the open interval of tanh


@dataclass
class Normalizer:
    """Everything needed to turn raw observations and targets into model inputs."""

    state_mean: list
    state_std: list
    return_scale: float
    cost_scale: float
    rob_scale: float = 10.0
    clip: float = 10.0

    def states(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - np.asarray(self.state_mean)) / np.asarray(self.state_std)).astype(np.float32)

    def robustness(self, rho) -> np.ndarray:
        return np.clip(np.asarray(rho, dtype=np.float64) * self.rob_scale, -self.clip, self.clip).astype(np.float32)

    def returns(self, r) -> np.ndarray:
        return (np.asarray(r, dtype=np.float64) / self.return_scale).astype(np.float32)

    def costs(self, c) -> np.ndarray:
        return (np.asarray(c, dtype=np.float64) / self.cost_scale).astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def fit(dataset, relabeled) -> "Normalizer":
        obs = dataset.observations.astype(np.float64)
        std = obs.std(axis=0)
        return Normalizer(
            state_mean=obs.mean(axis=0).tolist(),
            state_std=np.where(std > 1e-6, std, 1.0).tolist(),
            return_scale=float(max(np.max(np.abs(relabeled.episode_return)), 1.0)),
            cost_scale=float(max(np.max(relabeled.episode_cost), 1.0)),
        )


class Sequences:
    """Per-step model inputs of a dataset and a sampler of K-step windows.

    `episodes` (optional boolean mask over episodes) restricts sampling, e.g. to the
    satisfying episodes for BC-safe.  A window ends at a uniformly drawn step and reaches
    back up to K steps within the episode, left-padded as at evaluation time.  With
    `episode_weights` (one non-negative number per episode) the step is drawn with
    probability proportional to its episode's weight instead (see :func:`robustness_weights`).
    """

    def __init__(self, dataset, relabeled, norm: Normalizer, episodes: Optional[np.ndarray] = None,
                 episode_weights: Optional[np.ndarray] = None):
        self.norm = norm
        starts = np.asarray(dataset.episode_starts, dtype=np.int64)
        lengths = np.asarray(dataset.episode_lengths, dtype=np.int64)
        self.states = norm.states(dataset.observations)
        self.actions = np.clip(dataset.actions, -ACTION_LIMIT, ACTION_LIMIT).astype(np.float32)
        episode_of_step = np.repeat(np.arange(len(starts)), lengths)
        self.timesteps = (np.arange(len(episode_of_step)) - starts[episode_of_step]).astype(np.int64)
        self.episode_start = starts[episode_of_step]  # (N,) first row of each row's episode
        self.episode_end = (starts + lengths)[episode_of_step]  # (N,) one past its last row
        self.rewards = dataset.rewards.astype(np.float32)
        self.costs = relabeled.relabeled_cost.astype(np.float32)  # the relabeled (non-Markovian) cost
        self.next_states = norm.states(dataset.next_observations)
        self.terminals = dataset.terminals.astype(np.float32)
        self.timeouts = dataset.timeouts.astype(np.float32)
        remaining = (self.episode_end - np.arange(len(episode_of_step))).astype(np.float64)
        d = Offline(norm, relabeled, dataset.rewards.astype(np.float64), starts, lengths, remaining)
        self.cond: Dict[str, np.ndarray] = {name: t.offline(d) for name, t in TOKENS.items()}
        keep = np.ones(len(starts), dtype=bool) if episodes is None else np.asarray(episodes, dtype=bool)
        self.rows = np.flatnonzero(keep[episode_of_step])  # the steps windows may end at
        if len(self.rows) == 0:
            msg = "no episodes to train on (e.g. BC-safe on a dataset without satisfying episodes)"
            raise DatasetError(msg)
        self._cdf = None  # uniform over self.rows
        self._tables: Dict[tuple, tuple] = {}  # see _window_table
        if episode_weights is not None:
            w = np.asarray(episode_weights, dtype=np.float64)[episode_of_step[self.rows]]
            if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
                msg = "episode weights must be finite, non-negative and not all zero"
                raise ValueError(msg)
            self._cdf = np.cumsum(w) / w.sum()

    def _draw(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """`batch` rows, uniform over the sampled steps or by episode weight."""
        if self._cdf is None:
            return self.rows[rng.integers(0, len(self.rows), size=batch)]
        pick = np.searchsorted(self._cdf, rng.random(batch), side="right")
        return self.rows[np.minimum(pick, len(self.rows) - 1)]

    def sample(self, rng: np.random.Generator, batch: int, K: int, tokens) -> Dict[str, torch.Tensor]:
        end = torch.from_numpy(self._draw(rng, batch))  # (B,)
        table, timesteps, episode_start = self._window_table(tuple(tokens))
        idx = end[:, None] - torch.arange(K - 1, -1, -1)  # (B, K), oldest first
        valid = idx >= episode_start[end][:, None]
        idx = torch.where(valid, idx, end[:, None])  # padding reads a real row, then is zeroed
        rows = torch.where(valid[..., None], table[idx], 0.0)  # (B, K, S + A + C): one gather for all inputs
        S, A = self.states.shape[1], self.actions.shape[1]
        return {
            "states": rows[..., :S], "actions": rows[..., S:S + A],
            "timesteps": torch.where(valid, timesteps[idx], 0), "valid": valid,
            "cond": {t: rows[..., S + A + j] for j, t in enumerate(tokens)},
        }

    def _window_table(self, tokens: tuple):
        """The per-row inputs of windows as torch tensors, built once per token tuple:
        states, actions and the conditioning columns side by side (N, S + A + C), the
        timesteps and each row's episode start.  So a batch is one gather, not one
        NumPy fancy index and copy per input."""
        if tokens not in self._tables:
            cols = [self.states, self.actions] + [self.cond[t][:, None] for t in tokens]
            self._tables[tokens] = (torch.from_numpy(np.concatenate(cols, axis=1).astype(np.float32)),
                                    torch.from_numpy(self.timesteps), torch.from_numpy(self.episode_start))
        return self._tables[tokens]

    def sample_transitions(self, rng: np.random.Generator, batch: int) -> Dict[str, torch.Tensor]:
        """(s, a, r, c', s', done) for value-based methods; c' is the relabeled cost."""
        rows = self._draw(rng, batch)
        return {
            "states": torch.from_numpy(self.states[rows]),
            "actions": torch.from_numpy(self.actions[rows]),
            "rewards": torch.from_numpy(self.rewards[rows]),
            "costs": torch.from_numpy(self.costs[rows]),
            "next_states": torch.from_numpy(self.next_states[rows]),
            "dones": torch.from_numpy(self.terminals[rows]),
            "timeouts": torch.from_numpy(self.timeouts[rows]),  # time-limit ends (not terminal)
        }

    def sample_steps(self, rng: np.random.Generator, batch: int, tokens) -> Dict[str, torch.Tensor]:
        """Single steps (K = 1) for MLP policies."""
        rows = self._draw(rng, batch)
        cond = np.stack([self.cond[t][rows] for t in tokens], axis=1) if tokens else None
        return {
            "states": torch.from_numpy(self.states[rows]),
            "actions": torch.from_numpy(self.actions[rows]),
            "cond": None if cond is None else torch.from_numpy(cond.astype(np.float32)),
        }


def robustness_weights(robustness: np.ndarray, offset: float, eps: float = 1e-3) -> np.ndarray:
    """The authors' episode weights for SDT: max(rho_0 + offset, eps), rho_0 the episode's
    suffix at t = 0 (its robustness): violating episodes are drawn less often, but never with weight 0."""
    return np.maximum(np.asarray(robustness, dtype=np.float64) + float(offset), float(eps))
