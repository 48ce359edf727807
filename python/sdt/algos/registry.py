"""Every algorithm in one place: a model, its loss and the conditioning it reads.

:data:`ALGOS` names the algorithms.  Each model kind has a small adapter, a
:class:`Learner`: ``sample`` draws a training batch, ``update`` takes one training step
(``loss(batch)`` plus the shared AdamW step for the gradient models; value-based agents
run their own optimizers), and ``act`` chooses the actions of a batch of evaluation
episodes from their :class:`Histories`.  The trainer (:mod:`sdt.train`) and the
evaluator (:mod:`sdt.evaluate`) only talk to learners, so neither knows the kinds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..scales import get_scale
from . import dice, offline_rl
from .model import DecisionTransformer, MLPPolicy, ModelConfig, sdt_loss
from .sequences import Normalizer, Sequences


@dataclass(frozen=True)
class Algo:
    name: str
    kind: str  # "transformer", "mlp" or "agent": which Learner (LEARNERS)
    tokens: Tuple[str, ...]  # conditioning scalars, in token order (sdt.algos.conditioning.TOKENS)
    stochastic: bool = True  # tanh-Gaussian with entropy (Eq. 4) or deterministic MSE
    safe_only: bool = False  # train on the episodes that satisfy the specification only
    weighted: bool = False  # draw episodes with weight ~ max(suffix_0 + c, eps) (the authors' SDT sampling)
    about: str = ""


ALGOS: Dict[str, Algo] = {a.name: a for a in [
    Algo("sdt", "transformer", ("suffix", "prefix", "rtg"), weighted=True, about="SDT (paper Section 4)"),
    Algo("sdt-no-prefix", "transformer", ("suffix", "rtg"), weighted=True, about="SDT without the prefix token"),
    Algo("sdt-no-suffix", "transformer", ("prefix", "rtg"), weighted=True, about="SDT without the suffix token"),
    Algo("sdt-no-both", "transformer", ("rtg",), weighted=True, about="SDT without prefix and suffix tokens"),
    Algo("sdt-mse", "transformer", ("suffix", "prefix", "rtg"), stochastic=False, weighted=True,
         about="SDT with a deterministic MSE head instead of Eq. 4 (an ablation of the policy head)"),
    Algo("bc-safe", "mlp", (), stochastic=False, safe_only=True, about="behaviour cloning of satisfying episodes"),
    # Conditioned baselines (paper Section 5, Tables 1-2).
    Algo("cdt", "transformer", ("rtg", "ctg"), about="CDT: return- and cost-to-go of the relabeled cost"),
    Algo("dt", "transformer", ("rtg",), stochastic=False, about="DT (Chen et al. 2021): return-to-go, MSE"),
    Algo("dt-reward-prefix", "transformer", ("rtg", "reward_prefix"), stochastic=False,
         about="DT with a reward-prefix token (paper Appendix C)"),
    Algo("rvs-rc", "mlp", ("avg_reward", "ctg"), stochastic=False,
         about="RvS-RC: MLP on state, average future reward and cost-to-go"),
    Algo("rvs-rrho", "mlp", ("avg_reward", "suffix", "prefix"), stochastic=False,
         about="RvS-Rrho: MLP on state, average future reward, prefix and suffix"),
    # Constrained-optimization baselines on the relabeled cost, d = 0 (paper Section 5).
    Algo("bcq-lag", "agent", (), stochastic=False, about="BCQ-Lag: BCQ with cost critics and a PID Lagrangian"),
    Algo("bear-lag", "agent", (), stochastic=False,
         about="BEAR-Lag: BEAR (MMD support constraint) with a PID Lagrangian"),
    Algo("cpq", "agent", (), stochastic=False, about="CPQ: conservative cost critic on OOD actions (Xu et al. 2022)"),
    Algo("coptidice", "agent", (), stochastic=False,
         about="COptiDICE: stationary distribution correction with a cost upper bound (Lee et al. 2022)"),
]}

# Value-based agents: name -> builder(state_dim, act_dim, scale, seqs) returning an
# nn.Module with `update(batch) -> stats` (one step of all its optimizers on a batch of
# `Sequences.sample_transitions`), `act(states) -> actions` and
# `optimizer_state()` / `load_optimizer_state(d)` for exact resume.
AGENTS = {**offline_rl.AGENTS, **dice.AGENTS}


class Histories:
    """Everything observed in a batch of evaluation episodes, indexed [episode, step]."""

    def __init__(self, n: int, T: int, obs_dim: int, act_dim: int, tokens):
        self.obs = np.zeros((n, T + 1, obs_dim), np.float32)
        self.actions = np.zeros((n, T + 1, act_dim), np.float32)
        self.cond = {k: np.zeros((n, T + 1), np.float32) for k in tokens}
        self.rewards = np.zeros((n, T), np.float64)
        self.length = np.zeros(n, np.int64)


def _to(batch, device):
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


# ---------------------------------------------------------------------------- learners


class Learner:
    """An algorithm's model with its loss and its action rule."""

    context = 1  # steps of history `act` reads

    def __init__(self, algo: Algo, module: torch.nn.Module, model_cfg: dict, norm: Normalizer, device="cpu"):
        self.algo, self.module, self.model_cfg, self.norm = algo, module, model_cfg, norm
        self.device = torch.device(device)
        self.module.to(self.device)

    # training
    def setup(self, lr: float, weight_decay: float, warmup: int, grad_clip: float, amp: bool,
              steps: int = 0, decay: int = 0) -> None:
        """Optimizers for training: warm-up, then a constant rate, then (``decay`` > 0) a
        linear decay to 0 over the last ``decay`` of the ``steps``."""

    def sample(self, seqs: Sequences, rng: np.random.Generator, batch_size: int) -> dict:
        raise NotImplementedError

    def update(self, batch: dict) -> Dict[str, float]:
        raise NotImplementedError

    @property
    def lr(self) -> float:
        raise NotImplementedError

    def optimizer_state(self) -> Tuple[dict, dict]:
        """(optimizer, scheduler) states for a checkpoint."""
        raise NotImplementedError

    def load_optimizer_state(self, optimizer: dict, scheduler: dict) -> None:
        raise NotImplementedError

    # acting
    def _states(self, h: Histories, rows: np.ndarray, t: int) -> torch.Tensor:
        return torch.from_numpy(self.norm.states(h.obs[rows, t])).to(self.device)

    @torch.no_grad()
    def act(self, h: Histories, rows: np.ndarray, t: int, generator: torch.Generator,
            deterministic: bool) -> np.ndarray:
        """Actions of episodes `rows` at step t (all at the same step)."""
        raise NotImplementedError


