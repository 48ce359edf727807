"""`sdt train`: one trainer for SDT and the conditioned baselines.

An algorithm is a model, a loss and the conditioning it reads (`ALGOS`); the loop,
checkpoints (atomic, with optimizer and RNG states so that `--resume` continues exactly),
the metrics log and the run directory are shared.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np
import torch

from .algos.registry import ALGOS, build_learner, get_algo
from .algos.sequences import Normalizer, Sequences, robustness_weights
from .config import arg
from .data.relabel import data_targets, margin_targets
from .io import atomic_path, atomic_torch_save, atomic_write_bytes, load_checkpoint
from .scales import get_scale


@dataclass
class TrainConfig:
    """Arguments of `sdt train` (each field is a --flag)."""

    task: str = arg("BallRun", "task name, e.g. BallRun (docs/envs.md)", positional=True)
    algo: str = arg("sdt", "the algorithm (docs/sdt.md)", choices=tuple(sorted(ALGOS)))
    scale: str = arg("cpu", "model and budget preset: cpu (this machine), paper (a GPU) or smoke (tests)",
                     choices=("cpu", "paper", "smoke"))
    data_preset: str = arg("default", "dataset preset to load (see `sdt collect`)")
    dataset: Optional[str] = arg(None, "an HDF5 file (ours or DSRL's) instead of a preset")
    data_dir: Optional[str] = arg(None, "where datasets live (default $SDT_DATA_DIR or ~/.cache/sdt)")
    spec_variant: str = arg("default", "specification variant of the task")
    alpha_b: float = arg(1.0, "Run: scale of the boundary predicate (paper Table 3)")
    alpha_v: float = arg(1.0, "Run: scale of the velocity predicate (paper Table 3)")
    crash_violates: bool = arg(True, "relabel the episodes the env ended early (a drone that flipped over, "
                                     "an ant that fell) as violating the spec (sdt.data.relabel; chosen on "
                                     "DroneCircle's validation episodes, docs/results.md)",
                               action=argparse.BooleanOptionalAction)
    run_dir: Optional[str] = arg(None, "default runs/<task>/<algo>/seed<seed>")
    steps: Optional[int] = arg(None, "gradient steps (default from scale)")
    batch_size: Optional[int] = arg(None, "windows per step (default from scale)")
    lr: Optional[float] = arg(None, "AdamW learning rate (default from scale)")
    weight_decay: float = arg(1e-4, "AdamW weight decay")
    warmup: Optional[int] = arg(None, "linear learning-rate warm-up steps (default from scale)")
    decay: Optional[int] = arg(None, "final steps of linear learning-rate decay to 0 (0: constant after the "
                               "warm-up; default: the scale's fraction of --steps)")
    grad_clip: float = arg(0.25, "gradient norm clip")
    weighting: str = arg("auto", "robustness-weighted episode sampling, weight max(suffix_0 + c, 1e-3) with the "
                         "task's c: auto (on for the SDT family), on or off", choices=("auto", "on", "off"))
    seed: int = arg(0, "seeds data sampling, initialization and dropout")
    device: str = arg("cpu", "cpu or cuda")
    amp: bool = arg(False, "bfloat16 autocast on CUDA")
    threads: int = arg(0, "torch CPU threads (0: torch's default)")
    log_every: int = arg(100, "steps between metrics rows")
    checkpoint_every: int = arg(1000, "steps between checkpoints")
    eval_every: int = arg(0, "steps between short evaluations (0: none); training pauses meanwhile")
    eval_episodes: int = arg(4, "episodes of each periodic evaluation (one seed, one env worker)")
    resume: bool = arg(False, "continue the run in run_dir from its checkpoint")

    def resolved(self) -> "TrainConfig":
        budget = get_scale(self.scale).budget[get_algo(self.algo).kind]
        out = replace(self)
        for name in ("steps", "batch_size", "lr", "warmup"):
            if getattr(out, name) is None:
                setattr(out, name, budget[name])
        if out.decay is None:
            out.decay = round(budget["decay"] * out.steps)
        if out.run_dir is None:
            out.run_dir = str(Path("runs") / out.task / out.algo / f"seed{out.seed}")
        return out


# ---------------------------------------------------------------------------- data


def load_training_data(cfg: TrainConfig):
    """The dataset, its relabeling and the task (cached relabeling, see sdt.relabel)."""
    from .data.dataset import load_dataset
    from .data.relabel import relabel
    from .data.tasks import get_task

    task = get_task(cfg.task)
    ds = load_dataset(task.name, preset=cfg.data_preset, path=cfg.dataset, root=cfg.data_dir)
    rl = relabel(ds, spec=task.spec_for(cfg.spec_variant, alpha_b=cfg.alpha_b, alpha_v=cfg.alpha_v),
                 crash_violates=cfg.crash_violates)
    return task, ds, rl


# ---------------------------------------------------------------------------- checkpoints


def _rng_state(rng: np.random.Generator) -> dict:
    s = rng.bit_generator.state
    return {"bit_generator": s["bit_generator"], "state": str(s["state"]["state"]), "inc": str(s["state"]["inc"]),
            "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}


def _set_rng_state(rng: np.random.Generator, d: dict) -> None:
    rng.bit_generator.state = {"bit_generator": d["bit_generator"],
                               "state": {"state": int(d["state"]), "inc": int(d["inc"])},
                               "has_uint32": d["has_uint32"], "uinteger": d["uinteger"]}


# ---------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, data=None, progress: bool = True,
          eval_callback: Optional[Callable[[Path], Dict[str, float]]] = None) -> Path:
    """Train and return the run directory; `data` = (task, dataset, relabeled) skips loading.

    Every `cfg.eval_every` steps (after a checkpoint) `eval_callback(run_dir)` evaluates
    the checkpoint (e.g. :func:`sdt.evaluate.periodic_eval`) and its numbers are appended
    to `evals.csv`; training waits meanwhile."""
    cfg = cfg.resolved()
    algo = get_algo(cfg.algo)
    run = Path(cfg.run_dir)
    ckpt_path = run / "checkpoint.pt"
    if cfg.resume and not ckpt_path.is_file():
        msg = f"--resume: no checkpoint in {run}"
        raise FileNotFoundError(msg)
    if not cfg.resume and ckpt_path.is_file():
        msg = f"{run} already holds a run; pass --resume to continue it or choose another --run-dir"
        raise FileExistsError(msg)
    ck = load_checkpoint(ckpt_path, CHECKPOINT_KEYS) if cfg.resume else None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    task, ds, rl = data if data is not None else load_training_data(cfg)
    norm = Normalizer.fit(ds, rl)
    weighted = algo.weighted if cfg.weighting == "auto" else cfg.weighting == "on"
    weights = robustness_weights(rl.robustness, task.sample_offset) if weighted else None
    seqs = Sequences(ds, rl, norm, episodes=rl.satisfied if algo.safe_only else None, episode_weights=weights)
    run.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    learner = build_learner(algo, (ds.observations.shape[1], ds.actions.shape[1]), cfg.scale, norm, seqs=seqs,
                            max_timestep=int(ds.episode_lengths.max()) + 1, device=cfg.device)
    learner.setup(cfg.lr, cfg.weight_decay, cfg.warmup, cfg.grad_clip, cfg.amp, cfg.steps, cfg.decay)
    step = 0
    if ck is not None:
        learner.module.load_state_dict(ck["model"])
        learner.load_optimizer_state(ck["optimizer"], ck["scheduler"])
        _set_rng_state(rng, ck["numpy_rng"])
        torch.set_rng_state(ck["torch_rng"])
        step = int(ck["step"])

    meta = {
        "train": asdict(cfg), "algo": asdict(algo), "model": learner.model_cfg, "normalizer": norm.to_dict(),
        "task": task.name, "spec": rl.spec, "reward_range": [rl.reward_min, rl.reward_max],
        "dataset": {"episodes": int(ds.num_episodes), "transitions": int(ds.num_transitions),
                    "satisfaction": rl.satisfaction, "path": str(ds.path) if ds.path else None,
                    "fingerprint": ds.fingerprint()},
        "parameters": sum(p.numel() for p in learner.module.parameters()),
        "dims": {"state": int(ds.observations.shape[1]), "action": int(ds.actions.shape[1])},
        "safe_suffix": safe_suffix_stats(rl, ds),
        "sampling": {"weighted": weighted, "offset": task.sample_offset if weighted else None},
        "targets": data_targets(rl),
        "margin_targets": margin_targets(rl),
    }
    atomic_write_bytes(run / "config.json", json.dumps(meta, indent=2, default=float).encode())

    def save():
        optimizer, scheduler = learner.optimizer_state()
        atomic_torch_save({
            "model": learner.module.state_dict(), "optimizer": optimizer, "scheduler": scheduler,
            "numpy_rng": _rng_state(rng), "torch_rng": torch.get_rng_state(), "step": step,
            "meta": json.dumps(meta, default=float),
        }, ckpt_path)

    log_path = run / "metrics.csv"
    if not cfg.resume:
        log_path.unlink(missing_ok=True)
    bar = _progress(cfg.steps, step, progress, f"{task.name} {algo.name}")
    learner.module.train()
    window: Dict[str, float] = {}  # sums of the loss statistics since the last metrics row
    count, t0, samples0 = 0, time.perf_counter(), 0
    evaluating = bool(cfg.eval_every and eval_callback is not None)
    while step < cfg.steps:
        stats = learner.update(learner.sample(seqs, rng, cfg.batch_size))
        step += 1
        samples0 += cfg.batch_size
        for k, v in stats.items():
            window[k] = window.get(k, 0.0) + v
        count += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = {"step": step, "lr": learner.lr, **{k: v / count for k, v in window.items()},
                   "samples_per_s": samples0 / max(time.perf_counter() - t0, 1e-9)}
            _append_csv(log_path, row)
            window, count, t0, samples0 = {}, 0, time.perf_counter(), 0
            if bar is not None:
                bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k in ("nll", "mse", "entropy")})
        if bar is not None:
            bar.update(1)
        eval_now = evaluating and step % cfg.eval_every == 0
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or eval_now:
            save()
        if eval_now:
            _append_csv(run / "evals.csv", {"step": step, **eval_callback(run)})
            learner.module.train()
    if bar is not None:
        bar.close()
    return run


CHECKPOINT_KEYS = ("model", "optimizer", "scheduler", "numpy_rng", "torch_rng", "step", "meta")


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
    """Append ``row``; a file whose header lacks one of its keys (a run resumed across an
    upgrade) is first rewritten, atomically, under the union of the two headers."""
    header = []
    if path.is_file():
        with path.open(newline="") as f:
            header = next(csv.reader(f), [])
    if header and not set(row) <= set(header):
        rows = list(csv.DictReader(path.read_text().splitlines()))
        fields = list(dict.fromkeys([*header, *row]))
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(rows)
        header = fields
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header or list(row), restval="")
        if not header:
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
