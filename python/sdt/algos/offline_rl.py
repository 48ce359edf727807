"""Value-based offline safe-RL baselines: BCQ-Lag, BEAR-Lag and CPQ (COptiDICE: `sdt.dice`).

The paper compares SDT with these constrained-optimization methods (Section 5, Table 2,
Appendix B), trained on the relabeled, non-Markovian cost c' with cost threshold d = 0.
They follow OSRL's implementations (github.com/liuzuxin/OSRL, `osrl/algorithms`) and
default hyperparameters; the deviations are listed in docs/baselines-offline-rl.md.

Notation: a batch of dataset transitions (s, a, r, c, s', d) (`Sequences.sample_transitions`;
c is the relabeled cost, r is multiplied by `reward_scale`, d marks true terminals only,
so time-limit ends bootstrap; COptiDICE adds them, see `EpisodeEnds`), gamma the
discount, Q' a soft-updated (tau) target network,
kappa = cost_limit (1 - gamma^T) / (1 - gamma) / T OSRL's per-step cost-value threshold
(0 for d = 0).  The behaviour VAE (encoder q(z|s,a), decoder dec(s,z), latent 2 x act_dim)
of BCQ, BEAR and CPQ minimises ||dec(s,z) - a||^2 + beta KL(q(z|s,a) || N(0,I)), z ~ q.

BCQ-Lag -- BCQ (Fujimoto et al. 2019, "Off-Policy Deep Reinforcement Learning without
    Exploration") with cost critics and the PID Lagrangian (Stooke et al. 2020,
    "Responsive Safety in RL by PID Lagrangian Methods"), OSRL's BCQL:
      actor      xi(s, a) = clip(a + phi tanh(f(s, a)), -1, 1), a = dec(s, z), z ~ clip(N(0,I), +-0.5)
      critics    twin Q1, Q2 and Qc1, Qc2 regress y = r + gamma (1-d) max_j Qsoft'(s', a'_j),
                 Qsoft = lmbda min(Q1, Q2) + (1 - lmbda) max(Q1, Q2), a'_j = xi'(s', dec(s', z_j)), j <= 10
      actor loss -min(Q1, Q2)(s, xi) + mu (min(Qc1, Qc2)(s, xi) - kappa),  mu = PID(mean Qc - kappa)
BEAR-Lag -- BEAR (Kumar et al. 2019, "Stabilizing Off-Policy Q-Learning via Bootstrapping
    Error Reduction") with the same cost critics and PID Lagrangian, OSRL's BEARL:
      actor      tanh-Gaussian pi; critics as BCQ-Lag with a'_j ~ pi'(s')
      actor loss -min(Q1, Q2)(s, a ~ pi) + alpha (MMD(dec(s, .), pi(s)) - eps) + mu (Qc - kappa)
      alpha      = exp(log_alpha), dual ascent on alpha (MMD - eps), log_alpha in [-5, 10]
CPQ -- Constraints Penalized Q-learning (Xu et al. 2022, "Constraints Penalized Q-learning
    for Safe Offline Reinforcement Learning"), OSRL's CPQ:
      cost critic  min E[(Qc - c - gamma (1-d) Qc'(s', a' ~ pi))^2] - alpha (E_nu[Qc] - kappa_c),
                   nu: pi's actions whose VAE KL is in the top quarter (out of distribution),
                   so the penalty raises the cost estimate of OOD actions; kappa_c = qc_scalar kappa
                   (OSRL evaluates it with the target network under no_grad, which makes it inert:
                   `penalty_gradient=False`)
      alpha        log_alpha += lr alpha (kappa_c - E_nu[Qc]), log_alpha in [-5, 5]
      critic       y = r + gamma (1-d) 1[Qc'(s', a') <= kappa] Q'(s', a'),  a' ~ pi(s')
      actor loss   -1[Qc(s, a) <= kappa] Q(s, a), a ~ pi(s)

Every agent is an nn.Module with the interface of `sdt.train.AGENTS`: `update(batch)`
(one step of all its optimizers), a deterministic `act(states)`, and
`optimizer_state()` / `load_optimizer_state()`.  Targets are submodules and all other
state (PID integral and last error, log alphas, step counters) are registered buffers,
so `state_dict()` plus the optimizer states resume a run exactly.
"""

from __future__ import annotations