def lr_factor(step: int, warmup: int, steps: int, decay: int) -> float:
    """The learning-rate multiplier after ``step`` updates: linear warm-up over ``warmup``
    steps, constant, then (``decay`` > 0) linear to 0 over the last ``decay`` of ``steps``
    (warmup-stable-decay: a constant-rate checkpoint resumes into its decay phase)."""
    factor = min(1.0, (step + 1) / max(warmup, 1))
    if decay > 0:
        factor *= min(1.0, max(0.0, (steps - step) / decay))
    return factor


class GradientLearner(Learner):
    """A policy trained by one loss with AdamW, linear warm-up and gradient clipping."""

    def setup(self, lr, weight_decay, warmup, grad_clip, amp, steps=0, decay=0):
        params = list(self.module.named_parameters())
        decayed = [p for n, p in params if p.ndim >= 2]
        not_decayed = [p for n, p in params if p.ndim < 2]
        # fused: one kernel for all parameters instead of a dozen small ops per parameter
        # (profiled: the per-parameter loop cost ~6 ms of a cpu-preset step, fused ~2 ms).
        self.opt = torch.optim.AdamW([{"params": decayed, "weight_decay": weight_decay},
                                      {"params": not_decayed, "weight_decay": 0.0}], lr=lr, fused=True)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, functools.partial(lr_factor, warmup=warmup,
                                                                                   steps=steps, decay=decay))
        self.grad_clip = grad_clip
        self.amp = amp and self.device.type == "cuda"

    def loss(self, batch: dict):
        raise NotImplementedError

    def update(self, batch):
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=self.amp):
            loss, stats = self.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.module.parameters(), self.grad_clip, foreach=True)
        self.opt.step()
        self.sched.step()
        return stats

    @property
    def lr(self):
        return self.sched.get_last_lr()[0]

    def optimizer_state(self):
        return self.opt.state_dict(), self.sched.state_dict()

    def load_optimizer_state(self, optimizer, scheduler):
        self.opt.load_state_dict(optimizer)
        self.sched.load_state_dict(scheduler)


