"""The Specification-conditioned Decision Transformer (paper Section 4) and its kin.

A causal GPT over K timesteps.  Each step contributes one token per conditioning scalar,
in a configurable order, then the state and the action; SDT's order is the paper's
(suffix, prefix, return-to-go, state, action).  Each token has its own linear embedding
plus a learned timestep embedding.  The action of step t is predicted from the output of
step t's state token, which the causal mask keeps from seeing a_t.  The policy is a
tanh-squashed Gaussian trained by maximum likelihood plus an entropy bonus whose weight
(the temperature) is tuned towards a target entropy (Eq. 4; as OSRL's CDT and ODT).

Dropping the prefix and/or suffix tokens gives the paper's ablations, `rtg` alone is a
stochastic DT, (`rtg`, `reward_prefix`) the DT + reward prefix of Appendix C and
(`rtg`, `ctg`) CDT's conditioning.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .conditioning import TOKENS


@dataclass
class ModelConfig:
    state_dim: int  # observation size
    act_dim: int  # action size (actions in [-1, 1])
    tokens: Tuple[str, ...] = ("suffix", "prefix", "rtg")  # conditioning tokens per step, in order
    context: int = 10  # K: timesteps seen by the transformer
    embed: int = 128  # width of every token embedding and of the residual stream
    layers: int = 3  # transformer blocks
    heads: int = 8  # attention heads per block
    dropout: float = 0.1  # on embeddings, attention and MLP outputs
    max_timestep: int = 1000  # size of the timestep embedding (>= episode length)
    log_std_min: float = -5.0  # bounds of the Gaussian's log standard deviation
    log_std_max: float = 2.0
    init_temperature: float = 0.1  # initial entropy weight lambda
    target_entropy: Optional[float] = None  # tuned towards this; default -act_dim

    def __post_init__(self):
        self.tokens = tuple(self.tokens)
        unknown = [t for t in self.tokens if t not in TOKENS]
        if unknown:
            msg = f"unknown conditioning tokens {unknown}; choose from {tuple(TOKENS)}"
            raise ValueError(msg)
        if self.embed % self.heads:
            msg = f"embed ({self.embed}) must be a multiple of heads ({self.heads})"
            raise ValueError(msg)
        if self.target_entropy is None:
            self.target_entropy = -float(self.act_dim)

    def to_dict(self) -> dict:
        return asdict(self)


class Block(nn.Module):
    """Pre-LayerNorm transformer block with causal self-attention."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.heads, self.dropout = cfg.heads, cfg.dropout
        self.ln1, self.ln2 = nn.LayerNorm(cfg.embed), nn.LayerNorm(cfg.embed)
        self.qkv = nn.Linear(cfg.embed, 3 * cfg.embed)
        self.proj = nn.Linear(cfg.embed, cfg.embed)
        self.mlp = nn.Sequential(nn.Linear(cfg.embed, 4 * cfg.embed), nn.GELU(), nn.Linear(4 * cfg.embed, cfg.embed))
        self.drop = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()  # p = 0 still costs a pass

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor], rows: Optional[slice] = None) -> torch.Tensor:
        """x: (B, L, D).  mask: (B or 1, 1, Lq, L) bool, True where a query may attend to a
        key; None for plain causal attention.  `rows`: compute only these token positions,
        (B, Lq, D) (`mask` then holds their rows): they still attend to every key, but
        the other queries, their projection and their MLP are never computed."""
        B, L, D = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        if rows is not None:
            assert mask is not None, "top-left-aligned is_causal is wrong for a subset of queries: pass their mask rows"
            x, q = x[:, rows], q[:, :, rows]
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=mask is None,
                                              dropout_p=self.dropout if self.training else 0.0)  # (B, H, Lq, D/H)
        x = x + self.drop(self.proj(attn.transpose(1, 2).reshape(B, -1, D)))  # (B, Lq, D)
        return x + self.drop(self.mlp(self.ln2(x)))