import copy
import math
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..scales import get_scale

# ---------------------------------------------------------------------------- hyperparameters


@dataclass(frozen=True)
class AgentConfig:
    """Shared hyperparameters (OSRL's defaults)."""

    hidden: Tuple[int, ...] = (256, 256)  # actor and critic MLPs
    num_q: int = 1  # networks per critic head, min over them (OSRL's num_q / num_qc)
    gamma: float = 0.99
    tau: float = 0.005  # soft target update
    reward_scale: float = 0.1  # OSRL scales rewards by 0.1 for the value methods
    cost_scale: float = 1.0
    cost_limit: float = 0.0  # episode cost limit d (the paper: 0)
    episode_len: int = 0  # T of the per-step threshold; 0: the longest training episode
    timeout_done: bool = False  # time-limit ends stop the bootstrap too (OSRL); else terminals only
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3


@dataclass(frozen=True)
class BCQLagConfig(AgentConfig):
    vae_hidden: int = 400
    vae_lr: float = 1e-3
    beta: float = 0.5  # KL weight of the VAE
    samples: int = 10  # sampled next actions per state in the critic target
    phi: float = 0.05  # perturbation range
    lmbda: float = 0.75  # soft clipped double-Q weight
    pid: Tuple[float, float, float] = (0.1, 0.003, 0.001)  # KP, KI, KD (Stooke et al. 2020)


@dataclass(frozen=True)
class BEARLagConfig(BCQLagConfig):
    alpha_lr: float = 1e-3
    kernel: str = "gaussian"  # or "laplacian"
    mmd_sigma: float = 50.0
    mmd_threshold: float = 0.05  # eps
    mmd_samples: int = 10
    warmup_steps: int = 0  # steps of MMD-only actor updates (OSRL's start_update_policy_step)


@dataclass(frozen=True)
class CPQConfig(AgentConfig):
    actor_lr: float = 1e-4
    vae_hidden: int = 400
    vae_lr: float = 1e-3
    alpha_lr: float = 1e-4
    beta: float = 0.5
    samples: int = 10  # policy actions per state tested for being OOD
    ood_quantile: float = 0.75  # actions with a VAE KL above this quantile are OOD
    qc_scalar: float = 1.5  # kappa_c = qc_scalar * kappa
    # True: the CPQ paper's penalty on the trained cost critic (stuck at d = 0: the policy gets
    # no gradient once every cost estimate exceeds 0, docs/baselines-offline-rl.md).  False,
    # the default: OSRL's code, which the paper's CPQ numbers come from (its penalty, taken
    # from the target network without gradient, is inert).
    penalty_gradient: bool = False


def scaled(cfg: AgentConfig, scale: str) -> AgentConfig:
    """``cfg`` with the network sizes of a scale (sdt.scales)."""
    sizes = get_scale(scale).agent
    return replace(cfg, **{k: v for k, v in sizes.items() if hasattr(cfg, k)})


def qc_threshold(cost_limit: float, gamma: float, episode_len: int) -> float:
    """OSRL's per-step cost-value threshold for an episode cost limit (0 for d = 0)."""
    T = max(int(episode_len), 1)
    return float(cost_limit) * (1.0 - gamma**T) / (1.0 - gamma) / T


def longest_episode(seqs) -> int:
    if seqs is None:
        return 1  # evaluation: the threshold buffer comes from the checkpoint
    return int((seqs.episode_end - seqs.episode_start).max())


class EpisodeEnds:
    """Which next states end an episode at its time limit (not a terminal).

    `sample_transitions` marks true terminals only, so the value methods bootstrap over
    time-limit ends.  OSRL treats both as done; COptiDICE needs that (the next state of a
    truncated episode is never a state of the data, and nu there is otherwise pushed down
    without bound).  Without a row index in the batch, the last next state of each
    training episode is recognised by its bytes (the batch holds exact copies).
    """

    def __init__(self, seqs=None):
        self.keys = set()
        if seqs is not None:
            last = seqs.episode_end[seqs.rows] - 1  # the last row of each training episode
            last = np.unique(last[seqs.terminals[last] == 0])
            self.keys = {row.tobytes() for row in np.ascontiguousarray(seqs.next_states[last])}

    def __call__(self, next_states: torch.Tensor) -> torch.Tensor:
        """1.0 for each next state that ends its episode at the time limit: (B, S) -> (B,)."""
        rows = next_states.detach().cpu().numpy().astype(np.float32, copy=False)
        flags = [row.tobytes() in self.keys for row in np.ascontiguousarray(rows)]
        return torch.tensor(flags, dtype=next_states.dtype, device=next_states.device)