class TransformerLearner(GradientLearner):
    """The Decision Transformer family: K-step windows; Eq. (4) or MSE on tanh(mean)."""

    @classmethod
    def build(cls, algo, dims, scale, norm, seqs=None, max_timestep=1000, device="cpu"):
        mcfg = ModelConfig(state_dim=dims[0], act_dim=dims[1], tokens=algo.tokens, max_timestep=max_timestep,
                           **get_scale(scale).transformer)
        return cls(algo, DecisionTransformer(mcfg), mcfg.to_dict(), norm, device)

    @classmethod
    def restore(cls, algo, meta, norm, device="cpu"):
        return cls(algo, DecisionTransformer(ModelConfig(**meta["model"])), meta["model"], norm, device)

    @property
    def context(self):
        return self.module.cfg.context

    def sample(self, seqs, rng, batch_size):
        return _to(seqs.sample(rng, batch_size, self.module.cfg.context, self.algo.tokens), self.device)

    def loss(self, batch):
        if self.algo.stochastic:
            return sdt_loss(self.module, batch)
        mean, _ = self.module(batch["cond"], batch["states"], batch["actions"], batch["timesteps"], batch["valid"])
        valid = batch["valid"].float()[..., None]
        mse = (((torch.tanh(mean) - batch["actions"]) ** 2) * valid).sum() / valid.sum().clamp(min=1)
        return mse, {"mse": mse.item()}

    @torch.no_grad()
    def act(self, h, rows, t, generator, deterministic):
        K = self.module.cfg.context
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
        mean, log_std = self.module(cond, states, actions, timesteps, valid)
        mean, log_std = mean[:, -1], log_std[:, -1]  # the current step
        if not self.algo.stochastic or deterministic:
            return torch.tanh(mean).cpu().numpy()
        u = mean + log_std.exp() * torch.randn(mean.shape, generator=generator).to(mean.device)
        return torch.tanh(u).cpu().numpy()


class MLPLearner(GradientLearner):
    """BC-safe and RvS: an MLP from the state and the tokens of one step, MSE."""

    @classmethod
    def build(cls, algo, dims, scale, norm, seqs=None, max_timestep=1000, device="cpu"):
        return cls(algo, MLPPolicy(dims[0], dims[1], cond_dim=len(algo.tokens)), {"tokens": list(algo.tokens)},
                   norm, device)

    @classmethod
    def restore(cls, algo, meta, norm, device="cpu"):
        dims = (meta["dims"]["state"], meta["dims"]["action"])
        return cls.build(algo, dims, meta["train"]["scale"], norm, device=device)

    def sample(self, seqs, rng, batch_size):
        return _to(seqs.sample_steps(rng, batch_size, self.algo.tokens), self.device)

    def loss(self, batch):
        mse = F.mse_loss(self.module(batch["states"], batch["cond"]), batch["actions"])
        return mse, {"mse": mse.item()}

    @torch.no_grad()
    def act(self, h, rows, t, generator, deterministic):
        cond = None
        if self.algo.tokens:
            cond = torch.from_numpy(np.stack([h.cond[k][rows, t] for k in self.algo.tokens], 1)).to(self.device)
        return self.module(self._states(h, rows, t), cond).cpu().numpy()


class AgentLearner(Learner):
    """The value-based agents (sdt.algos.offline_rl, sdt.algos.dice): their own optimizers."""

    @classmethod
    def build(cls, algo, dims, scale, norm, seqs=None, max_timestep=1000, device="cpu"):
        return cls(algo, AGENTS[algo.name](dims[0], dims[1], scale, seqs), {}, norm, device)

    @classmethod
    def restore(cls, algo, meta, norm, device="cpu"):
        dims = (meta["dims"]["state"], meta["dims"]["action"])
        return cls.build(algo, dims, meta["train"]["scale"], norm, device=device)

    def setup(self, lr, weight_decay, warmup, grad_clip, amp, steps=0, decay=0):
        self._lr = lr  # reported only: each agent has its own learning rates

    def sample(self, seqs, rng, batch_size):
        return _to(seqs.sample_transitions(rng, batch_size), self.device)

    def update(self, batch):
        return self.module.update(batch)

    @property
    def lr(self):
        return self._lr

    def optimizer_state(self):
        return self.module.optimizer_state(), {}

    def load_optimizer_state(self, optimizer, scheduler):
        self.module.load_optimizer_state(optimizer)

    @torch.no_grad()
    def act(self, h, rows, t, generator, deterministic):
        return self.module.act(self._states(h, rows, t)).cpu().numpy()


LEARNERS = {"transformer": TransformerLearner, "mlp": MLPLearner, "agent": AgentLearner}


def get_algo(name: str) -> Algo:
    if name not in ALGOS:
        msg = f"unknown algorithm {name!r}; choose from {sorted(ALGOS)}"
        raise ValueError(msg)
    return ALGOS[name]


def build_learner(algo: Algo, dims, scale: str, norm: Normalizer, seqs=None, max_timestep: int = 1000,
                  device="cpu") -> Learner:
    """A fresh learner for training (dims: state and action sizes)."""
    return LEARNERS[algo.kind].build(algo, dims, scale, norm, seqs=seqs, max_timestep=max_timestep, device=device)


def restore_learner(meta: dict, state_dict: dict, device="cpu") -> Learner:
    """The learner of a checkpoint (its `meta` and model state), ready to act."""
    algo = get_algo(meta["algo"]["name"])
    learner = LEARNERS[algo.kind].restore(algo, meta, Normalizer(**meta["normalizer"]), device)
    learner.module.load_state_dict(state_dict)
    learner.module.eval()
    return learner
