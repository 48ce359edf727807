"""`sdt train`: one trainer for SDT and the conditioned baselines.

An algorithm is a model, a loss and the conditioning it reads (`ALGOS`); the loop,
checkpoints (atomic, with optimizer and RNG states so that `--resume` continues exactly),
the metrics log and the run directory are shared.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .model import PRESETS, DecisionTransformer, MLPPolicy, ModelConfig, count_parameters, sdt_loss
from .sequences import Normalizer, Sequences
from . import dice as _dice, offline_rl as _offline_rl


@dataclass(frozen=True)
class Algo:
    name: str
    kind: str  # "transformer", "mlp", or "agent" (its own networks and optimizers, see AGENTS)
    tokens: Tuple[str, ...]  # conditioning scalars, in token order
    stochastic: bool = True  # tanh-Gaussian with entropy (Eq. 4) or deterministic MSE
    safe_only: bool = False  # train on the episodes that satisfy the specification only
    about: str = ""


ALGOS: Dict[str, Algo] = {a.name: a for a in [
    Algo("sdt", "transformer", ("suffix", "prefix", "rtg"), about="SDT (paper Section 4)"),
    Algo("sdt-no-prefix", "transformer", ("suffix", "rtg"), about="SDT without the prefix token"),
    Algo("sdt-no-suffix", "transformer", ("prefix", "rtg"), about="SDT without the suffix token"),
    Algo("sdt-no-both", "transformer", ("rtg",), about="SDT without prefix and suffix tokens"),
    Algo("bc-safe", "mlp", (), stochastic=False, safe_only=True, about="behaviour cloning of satisfying episodes"),
    # Conditioned baselines (paper Section 5, Tables 1-2; issue 5).
    Algo("cdt", "transformer", ("rtg", "ctg"), about="CDT: return- and cost-to-go of the relabeled cost"),
    Algo("dt", "transformer", ("rtg",), stochastic=False, about="DT (Chen et al. 2021): return-to-go, MSE"),
    Algo("dt-reward-prefix", "transformer", ("rtg", "reward_prefix"), stochastic=False,
         about="DT with a reward-prefix token (paper Appendix C)"),
    Algo("rvs-rc", "mlp", ("avg_reward", "ctg"), stochastic=False,
         about="RvS-RC: MLP on state, average future reward and cost-to-go"),
    Algo("rvs-rrho", "mlp", ("avg_reward", "suffix", "prefix"), stochastic=False,
         about="RvS-Rrho: MLP on state, average future reward, prefix and suffix"),
    # Constrained-optimization baselines on the relabeled cost, d = 0 (paper Section 5; issue 6).
    Algo("bcq-lag", "agent", (), stochastic=False, about="BCQ-Lag: BCQ with cost critics and a PID Lagrangian"),
    Algo("bear-lag", "agent", (), stochastic=False, about="BEAR-Lag: BEAR (MMD support constraint) with a PID Lagrangian"),
    Algo("cpq", "agent", (), stochastic=False, about="CPQ: conservative cost critic on OOD actions (Xu et al. 2022)"),
    Algo("coptidice", "agent", (), stochastic=False,
         about="COptiDICE: stationary distribution correction with a cost upper bound (Lee et al. 2022)"),
]}


@dataclass
class TrainConfig:
    """Arguments of `sdt train` (each field is a --flag)."""

    task: str = "BallRun"  # task name (see `sdt tasks`)
    algo: str = "sdt"  # one of ALGOS
    scale: str = "cpu"  # model and budget preset: "cpu" (this machine), "paper" (a GPU) or "smoke" (tests)
    data_preset: str = "default"  # dataset preset to load (see `sdt collect`)
    dataset: Optional[str] = None  # an HDF5 file (ours or DSRL's) instead of a preset
    data_dir: Optional[str] = None  # where datasets live (default $SDT_DATA_DIR or ~/.cache/sdt)
    spec_variant: str = "default"  # specification variant of the task
    alpha_b: float = 1.0  # Run: scale of the boundary predicate (paper Table 3)
    alpha_v: float = 1.0  # Run: scale of the velocity predicate (paper Table 3)
    run_dir: Optional[str] = None  # default runs/<task>/<algo>/seed<seed>
    steps: Optional[int] = None  # gradient steps (default from scale)
    batch_size: Optional[int] = None  # windows per step (default from scale)
    lr: Optional[float] = None  # AdamW learning rate (default from scale)
    weight_decay: float = 1e-4  # AdamW weight decay
    warmup: Optional[int] = None  # linear learning-rate warm-up steps (default from scale)
    grad_clip: float = 0.25  # gradient norm clip
    seed: int = 0  # seeds data sampling, initialization and dropout
    device: str = "cpu"  # "cpu" or "cuda"
    amp: bool = False  # bfloat16 autocast on CUDA
    threads: int = 0  # torch CPU threads (0: torch's default)
    log_every: int = 100  # steps between metrics rows
    checkpoint_every: int = 1000  # steps between checkpoints
    eval_every: int = 0  # steps between short evaluations (0: none); training pauses meanwhile
    eval_episodes: int = 4  # episodes of each periodic evaluation (one seed, one env worker)
    resume: bool = False  # continue the run in run_dir from its checkpoint

    def resolved(self) -> "TrainConfig":
        d = SCALES[self.scale] if self.scale in SCALES else None
        if d is None:
            msg = f"unknown scale {self.scale!r}; choose from {sorted(SCALES)}"
            raise ValueError(msg)
        if self.algo not in ALGOS:
            msg = f"unknown algorithm {self.algo!r}; choose from {sorted(ALGOS)}"
            raise ValueError(msg)
        kind = ALGOS[self.algo].kind
        out = replace(self)
        for name in ("steps", "batch_size", "lr", "warmup"):
            if getattr(out, name) is None:
                setattr(out, name, d[kind][name])
        if out.run_dir is None:
            out.run_dir = str(Path("runs") / out.task / out.algo / f"seed{out.seed}")
        return out


# Budgets: `cpu` trains in minutes on 2 cores; `paper` is OSRL's CDT (for a GPU).
SCALES = {
    "cpu": {"transformer": dict(steps=6000, batch_size=64, lr=3e-4, warmup=500),
            "mlp": dict(steps=6000, batch_size=256, lr=1e-3, warmup=0),
            "agent": dict(steps=5000, batch_size=256, lr=1e-3, warmup=0)},  # 1-5 min (docs/baselines-offline-rl.md)
    "paper": {"transformer": dict(steps=200000, batch_size=2048, lr=1e-4, warmup=500),
              "mlp": dict(steps=100000, batch_size=512, lr=1e-3, warmup=0),
              "agent": dict(steps=200000, batch_size=512, lr=1e-3, warmup=0)},  # the paper's 200k (Appendix B)
    # A few steps of a tiny model: for tests of the pipeline, not for results.
    "smoke": {"transformer": dict(steps=4, batch_size=4, lr=1e-3, warmup=1),
              "mlp": dict(steps=4, batch_size=8, lr=1e-3, warmup=0),
              "agent": dict(steps=4, batch_size=8, lr=1e-3, warmup=0)},
}


# ---------------------------------------------------------------------------- data


def load_training_data(cfg: TrainConfig):
    """The dataset, its relabeling and the task (cached relabeling, see sdt.relabel)."""
    from .data import load_dataset
    from .relabel import relabel
    from .tasks import get_task

    task = get_task(cfg.task)
    ds = load_dataset(task.name, preset=cfg.data_preset, path=cfg.dataset, root=cfg.data_dir)
    rl = relabel(ds, spec=task.spec_for(cfg.spec_variant, alpha_b=cfg.alpha_b, alpha_v=cfg.alpha_v))
    return task, ds, rl


# Value-based agents (issue 6) register here: name -> builder(state_dim, act_dim, scale, seqs)
# returning an nn.Module with `update(batch) -> stats` (one step on a batch of
# `Sequences.sample_transitions`, optimizers included), `act(states) -> actions` and
# `optimizer_state()` / `load_optimizer_state(d)` for exact resume.
AGENTS: Dict[str, object] = {}
AGENTS.update(_offline_rl.AGENTS)  # bcq-lag, bear-lag, cpq (sdt.offline_rl)
AGENTS.update(_dice.AGENTS)  # coptidice (sdt.dice)


def build_model(cfg: TrainConfig, algo: Algo, state_dim: int, act_dim: int, max_timestep: int, seqs=None):
    if algo.kind == "agent":
        return AGENTS[algo.name](state_dim, act_dim, cfg.scale, seqs), {}
    if algo.kind == "transformer":
        mcfg = ModelConfig(state_dim=state_dim, act_dim=act_dim, tokens=algo.tokens,
                           max_timestep=max_timestep, **PRESETS[cfg.scale])
        return DecisionTransformer(mcfg), mcfg.to_dict()
    return MLPPolicy(state_dim, act_dim, cond_dim=len(algo.tokens)), {"tokens": list(algo.tokens)}


def loss_fn(model, algo: Algo, seqs: Sequences, rng: np.random.Generator, batch_size: int, device):
    if algo.kind == "agent":
        raise TypeError("agents update themselves; see train()")
    if algo.kind == "transformer":
        K = model.cfg.context
        batch = _to(seqs.sample(rng, batch_size, K, algo.tokens), device)
        if algo.stochastic:
            return sdt_loss(model, batch)
        mean, _ = model(batch["cond"], batch["states"], batch["actions"], batch["timesteps"], batch["valid"])
        valid = batch["valid"].float()[..., None]
        mse = (((torch.tanh(mean) - batch["actions"]) ** 2) * valid).sum() / valid.sum().clamp(min=1)
        return mse, {"mse": mse.item()}
    batch = _to(seqs.sample_steps(rng, batch_size, algo.tokens), device)
    mse = F.mse_loss(model(batch["states"], batch["cond"]), batch["actions"])
    return mse, {"mse": mse.item()}


def _to(batch, device):
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


# ---------------------------------------------------------------------------- checkpoints


def atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path) -> dict:
    """Read a checkpoint without unpickling code (weights_only)."""
    return torch.load(Path(path), map_location="cpu", weights_only=True)


def _rng_state(rng: np.random.Generator) -> dict:
    s = rng.bit_generator.state
    return {"bit_generator": s["bit_generator"], "state": str(s["state"]["state"]), "inc": str(s["state"]["inc"]),
            "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}


def _set_rng_state(rng: np.random.Generator, d: dict) -> None:
    rng.bit_generator.state = {"bit_generator": d["bit_generator"],
                               "state": {"state": int(d["state"]), "inc": int(d["inc"])},
                               "has_uint32": d["has_uint32"], "uinteger": d["uinteger"]}


# ---------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, data=None, progress: bool = True) -> Path:
    """Train and return the run directory; `data` = (task, dataset, relabeled) skips loading."""
    cfg = cfg.resolved()
    algo = ALGOS[cfg.algo]
    run = Path(cfg.run_dir)
    ckpt_path = run / "checkpoint.pt"
    if cfg.resume and not ckpt_path.is_file():
        msg = f"--resume: no checkpoint in {run}"
        raise FileNotFoundError(msg)
    if not cfg.resume and ckpt_path.is_file():
        msg = f"{run} already holds a run; pass --resume to continue it or choose another --run-dir"
        raise FileExistsError(msg)
    run.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)

    task, ds, rl = data if data is not None else load_training_data(cfg)
    norm = Normalizer.fit(ds, rl)
    seqs = Sequences(ds, rl, norm, episodes=rl.satisfied if algo.safe_only else None)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model, model_cfg = build_model(cfg, algo, ds.observations.shape[1], ds.actions.shape[1],
                                   max_timestep=int(ds.episode_lengths.max()) + 1, seqs=seqs)
    model.to(device)
    agent = algo.kind == "agent"
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    warm = max(cfg.warmup, 1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm))
    step = 0
    if cfg.resume:
        ck = load_checkpoint(ckpt_path)
        model.load_state_dict(ck["model"])
        if agent:
            model.load_optimizer_state(ck["optimizer"])
        else:
            opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        _set_rng_state(rng, ck["numpy_rng"])
        torch.set_rng_state(ck["torch_rng"])
        step = int(ck["step"])

    meta = {
        "train": asdict(cfg), "algo": asdict(algo), "model": model_cfg, "normalizer": norm.to_dict(),
        "task": task.name, "spec": rl.spec, "reward_range": [rl.reward_min, rl.reward_max],
        "dataset": {"episodes": int(ds.num_episodes), "transitions": int(ds.num_transitions),
                    "satisfaction": rl.satisfaction, "path": str(ds.path) if ds.path else None},
        "parameters": count_parameters(model),
        "dims": {"state": int(ds.observations.shape[1]), "action": int(ds.actions.shape[1])},
        "safe_suffix": safe_suffix_stats(rl, ds),
        "targets": data_targets(rl),
    }
    (run / "config.json").write_text(json.dumps(meta, indent=2, default=float))

    def save():
        atomic_torch_save({
            "model": model.state_dict(), "optimizer": model.optimizer_state() if agent else opt.state_dict(),
            "scheduler": sched.state_dict(),
            "numpy_rng": _rng_state(rng), "torch_rng": torch.get_rng_state(), "step": step, "meta": json.dumps(meta, default=float),
        }, ckpt_path)

    log_path = run / "metrics.csv"
    if not cfg.resume:
        log_path.unlink(missing_ok=True)
    bar = _progress(cfg.steps, step, progress, f"{task.name} {algo.name}")
    model.train()
    window: Dict[str, float] = {}  # sums of the loss statistics since the last metrics row
    count, t0, samples0 = 0, time.perf_counter(), 0
    while step < cfg.steps:
        if agent:
            stats = model.update(_to(seqs.sample_transitions(rng, cfg.batch_size), device))
        else:
            with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=cfg.amp and device.type == "cuda"):
                loss, stats = loss_fn(model, algo, seqs, rng, cfg.batch_size, device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
        step += 1
        samples0 += cfg.batch_size
        for k, v in stats.items():
            window[k] = window.get(k, 0.0) + v
        count += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = {"step": step, "lr": sched.get_last_lr()[0], **{k: v / count for k, v in window.items()},
                   "samples_per_s": samples0 / max(time.perf_counter() - t0, 1e-9)}
            _append_csv(log_path, row)
            window, count, t0, samples0 = {}, 0, time.perf_counter(), 0
            if bar is not None:
                bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k in ("nll", "mse", "entropy")})
        if bar is not None:
            bar.update(1)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or (cfg.eval_every and step % cfg.eval_every == 0):
            save()
        if cfg.eval_every and step % cfg.eval_every == 0:
            _append_csv(run / "evals.csv", {"step": step, **_quick_eval(run, cfg.eval_episodes)})
            model.train()
    if bar is not None:
        bar.close()
    return run


def _quick_eval(run: Path, episodes: int) -> dict:
    """A few episodes with the last checkpoint (the measured-facts note: evaluating beside
    training on 2 cores slowed it 5x, so training waits)."""
    from .evaluate import EvalConfig, evaluate

    s = evaluate(run, EvalConfig(episodes=episodes, seeds=(0,), workers=1), progress=False)["summary"]
    return {k: s[k] for k in ("reward", "cost", "rate", "robustness")}


def data_targets(rl, top: float = 0.2, margin: float = 0.75) -> dict:
    """Evaluation targets from the data: the median return of the best `top` share (by
    return) of the satisfying episodes, and the `margin` quantile of the satisfying
    episodes' suffix (episode robustness).  SDT's achieved suffix falls short of its
    target (about half to two thirds of it here, docs/sdt.md), so the target asks for the
    margin of the careful safe episodes.  The paper's per-task targets were chosen for
    DSRL's datasets and do not transfer to ours."""
    R, S = rl.episode_return[rl.satisfied], rl.robustness[rl.satisfied]
    if R.size == 0:
        return {"return": None, "suffix": None, "rule": "no satisfying episodes"}
    best = R >= np.quantile(R, 1 - top)
    return {"return": float(np.median(R[best])), "suffix": float(np.quantile(S, margin)),
            "rule": f"median return of the top {int(100 * top)}% (by return) of the satisfying episodes, "
                    f"{int(100 * margin)}th percentile of their suffix"}


def safe_suffix_stats(rl, ds) -> dict:
    """Suffix of the satisfying episodes per step index (for the mean/max target schedules)."""
    starts, lengths = ds.episode_starts, ds.episode_lengths
    T = int(lengths.max())
    table = np.full((int(rl.satisfied.sum()), T), np.nan)
    for row, e in enumerate(np.flatnonzero(rl.satisfied)):
        s, n = int(starts[e]), int(lengths[e])
        table[row, :n] = rl.suffix[s:s + n]
    if table.shape[0] == 0:
        return {"mean": [], "max": []}
    valid = np.isfinite(table)  # shorter episodes leave NaN; empty windows can give inf
    count = valid.sum(axis=0)
    mean = np.where(count > 0, np.where(valid, table, 0.0).sum(axis=0) / np.maximum(count, 1), 0.0)
    mx = np.where(count > 0, np.where(valid, table, -np.inf).max(axis=0), 0.0)
    return {"mean": mean.tolist(), "max": mx.tolist()}


def _append_csv(path: Path, row: dict) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, mininterval=2.0)
