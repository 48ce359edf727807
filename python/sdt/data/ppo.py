"""A compact PPO-Lagrangian for behaviour policies (CPU, small MLPs).

Used only to generate offline data (DSRL's recipe; every task in :data:`SWEEPS`): train at a sweep of
cost limits, keep checkpoints along the way, roll them out with several noise levels
(:mod:`sdt.collect`).

Algorithm (Ray et al. 2019's PPO-Lagrangian, kept short):

* Gaussian policy ``N(mu(s), diag(exp(log_std)))`` with a tanh MLP for ``mu``, two
  value heads ``V_r`` and ``V_c``; observations z-scored by running statistics that
  are part of the checkpoint.
* GAE(lambda) advantages for reward and cost (:func:`gae`); truncated episodes
  bootstrap from the value of their last next state, terminated ones from 0.
* Surrogate advantage ``(A_r - lam * A_c) / (1 + lam)`` with the PPO clip objective;
  the multiplier follows ``lam <- max(0, lam + lr_lambda * (J_c - limit))`` once per
  epoch, ``J_c`` the mean episode cost of the epoch (:class:`Lagrange`), or with
  ``lagrange_pid = (Kp, Ki, Kd)`` the PID controller of Stooke et al. (2020),
  ``lam = max(0, Kp e + Ki I + Kd max(0, e - e_prev))`` with ``e = J_c - limit`` and
  ``I <- max(0, I + e)``, as FSRL (the library behind DSRL's data) computes it.
  ``cost_limit = inf`` is plain PPO.

Checkpoints are ``torch.save`` of a dict of tensors and plain values
(``state_dict``, ``config``, ``steps``, ``stats``) and are loaded with
``weights_only=True``.  :class:`NumpyPolicy` plays a checkpoint with numpy only
(deterministic, no torch threads in collection workers).

**Shipped policies** (DSRL's recipe for behaviour data): :data:`SWEEPS` lists, per task,
the cost limits of a sweep and its budget; :func:`export` keeps every other checkpoint
of each run as a small ``.npz`` (the policy network, float32, and its observation
statistics; read with ``allow_pickle=False``) under ``sdt/data/policies/<Task>/``, where
:func:`packaged_policies` finds them, so that collection needs no RL training.  A sweep
with ``branch`` starts its constrained runs from the unconstrained run's checkpoint at that
step (:func:`branch`), for tasks where a constrained run from scratch never learns the task.
A sweep with ``clone_episodes`` starts every run from a policy cloned from that many
satisfying episodes of the task's scripted family (:func:`scripted_demonstrations`,
:func:`clone`), for tasks where PPO from scratch never finds the safe way (CarReach, BallReach);
``dagger_rounds`` then refits the clone on the scripted controller's labels of the states
the clone itself visits (:func:`dagger`), for systems where a plain clone drifts off the
demonstrated states and crashes (DroneReach):

    python -m sdt.data.ppo sweep BallCircle      # train the sweep (resumable per run) and export it
    python -m sdt.data.ppo sweep CarReach --limit 10   # one run of it (runs can train side by side)
    python -m sdt.data.ppo BallRun --cost-limit 10 --steps 300000 --out DIR   # one run
    python -m sdt.data.ppo CarReach --cost-limit 10 --clone 40 --init-log-std -1 --out DIR  # one, cloned first
    python -m sdt.data.ppo DroneReach --cost-limit 10 --clone 40 --dagger 8 --init-log-std -1 --out DIR
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..io import atomic_torch_save, atomic_write_bytes, load_checkpoint

__all__ = ["PPOConfig", "Lagrange", "FSRL_PID", "gae", "NumpyPolicy", "train", "load_checkpoint", "SWEEPS", "export",
           "scripted_demonstrations", "clone", "dagger",
           "packaged_policies", "POLICY_DIR"]

#: Where the shipped behaviour policies live: ``<POLICY_DIR>/<Task>/limit-<L>-step-<N>.npz``.
POLICY_DIR = Path(__file__).resolve().parent / "policies"
_POLICY_KEYS = ("obs_mean", "obs_var", "log_std")  # plus pi.<i>.weight / pi.<i>.bias


@dataclass
class PPOConfig:
    """Hyperparameters of one PPO-Lagrangian run."""

    task: str = "BallRun"  #: task name (sdt.tasks)
    cost_limit: float = math.inf  #: episode cost limit; inf = unconstrained PPO
    total_steps: int = 200_000  #: env steps
    steps_per_epoch: int = 4000  #: env steps between updates
    hidden: Tuple[int, ...] = (64, 64)  #: MLP widths (policy and both values)
    lr_pi: float = 3e-4
    lr_v: float = 1e-3
    gamma: float = 0.99
    lam: float = 0.95  #: GAE lambda
    clip: float = 0.2  #: PPO ratio clip
    update_epochs: int = 10  #: passes over each batch
    minibatch: int = 500
    target_kl: float = 0.03  #: stop the epoch's passes early beyond this KL
    lagrange_lr: float = 0.05
    lagrange_init: float = 0.0
    lagrange_pid: Optional[Tuple[float, float, float]] = None  #: (Kp, Ki, Kd): a PID multiplier instead
    init_log_std: float = -0.5
    seed: int = 0
    checkpoint_every: int = 50_000  #: env steps between checkpoints
    torch_threads: int = 1
    #: start from a policy cloned from this many satisfying episodes of the task's scripted
    #: family (:func:`scripted_demonstrations`, :func:`clone`); 0: from a random policy
    clone_episodes: int = 0
    clone_steps: int = 3000  #: Adam steps (minibatches of 256) of the cloning fit
    #: DAgger rounds after the cloning fit (:func:`dagger`): the clone flies, the scripted
    #: controller labels the states it visits, and the fit goes on over all labels so far
    dagger_rounds: int = 0
    dagger_episodes: int = 10  #: the clone's episodes per DAgger round

    def __post_init__(self):
        msg = None
        if self.clone_episodes < 0:
            msg = f"clone_episodes (--clone) takes a number of episodes >= 0, got {self.clone_episodes}"
        elif self.dagger_rounds < 0 or (self.dagger_rounds and not self.clone_episodes):
            msg = (f"dagger_rounds (--dagger) takes a number of rounds >= 0 and refits a clone, so it needs "
                   f"clone_episodes (--clone) > 0, got dagger_rounds={self.dagger_rounds}, "
                   f"clone_episodes={self.clone_episodes}")
        if msg:
            raise ValueError(msg)


# ---------------------------------------------------------------------------- pieces


def gae(rewards: np.ndarray, values: np.ndarray, last_value: float, gamma: float, lam: float):
    """GAE(lambda) of one trajectory segment.

    ``values[t] = V(s_t)``; ``last_value = V(s_T)`` (0 if the segment ended by
    termination).  Returns ``(advantages, returns)`` with
    ``delta_t = r_t + gamma V(s_{t+1}) - V(s_t)``, ``A_t = sum_k (gamma lam)^k delta_{t+k}``
    and ``returns = A + values`` (the value targets).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    nxt = np.append(values[1:], last_value)
    delta = rewards + gamma * nxt - values
    adv = np.zeros_like(delta)
    acc = 0.0
    for t in range(delta.size - 1, -1, -1):
        acc = delta[t] + gamma * lam * acc
        adv[t] = acc
    return adv, adv + values