class DecisionTransformer(nn.Module):
    """Tokens per step: cfg.tokens (each a scalar), state, action."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed
        self.per_step = len(cfg.tokens) + 2
        self.embed_cond = nn.ModuleDict({name: nn.Linear(1, d) for name in cfg.tokens})
        self.embed_state = nn.Linear(cfg.state_dim, d)
        self.embed_action = nn.Linear(cfg.act_dim, d)
        self.embed_time = nn.Embedding(cfg.max_timestep, d)
        self.ln_in = nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.layers))
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, 2 * cfg.act_dim)  # mean and log-std
        self.log_temperature = nn.Parameter(torch.tensor(math.log(cfg.init_temperature)))
        self.apply(self._init)
        # Causal over the interleaved tokens, built once (not saved: checkpoints stay as they were).
        L = cfg.context * self.per_step
        self.register_buffer("causal", torch.ones(L, L, dtype=torch.bool).tril(), persistent=False)

    @staticmethod
    def _init(m: nn.Module):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, cond: Dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor,
                timesteps: torch.Tensor, valid: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """cond[name]: (B, K); states (B, K, S); actions (B, K, A); timesteps (B, K) int;
        valid (B, K) bool (False for left padding).  Returns the mean and log-std (before
        the tanh) of the action distribution at every step, (B, K, A) each."""
        B, K = states.shape[:2]
        assert K <= self.cfg.context, f"{K} steps, but the model's context is {self.cfg.context}"
        x = self.drop(self.ln_in(self.embed(cond, states, actions, timesteps)))  # (B, K*P, D)
        mask = self.attention_mask(valid)
        for block in self.blocks[:-1]:
            x = block(x, mask)
        # Only the state tokens are read out, and after the last attention a token depends
        # on nothing but itself: the last block computes their rows only (a fifth of its
        # projection and MLP with SDT's five tokens per step).
        rows = slice(self.per_step - 2, None, self.per_step)  # the state tokens
        L = x.shape[1]
        last_mask = self.causal[None, None, :L, :L][:, :, rows] if mask is None else mask[:, :, rows]
        h = self.ln_out(self.blocks[-1](x, last_mask, rows=rows))  # (B, K, D)
        mean, log_std = self.head(h).chunk(2, dim=-1)
        log_std = self.cfg.log_std_min + 0.5 * (self.cfg.log_std_max - self.cfg.log_std_min) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def embed(self, cond: Dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor,
              timesteps: torch.Tensor) -> torch.Tensor:
        """The interleaved token embeddings (B, K*P, D): per step the conditioning tokens,
        the state and the action, each plus the step's timestep embedding."""
        B, K = states.shape[:2]
        time = self.embed_time(timesteps.clamp(0, self.cfg.max_timestep - 1))  # (B, K, D)
        parts = [self.embed_state(states)[:, :, None], self.embed_action(actions)[:, :, None]]  # (B, K, 1, D) each
        if self.cfg.tokens:
            parts.insert(0, self._embed_cond(cond))  # (B, K, C, D)
        return (torch.cat(parts, dim=2) + time[:, :, None]).reshape(B, K * self.per_step, -1)

    def _embed_cond(self, cond: Dict[str, torch.Tensor]) -> torch.Tensor:
        """All conditioning tokens at once, (B, K, C, D): token c's Linear(1, D) is
        cond_c * w_c + b_c, so one broadcast multiply-add replaces C small matmuls."""
        mods = [self.embed_cond[name] for name in self.cfg.tokens]
        w = torch.stack([m.weight[:, 0] for m in mods])  # (C, D)
        b = torch.stack([m.bias for m in mods])  # (C, D)
        c = torch.stack([cond[name] for name in self.cfg.tokens], dim=-1)  # (B, K, C)
        return torch.addcmul(b, c[..., None], w)

    def attention_mask(self, valid: torch.Tensor) -> Optional[torch.Tensor]:
        """(B, 1, L, L) bool: causal, and nobody attends to left padding (a padded query
        attends to itself only, to keep softmax finite; its output is unused).  None when
        no step is padded: the attention is then plain causal (`is_causal`), with no mask."""
        if bool(valid.all()):
            return None
        L = valid.shape[1] * self.per_step
        key_ok = valid.repeat_interleave(self.per_step, dim=1)  # (B, L)
        causal = self.causal[:L, :L]
        return ((causal & key_ok[:, None, :]) | torch.eye(L, dtype=torch.bool, device=valid.device))[:, None]

    @property
    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp()


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _normal_log_prob(u, mean, log_std) -> torch.Tensor:
    """log N(u; mean, exp(log_std)), elementwise (as torch.distributions.Normal, without
    building a distribution and validating its arguments on every step)."""
    return -0.5 * ((u - mean) * torch.exp(-log_std)).pow(2) - log_std - _HALF_LOG_2PI


def tanh_gaussian_log_prob(mean, log_std, action, eps: float = 1e-6) -> torch.Tensor:
    """log pi(action) for a = tanh(u), u ~ N(mean, std): per step, summed over actions."""
    action = action.clamp(-1 + eps, 1 - eps)
    u = torch.atanh(action)
    return (_normal_log_prob(u, mean, log_std) - torch.log1p(-action.pow(2) + eps)).sum(-1)


def sample_tanh_gaussian(mean, log_std, deterministic: bool = False):
    """An action and its log-probability (reparameterized)."""
    if deterministic:
        a = torch.tanh(mean)
        return a, tanh_gaussian_log_prob(mean, log_std, a)
    u = mean + log_std.exp() * torch.randn_like(mean)
    a = torch.tanh(u)
    logp = (_normal_log_prob(u, mean, log_std) - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return a, logp


def sdt_loss(model: DecisionTransformer, batch: Dict[str, torch.Tensor]):
    """Eq. (4): -log-likelihood - lambda * entropy over the valid steps, plus the
    temperature loss lambda * (entropy - target).  The entropy of the tanh-Gaussian is
    estimated from one reparameterized sample per step.  Returns (loss, stats)."""
    mean, log_std = model(batch["cond"], batch["states"], batch["actions"], batch["timesteps"], batch["valid"])
    valid = batch["valid"].float()
    n = valid.sum().clamp(min=1)
    nll = -(tanh_gaussian_log_prob(mean, log_std, batch["actions"]) * valid).sum() / n
    _, logp = sample_tanh_gaussian(mean, log_std)
    entropy = -(logp * valid).sum() / n
    lam = model.temperature.detach()
    temperature_loss = model.temperature * (entropy - model.cfg.target_entropy).detach()
    loss = nll - lam * entropy + temperature_loss
    stats = {"nll": nll.item(), "entropy": entropy.item(), "temperature": lam.item()}
    return loss, stats


class MLPPolicy(nn.Module):
    """BC-safe's policy (and RvS's): an MLP from the state (and optional conditioning
    scalars) to a deterministic action in [-1, 1]."""

    def __init__(self, state_dim: int, act_dim: int, cond_dim: int = 0, hidden: Tuple[int, ...] = (256, 256)):
        super().__init__()
        layers, width = [], state_dim + cond_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.net = nn.Sequential(*layers, nn.Linear(width, act_dim), nn.Tanh())
        self.cond_dim = cond_dim

    def forward(self, states: torch.Tensor, cond: Optional[torch.Tensor] = None) -> torch.Tensor:
        x = states if cond is None else torch.cat([states, cond], dim=-1)
        return self.net(x)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