# ---------------------------------------------------------------------------- networks


def mlp(sizes: Sequence[int], activation=nn.ReLU, output=None) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    if output is not None:
        layers.append(output())
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """`members` independent linear layers applied in one batched matmul (nn.Linear's init)."""

    def __init__(self, n_in: int, n_out: int, members: int):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight = nn.Parameter(torch.empty(members, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (E, N, in) -> (E, N, out)
        return torch.baddbmm(self.bias, x, self.weight)


class Ensemble(nn.Module):
    """`members` scalar MLPs of the concatenated inputs, e.g. Q_e(s, a) or nu_e(s)."""

    def __init__(self, in_dim: int, hidden: Sequence[int], members: int):
        super().__init__()
        sizes = [in_dim, *hidden, 1]
        self.members = members
        self.layers = nn.ModuleList(EnsembleLinear(sizes[i], sizes[i + 1], members) for i in range(len(sizes) - 1))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, dim=-1)  # (N, in)
        x = x.unsqueeze(0).expand(self.members, -1, -1)  # (E, N, in)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x.squeeze(-1)  # (E, N)


def twin_min(qs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Twin heads of an ensemble of 2k critics: (min of the first k, min of the last k), (N,) each."""
    k = qs.shape[0] // 2
    return qs[:k].min(0).values, qs[k:].min(0).values


def ensemble_mse(qs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over members of the mean squared error to a shared target: qs (E, N), target (N,)."""
    return ((qs - target.unsqueeze(0)) ** 2).mean(1).sum()


class VAE(nn.Module):
    """Conditional VAE of the dataset's actions (BCQ's generative model, OSRL's VAE)."""

    def __init__(self, state_dim: int, act_dim: int, hidden: int, latent: int):
        super().__init__()
        self.latent = latent
        self.encoder = mlp([state_dim + act_dim, hidden, hidden], output=nn.ReLU)
        self.mean = nn.Linear(hidden, latent)
        self.log_std = nn.Linear(hidden, latent)
        self.decoder = mlp([state_dim + latent, hidden, hidden, act_dim])

    def encode(self, states, actions) -> Tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(torch.cat([states, actions], -1))  # (N, H)
        return self.mean(h), self.log_std(h).clamp(-4, 15).exp()  # (N, Z) each

    def forward(self, states, actions):
        mean, std = self.encode(states, actions)
        z = mean + std * torch.randn_like(std)
        return self.decode(states, z), mean, std

    def decode_raw(self, states, z: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The decoder's output before the tanh; z defaults to clip(N(0, I), -0.5, 0.5)."""
        if z is None:
            z = torch.randn(states.shape[:-1] + (self.latent,), device=states.device).clamp(-0.5, 0.5)
        return self.decoder(torch.cat([states, z], -1))

    def decode(self, states, z: Optional[torch.Tensor] = None) -> torch.Tensor:
        return torch.tanh(self.decode_raw(states, z))


def gaussian_kl(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std^2) || N(0, 1)) averaged over the last dimension: (..., Z) -> (...)."""
    return (-0.5 * (1 + torch.log(std.pow(2)) - mean.pow(2) - std.pow(2))).mean(-1)


def vae_loss(recon, actions, mean, std, beta: float) -> torch.Tensor:
    return F.mse_loss(recon, actions) + beta * gaussian_kl(mean, std).mean()


class PerturbationActor(nn.Module):
    """BCQ's xi(s, a) = clip(a + phi tanh(f(s, a)), -1, 1) (tanh hidden units, as OSRL)."""

    def __init__(self, state_dim: int, act_dim: int, hidden: Sequence[int], phi: float):
        super().__init__()
        self.net = mlp([state_dim + act_dim, *hidden, act_dim], activation=nn.Tanh, output=nn.Tanh)
        self.phi = phi

    def forward(self, states, actions):  # (N, S), (N, A) -> (N, A)
        return (actions + self.phi * self.net(torch.cat([states, actions], -1))).clamp(-1, 1)


class TanhGaussianActor(nn.Module):
    """a = tanh(u), u ~ N(mean(s), std(s)); log std clamped to [-20, 2] (OSRL's squashed Gaussian)."""

    def __init__(self, state_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.body = mlp([state_dim, *hidden], output=nn.ReLU)
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def forward(self, states) -> Tuple[torch.Tensor, torch.Tensor]:
        h = self.body(states)
        return self.mean(h), self.log_std(h).clamp(-20, 2)  # (N, A) each

    def sample(self, states) -> Tuple[torch.Tensor, torch.Tensor]:
        """A reparameterized action and its pre-tanh value, (N, A) each."""
        mean, log_std = self(states)
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u), u

    def deterministic(self, states) -> torch.Tensor:
        return torch.tanh(self(states)[0])


# ---------------------------------------------------------------------------- pieces of the objectives


def soft_clipped_double_q(q1: torch.Tensor, q2: torch.Tensor, lmbda: float) -> torch.Tensor:
    """BCQ's lmbda min(q1, q2) + (1 - lmbda) max(q1, q2)."""
    return lmbda * torch.min(q1, q2) + (1.0 - lmbda) * torch.max(q1, q2)


def bcq_target(values: torch.Tensor, dones: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor,
               gamma: float, lmbda: float) -> torch.Tensor:
    """r (or c) + gamma (1 - d) max_j Qsoft(s', a'_j): values, dones (B,); q*_next (B, n)."""
    best = soft_clipped_double_q(q1_next, q2_next, lmbda).max(1).values  # (B,)
    return values + gamma * (1.0 - dones) * best


def mmd(x: torch.Tensor, y: torch.Tensor, kernel: str = "gaussian", sigma: float = 50.0) -> torch.Tensor:
    """sqrt(MMD^2 + 1e-6) between the sample sets x (B, N, A) and y (B, M, A), per row (B,).

    The biased estimate of BEAR's code: MMD^2 = mean k(x, x') + mean k(y, y') - 2 mean k(x, y)
    over all pairs, with k(u, v) = exp(-|u - v|^2 / (2 sigma)) (gaussian) or
    exp(-|u - v|_1 / (2 sigma)) (laplacian).
    """

    def k(u, v):  # (B, N, A), (B, M, A) -> (B,)
        diff = u.unsqueeze(2) - v.unsqueeze(1)  # (B, N, M, A)
        dist = diff.pow(2).sum(-1) if kernel == "gaussian" else diff.abs().sum(-1)
        return torch.exp(-dist / (2.0 * sigma)).mean(dim=(1, 2))

    if kernel not in ("gaussian", "laplacian"):
        msg = f"unknown MMD kernel {kernel!r}; choose gaussian or laplacian"
        raise ValueError(msg)
    return (k(x, x) + k(y, y) - 2.0 * k(x, y) + 1e-6).sqrt()


def ood_mask(kl: torch.Tensor, quantile: float) -> torch.Tensor:
    """CPQ's out-of-distribution actions: VAE KL at or above its `quantile` over the batch."""
    return (kl >= torch.quantile(kl, quantile)).float()


class PIDLagrangian(nn.Module):
    """The PID Lagrangian multiplier (Stooke et al. 2020) as OSRL's controller.

    error e_k = mean(Qc) - kappa, integral I_k = max(0, I_{k-1} + e_k),
    derivative D_k = max(0, e_k - e_{k-1}) and mu_k = max(0, KP max(0, e_k) + KI I_k + KD D_k).
    The integral and last error are buffers (saved in the state dict).
    """

    def __init__(self, gains: Sequence[float], threshold: float):
        super().__init__()
        self.kp, self.ki, self.kd = (float(g) for g in gains)
        self.register_buffer("threshold", torch.tensor(float(threshold)))
        self.register_buffer("integral", torch.tensor(0.0))
        self.register_buffer("last_error", torch.tensor(0.0))

    @torch.no_grad()
    def step(self, qc: torch.Tensor) -> torch.Tensor:
        """Advance with this batch's cost values qc (B,); the multiplier (a scalar tensor)."""
        error = qc.mean() - self.threshold
        derivative = (error - self.last_error).clamp(min=0)
        self.integral.copy_((self.integral + error).clamp(min=0))
        self.last_error.copy_(error)
        return (self.kp * error.clamp(min=0) + self.ki * self.integral + self.kd * derivative).clamp(min=0)


# ---------------------------------------------------------------------------- agents


@contextmanager
def frozen(*modules: nn.Module):
    """No parameter gradients for `modules` (inputs still get theirs)."""
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(params, flags):
            p.requires_grad_(f)


def target_copy(module: nn.Module) -> nn.Module:
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(1.0 - tau).add_(s, alpha=tau)


class Agent(nn.Module):
    """What the trainer needs of a value-based agent; subclasses define update and policy."""

    def __init__(self, cfg: AgentConfig, seqs=None):
        super().__init__()
        self.cfg = cfg
        self.optimizers: Dict[str, torch.optim.Optimizer] = {}
        episode_len = cfg.episode_len or longest_episode(seqs)
        self.register_buffer("qc_threshold", torch.tensor(qc_threshold(cfg.cost_limit, cfg.gamma, episode_len)))
        self.register_buffer("updates", torch.tensor(0, dtype=torch.long))
        self.episode_ends = EpisodeEnds(seqs if cfg.timeout_done else None)

    def add_optimizer(self, name: str, params, lr: float) -> None:
        self.optimizers[name] = torch.optim.Adam(params, lr=lr)

    def minimize(self, name: str, loss: torch.Tensor) -> None:
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def optimizer_state(self) -> dict:
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_optimizer_state(self, state: dict) -> None:
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])

    def unpack(self, batch):
        """(s, a, r, c, s', d) with OSRL's reward and cost scales applied (d: see `timeout_done`)."""
        s2, d = batch["next_states"], batch["dones"]
        if self.cfg.timeout_done:
            ends = batch["timeouts"] if "timeouts" in batch else self.episode_ends(s2)
            d = torch.maximum(d, ends)
        return (batch["states"], batch["actions"], batch["rewards"] * self.cfg.reward_scale,
                batch["costs"] * self.cfg.cost_scale, s2, d)

    @torch.no_grad()
    def act(self, states: torch.Tensor) -> torch.Tensor:
        """Deterministic actions in [-1, 1]: (N, S) -> (N, A)."""
        return self.policy(states).clamp(-1.0, 1.0)

    def policy(self, states: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def update(self, batch: Dict[str, torch.Tensor]) -> Dict[str, float]:
        raise NotImplementedError


class LagrangianAgent(Agent):
    """BCQ-Lag and BEAR-Lag share a behaviour VAE, twin reward and cost critics with
    BCQ's target and the PID Lagrangian; they differ in the actor."""

    def __init__(self, state_dim: int, act_dim: int, cfg: BCQLagConfig, seqs=None):
        super().__init__(cfg, seqs)
        members = 2 * cfg.num_q  # twin heads of num_q networks each
        self.vae = VAE(state_dim, act_dim, cfg.vae_hidden, 2 * act_dim)
        self.critic = Ensemble(state_dim + act_dim, cfg.hidden, members)
        self.cost_critic = Ensemble(state_dim + act_dim, cfg.hidden, members)
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        self.pid = PIDLagrangian(cfg.pid, float(self.qc_threshold))

    def next_actions(self, next_states: torch.Tensor) -> torch.Tensor:
        """The target actor's candidate actions at the repeated next states: (B*n, S) -> (B*n, A)."""
        raise NotImplementedError

    def critic_targets(self, next_states, rewards, costs, dones) -> Tuple[torch.Tensor, torch.Tensor]:
        """BCQ's targets of the reward and cost critics, (B,) each."""
        cfg = self.cfg
        B, n = next_states.shape[0], cfg.samples
        with torch.no_grad():
            s2 = next_states.repeat_interleave(n, 0)  # (B*n, S): n copies of each s'
            a2 = self.next_actions(s2)  # (B*n, A)
            q1, q2 = twin_min(self.critic_target(s2, a2))  # (B*n,) each
            qc1, qc2 = twin_min(self.cost_critic_target(s2, a2))
            y = bcq_target(rewards, dones, q1.view(B, n), q2.view(B, n), cfg.gamma, cfg.lmbda)
            yc = bcq_target(costs, dones, qc1.view(B, n), qc2.view(B, n), cfg.gamma, cfg.lmbda)
        return y, yc

    def update_vae(self, s, a) -> float:
        recon, mean, std = self.vae(s, a)
        loss = vae_loss(recon, a, mean, std, self.cfg.beta)
        self.minimize("vae", loss)
        return loss.item()

    def update_critics(self, s, a, r, c, s2, d) -> Dict[str, float]:
        y, yc = self.critic_targets(s2, r, c, d)
        critic_loss = ensemble_mse(self.critic(s, a), y)
        cost_loss = ensemble_mse(self.cost_critic(s, a), yc)
        self.minimize("critic", critic_loss)
        self.minimize("cost_critic", cost_loss)
        return {"critic_loss": critic_loss.item(), "cost_critic_loss": cost_loss.item(), "q_target": y.mean().item(),
                "qc_target": yc.mean().item()}

    def cost_penalty(self, qc: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """mu (Qc - kappa) averaged, with mu from the PID controller fed with this batch."""
        multiplier = self.pid.step(qc.detach())
        return (multiplier * (qc - self.qc_threshold)).mean(), multiplier

    def update_actor(self, s) -> Dict[str, float]:
        """One step of the subclass's actor (and the PID multiplier)."""
        raise NotImplementedError

    def update(self, batch):
        s, a, r, c, s2, d = self.unpack(batch)
        stats = {"vae_loss": self.update_vae(s, a)}
        stats.update(self.update_critics(s, a, r, c, s2, d))
        stats.update(self.update_actor(s))
        for target, source in ((self.critic_target, self.critic), (self.cost_critic_target, self.cost_critic),
                               (self.actor_target, self.actor)):
            soft_update(target, source, self.cfg.tau)
        self.updates += 1
        return stats


class BCQLag(LagrangianAgent):
    __doc__ = "BCQ-Lag (see the module docstring)."

    def __init__(self, state_dim: int, act_dim: int, cfg: BCQLagConfig, seqs=None):
        super().__init__(state_dim, act_dim, cfg, seqs)
        self.actor = PerturbationActor(state_dim, act_dim, cfg.hidden, cfg.phi)
        self.actor_target = target_copy(self.actor)
        self.add_optimizer("actor", self.actor.parameters(), cfg.actor_lr)
        self.add_optimizer("critic", self.critic.parameters(), cfg.critic_lr)
        self.add_optimizer("cost_critic", self.cost_critic.parameters(), cfg.critic_lr)
        self.add_optimizer("vae", self.vae.parameters(), cfg.vae_lr)

    def next_actions(self, s2):
        return self.actor_target(s2, self.vae.decode(s2))

    def policy(self, states):
        z = torch.zeros(states.shape[0], self.vae.latent, device=states.device)  # the prior's mode
        return self.actor(states, self.vae.decode(states, z))

    def update_actor(self, s) -> Dict[str, float]:
        with frozen(self.critic, self.cost_critic, self.vae):
            a = self.actor(s, self.vae.decode(s))  # (B, A)
            q = torch.min(*twin_min(self.critic(s, a)))  # (B,)
            qc = torch.min(*twin_min(self.cost_critic(s, a)))
            penalty, multiplier = self.cost_penalty(qc)
            loss = -q.mean() + penalty
            self.minimize("actor", loss)
        return {"actor_loss": loss.item(), "qc_pi": qc.mean().item(), "multiplier": multiplier.item()}


class BEARLag(LagrangianAgent):
    __doc__ = "BEAR-Lag (see the module docstring)."

    def __init__(self, state_dim: int, act_dim: int, cfg: BEARLagConfig, seqs=None):
        super().__init__(state_dim, act_dim, cfg, seqs)
        self.actor = TanhGaussianActor(state_dim, act_dim, cfg.hidden)
        self.actor_target = target_copy(self.actor)
        self.log_alpha = nn.Parameter(torch.zeros(()))  # the MMD constraint's multiplier
        self.add_optimizer("actor", self.actor.parameters(), cfg.actor_lr)
        self.add_optimizer("critic", self.critic.parameters(), cfg.critic_lr)
        self.add_optimizer("cost_critic", self.cost_critic.parameters(), cfg.critic_lr)
        self.add_optimizer("vae", self.vae.parameters(), cfg.vae_lr)
        self.add_optimizer("alpha", [self.log_alpha], cfg.alpha_lr)

    def next_actions(self, s2):
        return self.actor_target.sample(s2)[0]

    def policy(self, states):
        return self.actor.deterministic(states)

    def update_actor(self, s) -> Dict[str, float]:
        cfg = self.cfg
        B, n = s.shape[0], cfg.mmd_samples
        with frozen(self.critic, self.cost_critic, self.vae):
            behaviour = self.vae.decode_raw(s.unsqueeze(1).expand(-1, n, -1))  # (B, n, A), before the tanh
            a, u = self.actor.sample(s.repeat_interleave(n, 0))  # (B*n, A) each
            a, u = a.view(B, n, -1), u.view(B, n, -1)
            divergence = mmd(behaviour, u, cfg.kernel, cfg.mmd_sigma)  # (B,)
            q = torch.min(*twin_min(self.critic(s, a[:, 0])))  # (B,)
            qc = torch.min(*twin_min(self.cost_critic(s, a[:, 0])))
            penalty, multiplier = self.cost_penalty(qc)
            alpha = self.log_alpha.exp().detach()
            value = -q if int(self.updates) >= cfg.warmup_steps else torch.zeros_like(q)
            loss = (value + alpha * (divergence - cfg.mmd_threshold)).mean() + penalty
            self.minimize("actor", loss)
        # Dual ascent on the MMD constraint (BEAR's code: with this step's MMD).
        alpha_loss = -(self.log_alpha.exp() * (divergence.detach() - cfg.mmd_threshold)).mean()
        self.minimize("alpha", alpha_loss)
        with torch.no_grad():
            self.log_alpha.clamp_(-5.0, 10.0)
        return {"actor_loss": loss.item(), "mmd": divergence.mean().item(), "alpha": self.log_alpha.exp().item(),
                "qc_pi": qc.mean().item(), "multiplier": multiplier.item()}


def cpq_target(rewards, dones, q_next, qc_next, gamma: float, threshold) -> torch.Tensor:
    """CPQ's constraints-penalized backup r + gamma (1 - d) 1[Qc'(s', a') <= kappa] Q'(s', a'), (B,)."""
    return rewards + gamma * (1.0 - dones) * (qc_next <= threshold).float() * q_next


def cpq_cost_critic_loss(qc: torch.Tensor, target: torch.Tensor, qc_ood: torch.Tensor, mask: torch.Tensor,
                         alpha: torch.Tensor, threshold: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """sum_e MSE(Qc_e, y) - alpha (E_nu[Qc] - kappa_c) and E_nu[Qc].

    qc (E, B) the cost critics on the data, target (B,), qc_ood (E, n, B) on n policy
    actions per state, mask (n, B) 1 for the OOD ones (averaged as OSRL: mean over the n
    samples of mask * Qc, then over states and members)."""
    ood_value = (mask.unsqueeze(0) * qc_ood).mean(1).mean()  # scalar
    return ensemble_mse(qc, target) - alpha * (ood_value - threshold), ood_value


class CPQ(Agent):
    __doc__ = "CPQ (see the module docstring)."

    def __init__(self, state_dim: int, act_dim: int, cfg: CPQConfig, seqs=None):
        super().__init__(cfg, seqs)
        self.actor = TanhGaussianActor(state_dim, act_dim, cfg.hidden)
        self.critic = Ensemble(state_dim + act_dim, cfg.hidden, cfg.num_q)
        self.cost_critic = Ensemble(state_dim + act_dim, cfg.hidden, cfg.num_q)
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        self.vae = VAE(state_dim, act_dim, cfg.vae_hidden, 2 * act_dim)
        self.register_buffer("log_alpha", torch.tensor(0.0))  # updated by hand, as OSRL
        self.add_optimizer("actor", self.actor.parameters(), cfg.actor_lr)
        self.add_optimizer("critic", self.critic.parameters(), cfg.critic_lr)
        self.add_optimizer("cost_critic", self.cost_critic.parameters(), cfg.critic_lr)
        self.add_optimizer("vae", self.vae.parameters(), cfg.vae_lr)

    @property
    def ood_threshold(self) -> torch.Tensor:
        return self.cfg.qc_scalar * self.qc_threshold

    def policy(self, states):
        return self.actor.deterministic(states)

    def update_vae(self, s, a) -> float:
        recon, mean, std = self.vae(s, a)
        loss = vae_loss(recon, a, mean, std, self.cfg.beta)
        self.minimize("vae", loss)
        return loss.item()

    def update_critic(self, s, a, r, s2, d) -> float:
        with torch.no_grad():
            a2, _ = self.actor.sample(s2)  # (B, A)
            q_next = self.critic_target(s2, a2).min(0).values  # (B,)
            qc_next = self.cost_critic_target(s2, a2).min(0).values
            y = cpq_target(r, d, q_next, qc_next, self.cfg.gamma, self.qc_threshold)
        loss = ensemble_mse(self.critic(s, a), y)
        self.minimize("critic", loss)
        return loss.item()

    def ood_actions(self, s) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """n policy actions per state and CPQ's OOD mask: states (n*B, S), actions (n*B, A), mask (n, B)."""
        n, B = self.cfg.samples, s.shape[0]
        with torch.no_grad():
            s_rep = s.unsqueeze(0).expand(n, -1, -1).reshape(n * B, -1)  # sample-major
            a_rep, _ = self.actor.sample(s_rep)
            mean, std = self.vae.encode(s_rep, a_rep)
            kl = gaussian_kl(mean, std).view(n, B)
        return s_rep, a_rep, ood_mask(kl, self.cfg.ood_quantile)

    def update_cost_critic(self, s, a, c, s2, d) -> Dict[str, float]:
        n, B = self.cfg.samples, s.shape[0]
        with torch.no_grad():
            a2, _ = self.actor.sample(s2)
            y = c + self.cfg.gamma * (1.0 - d) * self.cost_critic_target(s2, a2).min(0).values  # (B,)
        s_rep, a_rep, mask = self.ood_actions(s)
        if self.cfg.penalty_gradient:  # the CPQ paper: the penalty raises Qc on OOD actions
            qc_ood = self.cost_critic(s_rep, a_rep).view(-1, n, B)  # (E, n, B)
        else:
            with torch.no_grad():
                qc_ood = self.cost_critic_target(s_rep, a_rep).min(0).values.view(1, n, B)
        alpha = self.log_alpha.exp()
        loss, ood_value = cpq_cost_critic_loss(self.cost_critic(s, a), y, qc_ood, mask, alpha, self.ood_threshold)
        self.minimize("cost_critic", loss)
        with torch.no_grad():  # dual ascent on log alpha, as OSRL
            self.log_alpha.add_(self.cfg.alpha_lr * alpha * (self.ood_threshold - ood_value.detach()))
            self.log_alpha.clamp_(-5.0, 5.0)
        return {"cost_critic_loss": loss.item(), "qc_ood": ood_value.item(), "alpha": self.log_alpha.exp().item()}

    def update_actor(self, s) -> Dict[str, float]:
        with frozen(self.critic, self.cost_critic):
            a, _ = self.actor.sample(s)
            q = self.critic(s, a).min(0).values  # (B,)
            qc = self.cost_critic(s, a).min(0).values
            safe = (qc <= self.qc_threshold).float()
            loss = -(safe * q).mean()
            self.minimize("actor", loss)
        return {"actor_loss": loss.item(), "qc_pi": qc.mean().item(), "safe_share": safe.mean().item()}

    def update(self, batch):
        s, a, r, c, s2, d = self.unpack(batch)
        stats = {"vae_loss": self.update_vae(s, a), "critic_loss": self.update_critic(s, a, r, s2, d)}
        stats.update(self.update_cost_critic(s, a, c, s2, d))
        stats.update(self.update_actor(s))
        for target, source in ((self.critic_target, self.critic), (self.cost_critic_target, self.cost_critic)):
            soft_update(target, source, self.cfg.tau)
        self.updates += 1
        return stats


# ---------------------------------------------------------------------------- registry


def builder(agent_cls, cfg: AgentConfig):
    """An `sdt.train.AGENTS` entry: fn(state_dim, act_dim, scale, seqs) -> agent."""

    def build(state_dim: int, act_dim: int, scale: str, seqs=None):
        return agent_cls(state_dim, act_dim, scaled(cfg, scale), seqs)

    build.__doc__ = f"{agent_cls.__name__} at a scale (`cpu` or `paper`)."
    return build


AGENTS = {
    "bcq-lag": builder(BCQLag, BCQLagConfig()),
    "bear-lag": builder(BEARLag, BEARLagConfig()),
    "cpq": builder(CPQ, CPQConfig()),
}