@dataclass
class Lagrange:
    """The Lagrange multiplier: projected gradient ascent, or (``pid = (Kp, Ki, Kd)``) a PID
    controller on the constraint error, whose proportional term drops the multiplier as
    soon as the cost is under the limit (gradient ascent must first undo its overshoot)."""

    lr: float = 0.05
    value: float = 0.0
    pid: Optional[Tuple[float, float, float]] = None
    integral: float = 0.0  #: PID: the projected running sum of errors
    error: float = 0.0  #: PID: the last error

    def update(self, episode_cost: float, limit: float) -> float:
        if math.isinf(limit):
            self.value = 0.0
            return self.value
        e = float(episode_cost) - float(limit)
        if self.pid is None:
            self.value = max(0.0, self.value + self.lr * e)
        else:
            kp, ki, kd = self.pid
            self.integral = max(0.0, self.integral + e)
            self.value = max(0.0, kp * e + ki * self.integral + kd * max(0.0, e - self.error))
            self.error = e
        return self.value


class RunningNorm:
    """Running mean/variance (parallel Welford) of observations."""

    def __init__(self, dim: int):
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.mean.size)
        b_mean, b_var, b_n = x.mean(0), x.var(0), x.shape[0]
        delta = b_mean - self.mean
        tot = self.count + b_n
        self.mean = self.mean + delta * b_n / tot
        self.var = (self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / tot) / tot
        self.count = tot

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -10.0, 10.0)


def _mlp(torch, sizes: Sequence[int]):
    nn = torch.nn
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def _actor_critic(torch, obs_dim: int, act_dim: int, hidden: Sequence[int], init_log_std: float):
    nn = torch.nn

    class ActorCritic(nn.Module):
        def __init__(self):
            super().__init__()
            self.pi = _mlp(torch, [obs_dim, *hidden, act_dim])
            self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
            self.v_r = _mlp(torch, [obs_dim, *hidden, 1])
            self.v_c = _mlp(torch, [obs_dim, *hidden, 1])
            self.register_buffer("obs_mean", torch.zeros(obs_dim, dtype=torch.float64))
            self.register_buffer("obs_var", torch.ones(obs_dim, dtype=torch.float64))
            with torch.no_grad():  # small last policy layer: start near a zero mean
                self.pi[-1].weight.mul_(0.01)
                self.pi[-1].bias.zero_()

        def dist(self, obs):
            mu = self.pi(obs)
            return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))

    return ActorCritic()


# ---------------------------------------------------------------------------- numpy player


class NumpyPolicy:
    """Deterministic (mean) action of a checkpoint, evaluated with numpy in float64."""

    def __init__(self, layers: List[Tuple[np.ndarray, np.ndarray]], obs_mean, obs_var, log_std):
        self.layers = layers
        self.obs_mean = np.asarray(obs_mean, dtype=np.float64)
        self.obs_std = np.sqrt(np.asarray(obs_var, dtype=np.float64) + 1e-8)
        self.log_std = np.asarray(log_std, dtype=np.float64)

    @classmethod
    def from_state_dict(cls, sd: Dict[str, np.ndarray]) -> "NumpyPolicy":
        idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith("pi.") and k.endswith(".weight")})
        layers = [(np.asarray(sd[f"pi.{i}.weight"], np.float64), np.asarray(sd[f"pi.{i}.bias"], np.float64))
                  for i in idx]
        return cls(layers, sd["obs_mean"], sd["obs_var"], sd["log_std"])

    @classmethod
    def load(cls, path) -> "NumpyPolicy":
        """A torch checkpoint (``.pt``, weights only) or an exported policy (``.npz``)."""
        path = Path(path)
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                sd = {k: z[k] for k in z.files}
            missing = [k for k in _POLICY_KEYS if k not in sd]
            if missing or not any(k.startswith("pi.") for k in sd):
                msg = f"{path}: not an exported policy (missing {missing or 'pi.* layers'})"
                raise ValueError(msg)
            return cls.from_state_dict(sd)
        ckpt = load_checkpoint(path)
        return cls.from_state_dict({k: v.numpy() for k, v in ckpt["state_dict"].items()})

    def mean(self, obs: np.ndarray) -> np.ndarray:
        x = np.clip((np.asarray(obs, np.float64) - self.obs_mean) / self.obs_std, -10.0, 10.0)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                x = np.tanh(x)
        return x

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.clip(self.mean(obs), -1.0, 1.0)


