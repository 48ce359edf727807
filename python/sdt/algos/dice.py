"""COptiDICE (Lee et al. 2022, "COptiDICE: Offline Constrained Reinforcement Learning via
Stationary Distribution Correction Estimation"), as OSRL's `osrl/algorithms/coptidice.py`
(after DeepMind's constrained_optidice).

It optimizes the stationary distribution d = w d_D of the policy instead of a Q function:

    max_w  E_D[w r] - alpha E_D[f(w)]   s.t.  E_D[w c] <= kappa,  w d_D a stationary distribution,

whose Lagrangian over the Bellman-flow constraint (multiplier nu(s), a state function) and
the cost constraint (lambda >= 0) has the closed-form inner solution

    e(s, a, s') = r - lambda c + gamma (1 - d) nu(s') - nu(s),   w*(s, a) = max(0, (f')^-1(e / alpha)),

so nu minimizes  (1 - gamma) E_{s0}[nu(s0)] + E_D[w* e - alpha f(w*)]  (= alpha f*(e / alpha)
at w*), and lambda follows the cost estimate: it minimizes  lambda (kappa - C).  C is not the
plain E_D[w* c] but its upper bound (COptiDICE's cost upper bound, epsilon > 0): with a
second state function chi and a temperature tau, the per-sample
ell = (1 - gamma) chi(s0) + w* (c + gamma (1 - d) chi(s') - chi(s)) is reweighted by
v = B softmax(ell / tau) (the worst case within a KL ball of radius epsilon around the data;
tau is tuned so that KL(v) = epsilon) and C = E_D[v w* c].  The policy is extracted by
w*-weighted maximum likelihood of the (slightly noised) dataset actions.

f is OSRL's "softchi" by default: f(x) = x log x - x + 1 for x < 1 and (x - 1)^2 / 2 above,
(f')^-1(y) = exp(y) for y < 0 and y + 1 above.  kappa is OSRL's per-step threshold
(`sdt.offline_rl.qc_threshold`, 0 for the paper's d = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .model import tanh_gaussian_log_prob
from .offline_rl import Agent, AgentConfig, Ensemble, TanhGaussianActor, builder
from .sequences import ACTION_LIMIT


@dataclass(frozen=True)
class COptiDICEConfig(AgentConfig):
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4  # nu and chi
    scalar_lr: float = 1e-4  # lambda and tau
    alpha: float = 0.5  # weight of the f-divergence
    f_type: str = "softchi"  # "softchi", "chi2" or "kl"
    cost_ub_epsilon: float = 0.01  # KL radius of the cost upper bound; 0: plain E[w c]
    noise: float = 0.1  # state and action noise of the policy extraction, in dataset std units
    timeout_done: bool = True  # as OSRL: nu diverges if truncated episodes bootstrap


# ---------------------------------------------------------------------------- f-divergences


def f_divergence(f_type: str) -> Tuple[Callable, Callable]:
    """(f, (f')^-1) of an f-divergence."""
    if f_type == "chi2":
        return (lambda x: 0.5 * (x - 1) ** 2), (lambda y: y + 1)
    if f_type == "softchi":
        def f(x):
            return torch.where(x < 1, x * (torch.log(x + 1e-10) - 1) + 1, 0.5 * (x - 1) ** 2)

        def f_prime_inv(y):
            return torch.where(y < 0, torch.exp(y.clamp(max=0.0)), y + 1)

        return f, f_prime_inv
    if f_type == "kl":
        return (lambda x: x * torch.log(x + 1e-10)), (lambda y: torch.exp(y - 1))
    msg = f"unknown f-divergence {f_type!r}; choose softchi, chi2 or kl"
    raise ValueError(msg)


def optimal_w(e: torch.Tensor, alpha: float, f_type: str) -> torch.Tensor:
    """w*(s, a) = max(0, (f')^-1(e / alpha)) for the advantages e (B,)."""
    return F.relu(f_divergence(f_type)[1](e / alpha))


def nu_objective(e: torch.Tensor, w: torch.Tensor, alpha: float, f_type: str) -> torch.Tensor:
    """The per-sample term w e - alpha f(w) of nu's loss (alpha f*(e / alpha) at w = w*)."""
    return w * e - alpha * f_divergence(f_type)[0](w)


def advantage(rewards, costs, dones, nu_s, nu_next, lam, gamma: float) -> torch.Tensor:
    """e = r - lambda c + gamma (1 - d) nu(s') - nu(s), (B,)."""
    return rewards - lam * costs + gamma * (1.0 - dones) * nu_next - nu_s


def cost_upper_bound(ell: torch.Tensor, tau: torch.Tensor, w: torch.Tensor, costs: torch.Tensor):
    """Weights v = B softmax(ell / tau), their KL to uniform mean(v log v - v + 1) and the
    upper bound mean(v w c) of the policy's cost.  ell, w, costs (B,); tau a scalar."""
    B = ell.shape[0]
    logits = ell / tau
    v = torch.softmax(logits, dim=0) * B
    log_v = torch.log_softmax(logits, dim=0) + math.log(B)
    kl = (v * log_v - v + 1).mean()
    return v, kl, (v * w * costs).mean()


# ---------------------------------------------------------------------------- the agent


class COptiDICE(Agent):
    __doc__ = "COptiDICE (see the module docstring)."

    def __init__(self, state_dim: int, act_dim: int, cfg: COptiDICEConfig, seqs=None):
        super().__init__(cfg, seqs)
        f_divergence(cfg.f_type)  # validate
        self.actor = TanhGaussianActor(state_dim, act_dim, cfg.hidden)
        self.nu = Ensemble(state_dim, cfg.hidden, cfg.num_q)  # min over the ensemble, as OSRL
        self.chi = Ensemble(state_dim, cfg.hidden, cfg.num_q)
        self.raw_lambda = nn.Parameter(torch.ones(()))  # lambda = softplus(raw) >= 0
        self.raw_tau = nn.Parameter(torch.ones(()))  # tau = softplus(raw) > 0
        # Training-data statistics: noise scales (saved) and the initial states (not saved;
        # rebuilt from `seqs` when training resumes, unused at evaluation).
        states = torch.zeros(1, state_dim) if seqs is None else torch.from_numpy(seqs.states)
        actions = torch.zeros(1, act_dim) if seqs is None else torch.from_numpy(seqs.actions)
        self.register_buffer("state_std", states.std(0, unbiased=False))
        self.register_buffer("action_std", actions.std(0, unbiased=False))
        self.register_buffer("init_states", self._initial_states(seqs, state_dim), persistent=False)
        self.add_optimizer("actor", self.actor.parameters(), cfg.actor_lr)
        self.add_optimizer("nu", self.nu.parameters(), cfg.critic_lr)
        self.add_optimizer("chi", self.chi.parameters(), cfg.critic_lr)
        self.add_optimizer("lambda", [self.raw_lambda], cfg.scalar_lr)
        self.add_optimizer("tau", [self.raw_tau], cfg.scalar_lr)

    @staticmethod
    def _initial_states(seqs, state_dim: int) -> torch.Tensor:
        if seqs is None:
            return torch.zeros(1, state_dim)
        first = np.unique(seqs.episode_start[seqs.rows])  # the first row of every training episode
        return torch.from_numpy(seqs.states[first])  # (episodes, S)

    def sample_initial_states(self, n: int) -> torch.Tensor:
        """s0 ~ the dataset's initial-state distribution: (n, S).  (OSRL instead weights the
        batch's first steps by 1 / their share; same expectation.)"""
        idx = torch.randint(0, self.init_states.shape[0], (n,))  # CPU generator: exact resume
        return self.init_states[idx.to(self.init_states.device)]

    @property
    def lam(self) -> torch.Tensor:
        return F.softplus(self.raw_lambda)

    @property
    def tau(self) -> torch.Tensor:
        return F.softplus(self.raw_tau)

    def policy(self, states):
        return self.actor.deterministic(states)

    def weights(self, s, r, c, s2, d, lam) -> Tuple[torch.Tensor, torch.Tensor]:
        """e and w* with nu's current values (gradients reach nu), (B,) each."""
        e = advantage(r, c, d, self.nu(s).min(0).values, self.nu(s2).min(0).values, lam, self.cfg.gamma)
        return e, optimal_w(e, self.cfg.alpha, self.cfg.f_type)

    def update_cost_bound(self, s, c, s2, d, s0, w) -> Tuple[torch.Tensor, Dict[str, float]]:
        """One step of chi and tau; the cost estimate C (detached)."""
        cfg = self.cfg
        w = w.detach()
        if cfg.cost_ub_epsilon == 0:
            return (w * c).mean(), {}
        chi_s, chi_next, chi_0 = (self.chi(x).min(0).values for x in (s, s2, s0))
        ell = (1 - cfg.gamma) * chi_0 + w * (c + cfg.gamma * (1.0 - d) * chi_next - chi_s)  # (B,)
        v, kl, cost = cost_upper_bound(ell, self.tau.detach(), w, c)
        chi_loss = (v * ell).mean()
        self.minimize("chi", chi_loss)
        tau_loss = self.tau * (cfg.cost_ub_epsilon - kl.detach())
        self.minimize("tau", tau_loss)
        return cost.detach(), {"chi_loss": chi_loss.item(), "kl": kl.item(), "tau": self.tau.item()}

    def update_policy(self, s, a, r, c, s2, d, lam) -> float:
        """w*-weighted likelihood of noised dataset actions at noised states (w* with the updated nu)."""
        cfg = self.cfg
        with torch.no_grad():
            _, w = self.weights(s, r, c, s2, d, lam)
            s_noisy = s + torch.randn_like(s) * self.state_std * cfg.noise
            a_noisy = (a + torch.randn_like(a) * self.action_std * cfg.noise).clamp(-ACTION_LIMIT, ACTION_LIMIT)
        mean, log_std = self.actor(s_noisy)
        loss = -(w * tanh_gaussian_log_prob(mean, log_std, a_noisy)).mean()
        self.minimize("actor", loss)
        return loss.item()

    def update(self, batch):
        cfg = self.cfg
        s, a, r, c, s2, d = self.unpack(batch)
        s0 = self.sample_initial_states(s.shape[0])
        lam = self.lam.detach()
        e, w = self.weights(s, r, c, s2, d, lam)
        cost, stats = self.update_cost_bound(s, c, s2, d, s0, w)
        nu_loss = (1 - cfg.gamma) * self.nu(s0).min(0).values.mean() + nu_objective(e, w, cfg.alpha, cfg.f_type).mean()
        self.minimize("nu", nu_loss)
        lambda_loss = self.lam * (self.qc_threshold - cost)  # lambda rises while C > kappa
        self.minimize("lambda", lambda_loss)
        stats.update({"nu_loss": nu_loss.item(), "td_error": e.pow(2).mean().item(), "w_mean": w.mean().item(),
                      "divergence": f_divergence(cfg.f_type)[0](w.detach()).mean().item(), "cost_estimate": cost.item(),
                      "lambda": self.lam.item()})
        stats["actor_loss"] = self.update_policy(s, a, r, c, s2, d, lam)  # lambda before its step, as OSRL
        self.updates += 1
        return stats


AGENTS = {"coptidice": builder(COptiDICE, COptiDICEConfig())}