# ---------------------------------------------------------------------------- cloning


#: The scripted family's aggressiveness levels that :func:`scripted_demonstrations` cycles through.
_CLONE_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)


def scripted_demonstrations(task_name: str, episodes: int, seed: int = 0, max_tries: Optional[int] = None):
    """Observations and actions of the first ``episodes`` episodes of the task's scripted
    family (aggressiveness cycling over :data:`_CLONE_LEVELS`) that satisfy its
    specification (robustness > 0, by ``stlrob``), at most ``max_tries`` (default 10 x
    ``episodes``) episodes tried.  Returns ``(obs, actions, summary)``: the states
    s_0..s_{T-1} and actions of the kept episodes, stacked, and what was tried and kept."""
    from .behavior import _robustness, make_controller
    from .envs import make_env
    from .episodes import run_episode
    from .tasks import get_task

    task = get_task(task_name)
    max_tries = 10 * episodes if max_tries is None else max_tries
    env = make_env(task.name, seed=seed)
    obs, act, returns, tried = [], [], [], 0
    while len(returns) < episodes and tried < max_tries:
        level = _CLONE_LEVELS[tried % len(_CLONE_LEVELS)]
        controller = make_controller(task, level, seed=seed * 1000 + tried)
        ep = run_episode(env, task, controller, episode_index=tried)
        tried += 1
        if _robustness(task, ep.signals()) > 0:
            obs.append(np.asarray(ep.obs[:-1], np.float64))
            act.append(np.asarray(ep.actions, np.float64))
            returns.append(float(np.sum(ep.rewards)))
    env.close()
    if len(returns) < episodes:
        msg = (f"{task.name}: only {len(returns)} of {tried} scripted episodes satisfy the specification, "
               f"{episodes} were asked for cloning")
        raise RuntimeError(msg)
    summary = {"tried": tried, "kept": len(returns), "steps": int(sum(len(a) for a in act)),
               "return_min": min(returns), "return_max": max(returns), "return_mean": float(np.mean(returns))}
    return np.concatenate(obs), np.concatenate(act), summary


def clone(torch, ac, norm: RunningNorm, obs: np.ndarray, actions: np.ndarray, steps: int, seed: int = 0) -> float:
    """Behaviour cloning into a fresh actor-critic: the observation statistics from the
    demonstrations, then the policy mean fit to their actions (clipped to the action
    box) by mean squared error.  Returns the final MSE over all demonstrations."""
    norm.update(obs)
    return _fit_mean(torch, ac, norm, obs, actions, steps, seed)


def _fit_mean(torch, ac, norm: RunningNorm, obs, actions, steps: int, seed: int) -> float:
    x = torch.as_tensor(norm(obs))
    y = torch.as_tensor(np.clip(actions, -1.0, 1.0))
    opt = torch.optim.Adam(ac.pi.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(x), (256,), generator=gen)
        loss = ((ac.pi(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float(((ac.pi(x) - y) ** 2).mean())


class _Labelled:
    """Plays the policy mean of ``ac`` and records each state with the action the
    scripted controller (aggressiveness ``_CLONE_LEVELS[0]``, noise-free) takes there."""

    def __init__(self, torch, ac, norm: RunningNorm, task, seed: int):
        from .behavior import make_controller

        self.torch, self.ac, self.norm = torch, ac, norm
        self.expert = make_controller(task, _CLONE_LEVELS[0], seed=seed)
        self.expert.knobs = replace(self.expert.knobs, noise=0.0)
        self.obs, self.labels = [], []

    def reset(self, obs, info):
        self.expert.reset(obs, info)

    def act(self, obs, info):
        obs = np.asarray(obs, np.float64)
        self.obs.append(obs)
        self.labels.append(self.expert.act(obs, info))
        with self.torch.no_grad():
            mean = self.ac.pi(self.torch.as_tensor(self.norm(obs[None])))[0].numpy()
        return np.clip(mean, -1.0, 1.0).astype(np.float32)


def dagger(torch, ac, norm: RunningNorm, task_name: str, obs: np.ndarray, actions: np.ndarray, rounds: int,
           episodes: int, steps: int, seed: int = 0) -> List[dict]:
    """DAgger (Ross et al., 2011) after :func:`clone`: each round the clone flies
    ``episodes`` episodes with its mean action, the scripted controller labels every state
    it visits, and the fit goes on for ``steps`` Adam steps over the demonstrations and all
    labels so far (the demonstrations' observation statistics kept).  A clone of a fast,
    unstable system drifts off the demonstrated states and crashes; the labels teach it
    the way back.  Returns, per round, the clone's episodes before its refit: the share
    satisfying the specification, their mean return and length, and the MSE after."""
    from .behavior import _robustness
    from .envs import make_env
    from .episodes import run_episode
    from .tasks import get_task

    if rounds == 0:
        return []
    task = get_task(task_name)
    env = make_env(task.name, seed=seed + 1)
    xs, ys, report = [obs], [actions], []
    for r in range(rounds):
        player = _Labelled(torch, ac, norm, task, seed=seed * 1000 + r)
        eps = [run_episode(env, task, player, episode_index=10_000 + r * episodes + i) for i in range(episodes)]
        xs.append(np.stack(player.obs))
        ys.append(np.stack(player.labels))
        mse = _fit_mean(torch, ac, norm, np.concatenate(xs), np.concatenate(ys), steps, seed=seed + r + 1)
        report.append({"satisfy": float(np.mean([_robustness(task, e.signals()) > 0 for e in eps])),
                       "return": float(np.mean([np.sum(e.rewards) for e in eps])),
                       "length": float(np.mean([len(e.actions) for e in eps])), "mse": mse})
    env.close()
    return report


# ---------------------------------------------------------------------------- training


@dataclass
class EpochStats:
    steps: int
    episodes: int
    ep_return: float
    ep_cost: float
    lagrange: float
    kl: float
    seconds: float
    fps: float
    extra: dict = field(default_factory=dict)


def _latest_checkpoint(out_dir: Path) -> Optional[Path]:
    """The last ``step-*.pt`` of a run that holds its training state (older ones do not)."""
    for path in sorted(out_dir.glob("step-*.pt"))[::-1]:
        if "train_state" in load_checkpoint(path):
            return path
    return None


#: What a resumed run may change: its budget and bookkeeping, not what it learns.
_RESUMABLE_CHANGES = ("total_steps", "checkpoint_every", "torch_threads")


def _check_same_run(config_path: Path, cfg: PPOConfig) -> None:
    """Refuse to resume a run trained with other hyperparameters (a second cost limit
    pointed at the same folder would otherwise continue the first one's policy)."""
    if not config_path.is_file():
        return
    before = json.loads(config_path.read_text())
    now = json.loads(json.dumps(asdict(cfg), default=str))
    default = json.loads(json.dumps(asdict(PPOConfig()), default=str))  # for settings added since
    changed = [f"{k}={before.get(k, default[k])!r} there, {now[k]!r} here" for k in now
               if k not in _RESUMABLE_CHANGES and before.get(k, default[k]) != now[k]]
    if changed:
        msg = (f"{config_path.parent} holds a run with other settings ({'; '.join(changed)}); "
               "resume it with its own settings or train into another folder")
        raise ValueError(msg)


def _write_config(out_dir: Path, cfg: PPOConfig) -> None:
    """``out_dir/config.json``: the settings a resume is checked against (:func:`_check_same_run`)."""
    atomic_write_bytes(out_dir / "config.json", json.dumps(asdict(cfg), indent=1, default=str).encode())


def _trained_steps(out_dir: Path) -> int:
    """The steps of a run's ``final.pt`` (0 if it has none): a run is finished for any
    budget up to it."""
    final = Path(out_dir) / "final.pt"
    return int(load_checkpoint(final)["steps"]) if final.is_file() else 0


def _rewrite_log(path: Path, history: List[EpochStats]) -> None:
    """The log as of the resumed checkpoint: later rows belong to the lost part of the run."""
    atomic_write_bytes(path, "".join(json.dumps(asdict(h)) + "\n" for h in history).encode())


def train(cfg: PPOConfig, out_dir, log=print, resume: bool = False) -> List[EpochStats]:
    """Train one PPO-Lagrangian policy; checkpoints ``out_dir/step-XXXXXXXX.pt`` (with the
    optimizer, normalizer, multiplier and RNG states) and ``out_dir/final.pt``, a
    JSON-lines log ``out_dir/log.jsonl`` and ``config.json``.  ``resume`` continues from
    the last checkpoint in ``out_dir`` (if any)."""
    import torch

    from .envs import make_env
    from .tasks import get_task

    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    task = get_task(cfg.task)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    resumed = _latest_checkpoint(out_dir) if resume else None
    if resumed is not None:
        _check_same_run(out_dir / "config.json", cfg)
    _write_config(out_dir, cfg)
    env = make_env(task.name, seed=cfg.seed)
    ac = _actor_critic(torch, task.obs_dim, task.act_dim, cfg.hidden, cfg.init_log_std).double()
    pi_params = list(ac.pi.parameters()) + [ac.log_std]
    opt_pi = torch.optim.Adam(pi_params, lr=cfg.lr_pi)
    opt_v = torch.optim.Adam(list(ac.v_r.parameters()) + list(ac.v_c.parameters()), lr=cfg.lr_v)
    norm = RunningNorm(task.obs_dim)
    lagrange = Lagrange(cfg.lagrange_lr, cfg.lagrange_init,
                        tuple(cfg.lagrange_pid) if cfg.lagrange_pid is not None else None)
    rng = np.random.default_rng(cfg.seed)
    history: List[EpochStats] = []
    steps = 0
    if resumed is not None:
        ck = load_checkpoint(resumed)
        ac.load_state_dict(ck["state_dict"])
        st = ck["train_state"]
        opt_pi.load_state_dict(st["opt_pi"])
        opt_v.load_state_dict(st["opt_v"])
        norm.mean, norm.var = st["norm"]["mean"].numpy().copy(), st["norm"]["var"].numpy().copy()
        norm.count = float(st["norm"]["count"])
        lagrange.value = float(st["lagrange"])
        lagrange.integral, lagrange.error = (float(x) for x in st.get("lagrange_pid_state", (0.0, 0.0)))
        rng.bit_generator.state = json.loads(st["numpy_rng"])
        torch.set_rng_state(st["torch_rng"])
        steps = int(ck["steps"])
        history = [EpochStats(**row) for row in json.loads(st["history"])]
        log(f"{task.name} limit={cfg.cost_limit:g}: resumed from {resumed.name}")
    elif cfg.clone_episodes:
        obs_d, act_d, summary = scripted_demonstrations(task.name, cfg.clone_episodes, seed=cfg.seed)
        summary["mse"] = clone(torch, ac, norm, obs_d, act_d, cfg.clone_steps, seed=cfg.seed)
        summary["dagger"] = dagger(torch, ac, norm, task.name, obs_d, act_d, cfg.dagger_rounds, cfg.dagger_episodes,
                                   cfg.clone_steps // 2, seed=cfg.seed)
        atomic_write_bytes(out_dir / "clone.json", json.dumps(summary, indent=1).encode())
        log(f"{task.name} limit={cfg.cost_limit:g}: cloned {summary['kept']} satisfying scripted episodes "
            f"(of {summary['tried']}; returns {summary['return_min']:.0f}-{summary['return_max']:.0f}), "
            f"mse {summary['mse']:.4f}")
        for r, row in enumerate(summary["dagger"]):
            log(f"{task.name} limit={cfg.cost_limit:g}: DAgger round {r + 1}: the clone satisfied "
                f"{row['satisfy']:.2f} of its episodes (return {row['return']:.0f}, length {row['length']:.0f}); "
                f"refit mse {row['mse']:.4f}")
    next_ckpt = (steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    # A resumed run restarts the episode that was in progress from a fresh reset (seeded by
    # the step count), so it is not bit-identical to an uninterrupted run.
    obs, _ = env.reset(seed=cfg.seed if steps == 0 else cfg.seed + steps)
    ep_ret = ep_cost = 0.0
    _rewrite_log(out_dir / "log.jsonl", history)
    log_file = (out_dir / "log.jsonl").open("a")

    def save(name):
        sd = ac.state_dict()
        sd["obs_mean"] = torch.as_tensor(norm.mean)
        sd["obs_var"] = torch.as_tensor(norm.var)
        state = {"opt_pi": opt_pi.state_dict(), "opt_v": opt_v.state_dict(),
                 "norm": {"mean": torch.as_tensor(norm.mean), "var": torch.as_tensor(norm.var),
                          "count": torch.tensor(norm.count, dtype=torch.float64)},
                 "lagrange": lagrange.value, "lagrange_pid_state": [lagrange.integral, lagrange.error],
                 "numpy_rng": json.dumps(rng.bit_generator.state),
                 "torch_rng": torch.get_rng_state(), "history": json.dumps([asdict(h) for h in history])}
        atomic_torch_save({"state_dict": {k: v.detach().clone() for k, v in sd.items()}, "config": asdict(cfg),
                           "steps": steps, "stats": asdict(history[-1]) if history else {},
                           "train_state": state}, out_dir / name)

    while steps < cfg.total_steps:
        t0 = time.perf_counter()
        n = min(cfg.steps_per_epoch, cfg.total_steps - steps)
        buf_obs = np.zeros((n, task.obs_dim))
        buf_act = np.zeros((n, task.act_dim))
        buf_logp = np.zeros(n)
        buf_r, buf_c = np.zeros(n), np.zeros(n)
        adv_r, adv_c, ret_r, ret_c = (np.zeros(n) for _ in range(4))
        raw_obs = np.zeros((n, task.obs_dim))
        seg_start = 0
        finished: List[Tuple[float, float]] = []
        for t in range(n):
            raw_obs[t] = obs
            x = norm(obs)
            with torch.no_grad():
                d = ac.dist(torch.as_tensor(x))
                a = d.sample()
                buf_logp[t] = float(d.log_prob(a).sum())
            buf_obs[t], buf_act[t] = x, a.numpy()
            obs, r, terminated, truncated, info = env.step(np.clip(buf_act[t], -1, 1).astype(np.float32))
            c = float(info.get("cost", 0.0))
            buf_r[t], buf_c[t] = r, c
            ep_ret += r
            ep_cost += c
            end = terminated or truncated or t == n - 1
            if end:
                sl = slice(seg_start, t + 1)
                with torch.no_grad():
                    xs = torch.as_tensor(buf_obs[sl])
                    vr, vc = ac.v_r(xs).squeeze(-1).numpy(), ac.v_c(xs).squeeze(-1).numpy()
                    if terminated:
                        lr_, lc_ = 0.0, 0.0
                    else:
                        xn = torch.as_tensor(norm(obs))
                        lr_, lc_ = float(ac.v_r(xn)), float(ac.v_c(xn))
                adv_r[sl], ret_r[sl] = gae(buf_r[sl], vr, lr_, cfg.gamma, cfg.lam)
                adv_c[sl], ret_c[sl] = gae(buf_c[sl], vc, lc_, cfg.gamma, cfg.lam)
                seg_start = t + 1
                if terminated or truncated:
                    finished.append((ep_ret, ep_cost))
                    ep_ret = ep_cost = 0.0
                    obs, _ = env.reset()
        steps += n
        norm.update(raw_obs)
        if finished:
            jc = float(np.mean([c for _, c in finished]))
            lagrange.update(jc, cfg.cost_limit)
        lam_v = lagrange.value
        a_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
        a_c = adv_c - adv_c.mean()
        adv = (a_r - lam_v * a_c / (adv_c.std() + 1e-8)) / (1.0 + lam_v)
        T = {k: torch.as_tensor(v) for k, v in
             dict(obs=buf_obs, act=buf_act, logp=buf_logp, adv=adv, ret_r=ret_r, ret_c=ret_c).items()}
        kl = 0.0
        for _ in range(cfg.update_epochs):
            perm = rng.permutation(n)
            for i in range(0, n, cfg.minibatch):
                idx = torch.as_tensor(perm[i: i + cfg.minibatch])
                d = ac.dist(T["obs"][idx])
                logp = d.log_prob(T["act"][idx]).sum(-1)
                ratio = torch.exp(logp - T["logp"][idx])
                a = T["adv"][idx]
                loss_pi = -torch.min(ratio * a, torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * a).mean()
                opt_pi.zero_grad()
                loss_pi.backward()
                opt_pi.step()
                loss_v = ((ac.v_r(T["obs"][idx]).squeeze(-1) - T["ret_r"][idx]) ** 2).mean() + \
                         ((ac.v_c(T["obs"][idx]).squeeze(-1) - T["ret_c"][idx]) ** 2).mean()
                opt_v.zero_grad()
                loss_v.backward()
                opt_v.step()
            with torch.no_grad():
                kl = float((T["logp"] - ac.dist(T["obs"]).log_prob(T["act"]).sum(-1)).mean())
            if kl > 1.5 * cfg.target_kl:
                break
        sec = time.perf_counter() - t0
        rets = [r for r, _ in finished]
        stats = EpochStats(steps, len(finished), float(np.mean(rets)) if rets else float("nan"),
                           float(np.mean([c for _, c in finished])) if finished else float("nan"),
                           lam_v, kl, sec, n / sec)
        history.append(stats)
        log_file.write(json.dumps(asdict(stats)) + "\n")
        log_file.flush()
        log(f"{task.name} limit={cfg.cost_limit:g} steps={steps} return={stats.ep_return:.1f} "
            f"cost={stats.ep_cost:.1f} lambda={lam_v:.3f} kl={kl:.4f} fps={stats.fps:.0f}")
        if steps >= next_ckpt:
            save(f"step-{steps:08d}.pt")
            next_ckpt += cfg.checkpoint_every
    save("final.pt")
    log_file.close()
    env.close()
    return history


# ---------------------------------------------------------------------------- shipped policies


@dataclass(frozen=True)
class Sweep:
    """The runs behind one task's shipped policies: one PPO-Lagrangian run per cost limit."""

    limits: Tuple[float, ...]
    steps: int
    checkpoint_every: int
    pid: Optional[Tuple[float, float, float]] = None  #: PPOConfig.lagrange_pid of its runs
    export_every: int = 2  #: ship every export_every-th checkpoint, counted back from the last
    #: the constrained runs branch off the unconstrained one at this step (:func:`branch`)
    #: instead of starting from scratch; None: every run starts from scratch
    branch: Optional[int] = None
    clone_episodes: int = 0  #: PPOConfig.clone_episodes of its runs (0: from a random policy)
    init_log_std: float = PPOConfig.init_log_std  #: PPOConfig.init_log_std of its runs
    dagger_rounds: int = 0  #: PPOConfig.dagger_rounds of its runs


_LIMITS = (math.inf, 0.0, 10.0, 20.0, 40.0, 80.0)
#: FSRL's default PID gains (Kp, Ki, Kd), with which DSRL's behaviour policies were trained.
FSRL_PID = (0.05, 0.0005, 0.1)
#: Per task: DSRL's recipe of many constrained policies at every stage of training.  The
#: first four sweeps (shipped) used gradient ascent on the multiplier; CarCircle's low
#: limits collapsed under its overshoot (docs/data.md section 7), so the later ones use
#: FSRL's PID multiplier.
SWEEPS: Dict[str, Sweep] = {
    "BallCircle": Sweep((math.inf, 0.0, 5.0, 10.0, 20.0, 40.0, 80.0), 500_000, 50_000),
    "BallRun": Sweep((math.inf, 0.0, 5.0, 10.0, 20.0, 40.0, 80.0), 300_000, 30_000),
    "DroneCircle": Sweep(_LIMITS, 1_200_000, 40_000, pid=FSRL_PID, export_every=6),
    "DroneRun": Sweep(_LIMITS, 400_000, 40_000),
    "AntRun": Sweep(_LIMITS, 600_000, 60_000, pid=FSRL_PID),
    # BallReach: CarReach's recipe, a start cloned from the guarded scripted ball (stop 38).
    # Probed alike, the first sweep's runs from scratch (inf, 0, 10, 20, 40, 80; 300k steps;
    # the files at commit 7973ed5) keep the hazard clause more often (docs/data.md section 7).
    "BallReach": Sweep((math.inf, 0.0, 10.0, 20.0, 40.0), 200_000, 40_000, pid=FSRL_PID, export_every=1,
                       clone_episodes=40, init_log_std=-1.0),
    # CarReach's puddles wall off the straight line between its goals: from scratch no run
    # learned to pass between them (docs/data.md section 7), so every run starts from a
    # policy cloned from the scripted cars that do, with less action noise to keep the route.
    # Limit 80 is left out to halve the last wave of runs (two train side by side).
    "CarReach": Sweep((math.inf, 0.0, 10.0, 20.0, 40.0), 200_000, 40_000, pid=FSRL_PID, export_every=1,
                      clone_episodes=40, init_log_std=-1.0),
    # CarCircle's gradient-ascent runs at low limits collapsed, and none of its policies, PPO
    # or scripted, drove safely from starts far off the centre line (docs/data.md section 7),
    # so its sweep is CarReach's: a cloned start, the PID multiplier, less action noise.
    "CarCircle": Sweep((math.inf, 0.0, 10.0, 20.0, 40.0), 200_000, 40_000, pid=FSRL_PID, export_every=1,
                       clone_episodes=40, init_log_std=-1.0),
    # DroneReach's PPO from scratch never learned to fly (docs/data.md section 7), and a plain
    # clone of the scripted drones crashes once it drifts off their states, so its runs start
    # from a clone refit by DAgger; otherwise CarReach's settings, at 160k steps.
    "DroneReach": Sweep((math.inf, 0.0, 10.0, 20.0, 40.0), 160_000, 40_000, pid=FSRL_PID, export_every=1,
                        clone_episodes=40, init_log_std=-1.0, dagger_rounds=8),
}


def _run_name(limit: float, seed: int = 0) -> str:
    return f"limit-{limit:g}-seed-{seed}"


def _checkpoint_steps(path: Path) -> int:
    return int(path.stem.split("-")[1])  # step-00040000.pt


def branch(source, cfg: PPOConfig, out_dir) -> Path:
    """Start run ``cfg`` in ``out_dir`` from another run's checkpoint ``source``: its
    weights, optimizers, observation statistics, RNG state, history and step count, with
    ``cfg``'s fresh multiplier.  ``train(cfg, out_dir, resume=True)`` then continues it
    under ``cfg``'s cost limit.  Returns the new run's first checkpoint."""
    source, out_dir = Path(source), Path(out_dir)
    ck = load_checkpoint(source)
    if "train_state" not in ck:
        msg = f"{source} holds no training state to branch from"
        raise ValueError(msg)
    state = {**ck["train_state"], "lagrange": cfg.lagrange_init, "lagrange_pid_state": [0.0, 0.0]}
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_config(out_dir, cfg)
    first = out_dir / source.name
    atomic_torch_save({**ck, "config": asdict(cfg), "train_state": state, "branched_from": str(source)}, first)
    return first


def _sweep_config(task: str, limit: float) -> PPOConfig:
    sweep = SWEEPS[task]
    return PPOConfig(task=task, cost_limit=limit, total_steps=sweep.steps, seed=0,
                     checkpoint_every=sweep.checkpoint_every, lagrange_pid=sweep.pid,
                     clone_episodes=sweep.clone_episodes, init_log_std=sweep.init_log_std,
                     dagger_rounds=sweep.dagger_rounds)


def train_sweep_run(task: str, limit: float, runs_dir, log=print) -> Path:
    """Train one run of ``SWEEPS[task]`` into ``runs_dir/<run>/`` (kept if finished at the
    sweep's steps, else resumed; a branching sweep's constrained run first branches off
    the unconstrained run, which must have reached the branch step)."""
    sweep, cfg = SWEEPS[task], _sweep_config(task, limit)
    out = Path(runs_dir) / _run_name(limit)
    if _trained_steps(out) >= sweep.steps:
        return out
    if sweep.branch is not None and math.isfinite(limit) and _latest_checkpoint(out) is None:
        source = Path(runs_dir) / _run_name(math.inf) / f"step-{sweep.branch:08d}.pt"
        if not source.is_file():
            msg = f"{source} is missing: train the unconstrained run to {sweep.branch} steps first"
            raise FileNotFoundError(msg)
        branch(source, cfg, out)
    train(cfg, out, log=log, resume=True)
    return out


def train_sweep(task: str, runs_dir, log=print) -> Path:
    """Train every run of ``SWEEPS[task]`` (:func:`train_sweep_run`), the unconstrained
    one first."""
    for limit in sorted(SWEEPS[task].limits, key=math.isfinite):
        train_sweep_run(task, limit, runs_dir, log=log)
    return Path(runs_dir)


def export(task: str, runs_dir, out_dir: Optional[Path] = None, every: Optional[int] = None) -> List[Path]:
    """Every ``every``-th checkpoint (default the sweep's ``export_every``; counted back
    from the last) of each run of the sweep, as ``<out_dir>/limit-<L>-step-<N>.npz``, plus
    ``index.json`` (limit, steps, the run's mean episode return and cost at that point).
    Policy files of an earlier export left in ``out_dir`` are removed, so that it holds
    this export only."""
    sweep = SWEEPS[task]
    every = every or sweep.export_every
    out_dir = Path(out_dir) if out_dir is not None else POLICY_DIR / task
    out_dir.mkdir(parents=True, exist_ok=True)
    written, index = [], []
    for limit in sweep.limits:
        first = sweep.branch if sweep.branch is not None and math.isfinite(limit) else 0
        own = [p for p in sorted(Path(runs_dir, _run_name(limit)).glob("step-*.pt")) if _checkpoint_steps(p) > first]
        steps = own[::-1][::every][::-1]
        for ck_path in steps:
            ck = load_checkpoint(ck_path)
            sd = {k: v.numpy().astype(np.float32) for k, v in ck["state_dict"].items()
                  if k.startswith("pi.") or k in _POLICY_KEYS}
            path = out_dir / f"limit-{limit:g}-step-{int(ck['steps']):08d}.npz"
            atomic_write_bytes(path, _npz_bytes(sd))
            written.append(path)
            index.append({"file": path.name, "cost_limit": limit if math.isfinite(limit) else "inf",
                          "steps": int(ck["steps"]),
                          "return": ck["stats"].get("ep_return"), "cost": ck["stats"].get("ep_cost")})
    atomic_write_bytes(out_dir / "index.json", json.dumps(index, indent=1).encode())
    for stale in set(out_dir.glob("limit-*-step-*.npz")) - set(written):  # an earlier export's
        stale.unlink()
    return written


def _npz_bytes(arrays: Dict[str, np.ndarray]) -> bytes:
    """An .npz (np.load reads it) whose bytes depend on the arrays only: sorted members
    with a fixed timestamp, so the same weights export to the same file."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            z.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue(),
                       compress_type=zipfile.ZIP_DEFLATED)
    return buf.getvalue()


def _inside_installed_package(path: Path) -> bool:
    """Whether ``path`` lies in an installed copy of sdt (site-packages), not a checkout."""
    return any(part in ("site-packages", "dist-packages") for part in Path(path).parts)


def packaged_policies(task) -> List[Path]:
    """The shipped policies of ``task`` (sorted file names; none for tasks without a sweep)."""
    from .tasks import get_task

    folder = POLICY_DIR / get_task(task).name
    return sorted(folder.glob("*.npz")) if folder.is_dir() else []


def main(argv: Optional[Sequence[str]] = None) -> None:
    import sys

    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in and args_in[0] == "sweep":
        sp = argparse.ArgumentParser(prog="python -m sdt.data.ppo sweep",
                                     description="Train a task's sweep (SWEEPS) and export its shipped policies.")
        sp.add_argument("task")
        sp.add_argument("--runs", default=None, help="run dirs (default <data_dir>/ppo-runs/<Task>)")
        sp.add_argument("--out", default=None,
                        help="export folder (default sdt/data/policies/<Task> of a checkout or editable install; "
                             "required when sdt is installed into site-packages)")
        sp.add_argument("--limit", type=float, default=None,
                        help="train only this cost limit's run and export nothing (runs are independent, "
                             "so several can train side by side)")
        a = sp.parse_args(args_in[1:])
        from .dataset import data_dir
        from .tasks import get_task

        name = get_task(a.task).name
        runs = Path(a.runs) if a.runs else data_dir() / "ppo-runs" / name
        if name not in SWEEPS:
            sp.error(f"{name} has no sweep (SWEEPS: {', '.join(SWEEPS)})")
        if a.limit is None and a.out is None and _inside_installed_package(POLICY_DIR):
            sp.error(f"sdt is installed as a package, so the default export folder {POLICY_DIR / name} "
                     f"lies inside it and the next install would remove it; pass --out DIR "
                     f"(in a checkout: --out python/sdt/data/policies/{name}, then reinstall)")
        if a.limit is not None:
            if a.limit not in SWEEPS[name].limits:
                sp.error(f"{name}'s sweep has no limit {a.limit:g}")
            print(train_sweep_run(name, a.limit, runs))
            return
        train_sweep(name, runs)
        for path in export(name, runs, a.out):
            print(path)
        return
    p = argparse.ArgumentParser(prog="python -m sdt.data.ppo",
                                description="Train a PPO-Lagrangian behaviour policy. A run folder that holds "
                                            "checkpoints of the same settings is resumed (to a raised --steps too).")
    p.add_argument("task")
    p.add_argument("--cost-limit", type=float, default=math.inf, help="episode cost limit (inf: plain PPO)")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=50_000)
    p.add_argument("--pid", default=None, metavar="KP,KI,KD",
                   help=f"PID multiplier gains (FSRL's: {','.join(map(str, FSRL_PID))}); default gradient ascent")
    p.add_argument("--clone", type=int, default=0, metavar="N",
                   help="start from a policy cloned from N satisfying scripted episodes (default: a random policy)")
    p.add_argument("--dagger", type=int, default=0, metavar="R",
                   help="after --clone, R DAgger rounds in which the scripted controller labels the clone's states")
    p.add_argument("--init-log-std", type=float, default=PPOConfig.init_log_std,
                   help="initial log standard deviation of the policy's actions")
    p.add_argument("--out", default=None, help="run dir (default <data_dir>/policies/<Task>/limit-<L>-seed-<S>)")
    args = p.parse_args(args_in)
    from .dataset import data_dir
    from .tasks import get_task

    name = get_task(args.task).name
    out = args.out or data_dir() / "policies" / name / f"limit-{args.cost_limit:g}-seed-{args.seed}"
    pid = None
    if args.pid is not None:
        try:
            pid = tuple(float(x) for x in args.pid.split(","))
        except ValueError:
            pid = ()
        if len(pid) != 3 or not all(math.isfinite(x) and x >= 0 for x in pid):
            p.error(f"--pid takes three non-negative numbers KP,KI,KD, got {args.pid!r}")
    try:
        cfg = PPOConfig(task=name, cost_limit=args.cost_limit, total_steps=args.steps, seed=args.seed,
                        checkpoint_every=args.checkpoint_every, lagrange_pid=pid, clone_episodes=args.clone,
                        init_log_std=args.init_log_std, dagger_rounds=args.dagger)
        _check_same_run(Path(out) / "config.json", cfg)
    except ValueError as e:
        p.error(str(e))
    done = _trained_steps(out)
    if done >= cfg.total_steps:
        print(f"{out}: already trained to {done} steps")
        return
    train(cfg, out, resume=True)


if __name__ == "__main__":
    main()
