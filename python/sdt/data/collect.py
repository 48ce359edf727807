"""Offline data collection: behaviour plans, parallel resumable rollouts, thinning.

``collect(task, preset, seed, workers)`` generates ``<data_dir>/<Task>-<preset>.hdf5``
(format in :mod:`sdt.data`):

1. **Plan.** The preset and the seed fix, for every episode ``k`` of the collection,
   its behaviour: a behaviour family (scripted controller, scripted controller with
   bursts, scripted controller with independent knobs, or a PPO policy) and its knobs, drawn from
   ``SeedSequence(seed, spawn_key=(k,))``.  Nothing else is random: the env resets to
   episode ``k`` of ``make_env(task, seed)`` and the policy's noise is seeded from
   ``(seed, k)`` too, so every episode is a function of ``(seed, k, plan)`` and the
   data do not depend on the number of workers or on the order of execution.
2. **Shards.** Episodes are grouped into chunks of ``preset.chunk`` episodes; each
   chunk is run by one worker process (or, with ``ray=``, one Ray task whose shard
   this process writes) and written atomically to
   ``<data_dir>/shards/<Task>-<preset>-<key>/chunk-NNNNN.npz`` (``key`` hashes the
   plan and the code version).  A rerun after an interruption skips the chunks
   whose shard exists and is readable.
3. **Merge and thin.** The shards are concatenated in episode order; presets with
   ``keep`` then keep that many episodes spread evenly over a ``thin_bins`` x
   ``thin_bins`` grid of (episode cost, episode return), as DSRL thins its data; the result is written
   atomically with a manifest that records the behaviours, the seeds, the counts and
   the throughput (env steps/s).  The shards are removed afterwards.

Behaviour families (``Behavior``):

* ``scripted``: :func:`sdt.behavior.make_controller` at aggressiveness ``g`` (target
  speed, safety margin and action noise together), with an action scale < 1 for
  some ball/car episodes (slow, safe, low-reward ones);
* ``burst``: the same controller switching to aggressiveness ``g_burst`` for
  ``burst`` steps every ``period`` steps: short violations that recover (or not)
  give intermediate costs and episodes that satisfy the STL spec despite a
  nonzero env cost;
* ``knobs``: a scripted controller whose speed, margin, weave and noise are drawn
  independently (:meth:`sdt.data.behavior.Knobs.independent`), so that equally safe
  episodes differ in reward;
* ``ppo``: a PPO-Lagrangian policy (:mod:`sdt.data.ppo`): the shipped ones of the
  task's cost-limit sweep and any under ``<data_dir>/policies/<Task>/``, played with
  Gaussian action noise of std ``noise``; without policies these episodes fall back to
  the other families.

The presets (:data:`PRESETS`) follow DSRL's recipe for every task (:func:`_dsrl_like`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..io import PathLike, atomic_write_bytes, code_version
from .dataset import Dataset, data_dir, dataset_path, write_dataset
from .episodes import EnvPool, Worker
from .episodes import run_episode as record_episode
from .tasks import Task, get_task

__all__ = [
    "Preset",
    "PRESETS",
    "get_preset",
    "EpisodePlan",
    "plan_episodes",
    "run_episode",
    "collect",
    "thin_grid",
    "CollectResult",
]

_FAMILIES = ("scripted", "burst", "ppo", "knobs")


# ---------------------------------------------------------------------------- presets


@dataclass(frozen=True)
class Preset:
    """How many episodes of which behaviours to collect for one task."""

    name: str
    episodes: int  #: episodes collected
    keep: Optional[int] = None  #: episodes kept after grid thinning (None: all)
    #: thinning grid: bins x bins cells of (episode cost, episode return).  Satisfying
    #: episodes lie in the low-cost column, the others over the plane, so a finer grid
    #: keeps a smaller satisfying share.
    thin_bins: int = 20
    #: aggressiveness g = 1 - (1 - u)^g_skew for u ~ U(0, 1): > 1 favours aggressive
    #: (unsafe, high-reward) behaviour, < 1 cautious behaviour.
    g_skew: float = 1.0
    burst_fraction: float = 0.3  #: fraction of episodes with bursts
    slow_fraction: float = 0.1  #: fraction of plain scripted episodes with action scale < 1 (ball, car)
    ppo_fraction: float = 0.0  #: fraction of episodes from PPO checkpoints (when there are any)
    #: fraction of episodes with independent knobs (speed, margin, weave, noise;
    #: :meth:`sdt.data.behavior.Knobs.independent`)
    knobs_fraction: float = 0.0
    #: the knobs family's margin number is uniform on this range (1: far across the boundary)
    margin_range: Tuple[float, float] = (0.0, 1.0)
    ppo_noise: Tuple[float, ...] = (0.05, 0.15, 0.3)  #: Gaussian action-noise levels of PPO episodes
    chunk: int = 25  #: episodes per shard
    #: the Reach guard of cautious scripted controllers (None: the task's default,
    #: :data:`sdt.data.behavior.GUARDED_REACH`)
    guard: Optional[bool] = None

    def __post_init__(self):
        if self.episodes <= 0 or self.chunk <= 0:
            msg = "episodes and chunk must be positive"
            raise ValueError(msg)
        if self.keep is not None and not 0 < self.keep <= self.episodes:
            msg = f"keep must be in (0, episodes], got {self.keep}"
            raise ValueError(msg)
        if self.ppo_fraction + self.knobs_fraction > 1.0:
            msg = "ppo_fraction + knobs_fraction must be at most 1"
            raise ValueError(msg)
        for name in ("burst_fraction", "slow_fraction", "ppo_fraction", "knobs_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                msg = f"{name} must be in [0, 1]"
                raise ValueError(msg)


def _dsrl_like(name: str, keep: int) -> Preset:
    """DSRL's recipe (Liu et al. 2023): many behaviours, then density thinning.  70 % of the
    episodes from scripted controllers with independent knobs (speed, margin, weave and noise
    each drawn on its own, margins from well inside to far across the boundary), 20 % from
    the shipped PPO-Lagrangian policies of a cost-limit sweep (every stage of training, four
    action-noise levels; their share falls to the others for tasks without policies), 10 %
    with bursts of aggressiveness; three times ``keep`` collected, thinned on a 40 x 40
    (cost, return) grid.  Chosen on BallCircle and applied unchanged to every task
    (docs/data.md)."""
    return Preset(name, episodes=3 * keep, keep=keep, thin_bins=40, burst_fraction=0.1, ppo_fraction=0.2,
                  knobs_fraction=0.7, margin_range=(0.38, 1.0), ppo_noise=(0.0, 0.1, 0.2, 0.4), chunk=25)


_TASK_NAMES = ("AntRun", "BallRun", "DroneRun", "BallCircle", "CarCircle", "DroneCircle",
               "BallReach", "CarReach", "DroneReach")
#: Presets per task.  ``default``: 1000 episodes after thinning; ``small``: 200, built the
#: same way, for tests and the demo; ``tiny``: a handful of short chunks for unit tests.
PRESETS: Dict[str, Dict[str, Preset]] = {
    "small": {name: _dsrl_like("small", 200) for name in _TASK_NAMES},
    "default": {name: _dsrl_like("default", 1000) for name in _TASK_NAMES},
    "tiny": {},
}


def get_preset(task, preset: str) -> Preset:
    """The preset ``preset`` for ``task``; ``small``/``tiny`` exist for every task."""
    name = get_task(task).name
    if preset not in PRESETS:
        msg = f"unknown preset {preset!r}; valid: {sorted(PRESETS)}"
        raise KeyError(msg)
    table = PRESETS[preset]
    if name in table:
        return table[name]
    if preset == "tiny":
        return Preset("tiny", episodes=12, chunk=4)
    msg = f"preset {preset!r} is not defined for {name}; defined for {sorted(table)}"
    raise KeyError(msg)


# ---------------------------------------------------------------------------- plans


@dataclass(frozen=True)
class EpisodePlan:
    """The behaviour of one episode: a function of (seed, index, preset) only."""

    index: int  #: episode index within the collection (env episode index too)
    family: str  #: "scripted" | "burst" | "ppo" | "knobs"
    g: float = 0.0  #: scripted aggressiveness
    g_burst: float = 0.0  #: burst aggressiveness (family "burst")
    period: int = 0  #: burst period in steps
    burst: int = 0  #: burst length in steps
    scale: float = 1.0  #: action scale
    checkpoint: int = -1  #: index into the checkpoint list (family "ppo")
    noise: float = 0.0  #: PPO action-noise std
    knobs: Tuple[float, ...] = ()  #: family "knobs": (speed, margin, weave, noise) numbers in [0, 1]
    guard: Optional[bool] = None  #: the Reach guard of scripted controllers (None: the task's default)


def _episode_rng(seed: int, index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index), int(stream))))


def plan_episodes(task, preset: Preset, seed: int, n_checkpoints: int = 0) -> List[EpisodePlan]:
    """Deterministic behaviour plan of all episodes of a collection."""
    task = get_task(task)
    plans = []
    for k in range(preset.episodes):
        rng = _episode_rng(seed, k, 0)
        u = rng.random(8)
        g = float(1.0 - (1.0 - u[0]) ** preset.g_skew)
        if n_checkpoints and u[1] < preset.ppo_fraction:
            plans.append(EpisodePlan(k, "ppo", checkpoint=int(u[2] * n_checkpoints),
                                     noise=float(preset.ppo_noise[int(u[3] * len(preset.ppo_noise))])))
        elif u[1] >= 1.0 - preset.knobs_fraction:  # the top of u[1]: no other family's draw moves
            speed, margin, weave, noise = (float(x) for x in rng.random(4))
            lo, hi = preset.margin_range
            margin = float(lo + (hi - lo) * margin)
            plans.append(EpisodePlan(k, "knobs", knobs=(speed, margin, weave, noise)))
        elif u[4] < preset.burst_fraction:
            g_lo = float(0.25 * u[0])  # a safe base ...
            g_hi = float(0.35 + 0.65 * u[5])  # ... with unsafe bursts
            period = int(10 + u[6] * 40)
            burst = int(2 + u[7] * 8)  # 2..9 steps: the spec tolerates up to 5
            plans.append(EpisodePlan(k, "burst", g=g_lo, g_burst=g_hi, period=period, burst=min(burst, period)))
        else:
            slow = task.robot in ("ball", "car") and u[6] < preset.slow_fraction
            scale = float(0.15 + 0.6 * u[7]) if slow else 1.0
            plans.append(EpisodePlan(k, "scripted", g=g, scale=scale))
    return plans if preset.guard is None else [replace(p, guard=preset.guard) for p in plans]


# ---------------------------------------------------------------------------- rollouts


class _Policy:
    """Wraps a scripted controller or a PPO policy for one episode."""

    def __init__(self, task: Task, plan: EpisodePlan, seed: int, policies: Sequence):
        from .behavior import Knobs, make_controller

        self.plan = plan
        self.rng = _episode_rng(seed, plan.index, 1)
        self.task = task
        if plan.family == "ppo":
            self.net = policies[plan.checkpoint]
            self.ctrl = None
        elif plan.family == "knobs":
            ctrl_seed = int(self.rng.integers(2**31))
            self.ctrl = make_controller(task, 0.0, seed=ctrl_seed, knobs=Knobs.independent(task, *plan.knobs),
                                        guard=plan.guard)
        else:
            ctrl_seed = int(self.rng.integers(2**31))
            self.ctrl = make_controller(task, plan.g, seed=ctrl_seed, guard=plan.guard)
            self.knobs = (Knobs.for_task(task, plan.g), Knobs.for_task(task, plan.g_burst))

    def reset(self, obs, info):
        if self.ctrl is not None:
            self.ctrl.reset(obs, info)
        self.t = 0

    def act(self, obs, info) -> np.ndarray:
        p = self.plan
        if self.ctrl is None:
            a = self.net.act(obs) + p.noise * self.rng.standard_normal(self.task.act_dim)
        else:
            if p.family == "burst":
                self.ctrl.knobs = self.knobs[1 if (self.t % p.period) >= p.period - p.burst else 0]
            a = self.ctrl.act(obs, info) * p.scale
        self.t += 1
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def run_episode(env, task: Task, plan: EpisodePlan, seed: int, policies: Sequence = ()) -> Dict[str, np.ndarray]:
    """One episode of ``plan`` on ``env`` (a :func:`sdt.data.envs.make_env` env of ``seed``),
    in the dataset's layout."""
    return record_episode(env, task, _Policy(task, plan, seed, policies), episode_index=plan.index).arrays()


# ---------------------------------------------------------------------------- workers


def _worker_policies(worker, checkpoints: Tuple[Tuple[str, str], ...]):
    if not checkpoints:
        return ()
    if checkpoints not in worker.cache:
        from .ppo import NumpyPolicy

        worker.cache[checkpoints] = tuple(NumpyPolicy.load(path) for path, _ in checkpoints)
    return worker.cache[checkpoints]


def _npz_bytes(arrays: Dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _chunk_npz(worker, task_name: str, seed: int, plans, checkpoints) -> Tuple[bytes, int, float]:
    """Run the episodes of one chunk: the shard's bytes, its env steps and seconds."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    task = get_task(task_name)
    env = worker.env(seed)
    policies = _worker_policies(worker, checkpoints)
    t0 = time.perf_counter()
    episodes = [run_episode(env, task, p, seed, policies) for p in plans]
    seconds = time.perf_counter() - t0
    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    arrays["episodes/length"] = np.array([len(e["rewards"]) for e in episodes], dtype=np.int64)
    arrays["episodes/index"] = np.array([p.index for p in plans], dtype=np.int64)
    # zip member names may not hold '/': encode the groups
    data = _npz_bytes({k.replace("/", "__"): v for k, v in arrays.items()})
    return data, int(arrays["episodes/length"].sum()), seconds


def _run_chunk(worker, job) -> dict:
    """Worker entry point (:meth:`EnvPool.map`): run the episodes of one chunk and write its shard."""
    task_name, seed, plans, shard, checkpoints = job
    data, steps, seconds = _chunk_npz(worker, task_name, seed, plans, checkpoints)
    atomic_write_bytes(shard, data)
    return {"shard": str(shard), "steps": steps, "seconds": seconds}


_RAY_WORKERS: Dict[str, object] = {}  # per Ray worker process: one env Worker per task, reused by its tasks


def _ray_chunk(task_name: str, seed: int, plans, checkpoints, policies) -> dict:
    """Ray task (:class:`sdt.data.backends.RayPool`): one chunk, its shard's bytes returned
    for the driver to write; the PPO policies arrive through the object store, so a node
    needs neither the checkpoint files nor the data directory."""
    if task_name not in _RAY_WORKERS:
        _RAY_WORKERS[task_name] = Worker(task_name)
    worker = _RAY_WORKERS[task_name]
    worker.cache[checkpoints] = policies
    data, steps, seconds = _chunk_npz(worker, task_name, seed, plans, checkpoints)
    return {"npz": data, "steps": steps, "seconds": seconds}


def _read_shard(path: Path, expect_indices: Sequence[int]) -> Optional[Dict[str, np.ndarray]]:
    """The arrays of a shard, or None when it is missing, unreadable or stale."""
    if not path.exists():
        return None
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed on errors too
            arrays = {k.replace("__", "/"): z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError):
        return None
    idx = arrays.get("episodes/index")
    if idx is None or list(idx) != list(expect_indices):
        return None
    return arrays


# ---------------------------------------------------------------------------- thinning


def thin_grid(returns: np.ndarray, costs: np.ndarray, keep: int, seed: int, bins: int = 20) -> np.ndarray:
    """Indices (sorted) of ``keep`` episodes spread evenly over a ``bins x bins`` grid
    of (cost, return): every cell keeps at most ``cap`` episodes, with the smallest
    ``cap`` that keeps ``keep`` in total (cells at the cap are trimmed at random to hit
    ``keep`` exactly).  Dense regions of the (cost, return) plane are thinned, sparse
    ones kept, as DSRL does for its datasets."""
    returns, costs = np.asarray(returns, float), np.asarray(costs, float)
    n = returns.size
    if keep >= n:
        return np.arange(n)

    def cell_of(x):
        lo, hi = float(x.min()), float(x.max())
        if hi <= lo:
            return np.zeros(x.size, dtype=np.int64)
        return np.minimum(((x - lo) / (hi - lo) * bins).astype(np.int64), bins - 1)

    cell = cell_of(costs) * bins + cell_of(returns)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x7417,)))
    order = rng.permutation(n)  # random order within each cell
    counts = np.bincount(cell, minlength=bins * bins)
    lo, hi = 1, int(counts.max())
    while lo < hi:  # smallest cap with sum(min(count, cap)) >= keep
        mid = (lo + hi) // 2
        if np.minimum(counts, mid).sum() >= keep:
            hi = mid
        else:
            lo = mid + 1
    cap = lo
    rank = np.empty(n, dtype=np.int64)  # rank of each episode within its cell (random order)
    seen = np.zeros(bins * bins, dtype=np.int64)
    for i in order:
        rank[i] = seen[cell[i]]
        seen[cell[i]] += 1
    chosen = rank < cap
    excess = int(chosen.sum()) - keep
    if excess > 0:  # drop from the episodes ranked exactly cap-1 in full cells
        candidates = np.flatnonzero(chosen & (rank == cap - 1))
        drop = rng.choice(candidates, size=excess, replace=False)
        chosen[drop] = False
    return np.flatnonzero(chosen)


# ---------------------------------------------------------------------------- collection


@dataclass
class CollectResult:
    path: Path
    episodes_collected: int
    episodes_kept: int
    transitions: int
    chunks_run: int  #: chunks computed in this call (the others came from shards)
    chunks_total: int
    env_steps: int  #: env steps computed in this call
    wall_seconds: float
    steps_per_second: float  #: env steps / wall time of this call (0 if nothing ran)
    worker_steps_per_second: float  #: env steps / summed worker time
    manifest: dict = field(default_factory=dict)


def find_checkpoints(task, root: Optional[PathLike] = None) -> List[Path]:
    """PPO policies for ``task``: the shipped ones (:func:`sdt.data.ppo.packaged_policies`),
    then the user's ``<data_dir>/policies/<Task>/**/*.{npz,pt}``, each group sorted; a
    run's ``final.pt`` only when it has no ``step-*.pt``."""
    from .ppo import packaged_policies

    base = data_dir(root) / "policies" / get_task(task).name
    out = list(packaged_policies(task))
    found = sorted([*base.rglob("*.pt"), *base.rglob("*.npz")]) if base.exists() else []
    for path in found:
        # final.pt is the same policy as the run's last step-*.pt (torch.save names
        # the archive after the file, so the bytes differ): skip it when there are steps
        if path.name == "final.pt" and any(path.parent.glob("step-*.pt")):
            continue
        out.append(path)
    return out


def _file_sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _collection_key(task: Task, preset: Preset, seed: int, checkpoints) -> str:
    payload = json.dumps({
        "task": task.name, "preset": asdict(preset), "seed": seed,
        "checkpoints": [sha for _, sha in checkpoints], "code": code_version()["source_sha256"],
    }, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def collect(
    task,
    preset="small",
    seed: int = 0,
    workers: int = 1,
    root: Optional[PathLike] = None,
    out: Optional[PathLike] = None,
    progress: bool = True,
    keep_shards: bool = False,
    max_chunks: Optional[int] = None,
    checkpoints: Optional[Sequence[PathLike]] = None,
    ray: Optional[str] = None,
) -> CollectResult:
    """Collect (or finish collecting) one dataset; see the module docstring.

    ``preset``: a name (``small``, ``default``, ``tiny``) or a :class:`Preset`.
    ``workers``: worker processes (1: run in this process).  ``out``: output file
    (default ``<data_dir>/<Task>-<preset>.hdf5``).  ``max_chunks``: stop after that
    many new chunks without merging (simulates an interruption; for tests).
    ``checkpoints``: PPO checkpoints to use (default: :func:`find_checkpoints`).
    ``ray``: run the chunks as Ray tasks on the cluster at this address ("": a local Ray
    of ``workers`` CPUs; :mod:`sdt.data.backends`), each returning its shard for this
    process to write; the data are the same as without Ray (every episode is a function
    of the seed, its index and the plan).
    """
    task = get_task(task)
    spec = get_preset(task, preset) if isinstance(preset, str) else preset
    if workers < 1:
        msg = f"workers must be >= 1, got {workers}"
        raise ValueError(msg)
    if checkpoints is None:
        checkpoints = find_checkpoints(task, root) if spec.ppo_fraction > 0 else []
    ckpts = tuple({sha: (str(Path(p).resolve()), sha) for p in checkpoints
                   for sha in [_file_sha(Path(p))]}.values())  # without duplicate files
    plans = plan_episodes(task, spec, seed, n_checkpoints=len(ckpts))
    key = _collection_key(task, spec, seed, ckpts)
    shard_dir = data_dir(root) / "shards" / f"{task.name}-{spec.name}-{key}"
    chunks = [plans[i: i + spec.chunk] for i in range(0, len(plans), spec.chunk)]
    shard_paths = [shard_dir / f"chunk-{i:05d}.npz" for i in range(len(chunks))]
    todo = [i for i, (c, p) in enumerate(zip(chunks, shard_paths))
            if _read_shard(p, [e.index for e in c]) is None]
    if max_chunks is not None:
        todo = todo[:max_chunks]
    jobs = [(task.name, seed, chunks[i], shard_paths[i], ckpts) for i in todo]
    shard_dir.mkdir(parents=True, exist_ok=True)

    bar = None
    if progress:
        from tqdm import tqdm

        tqdm.monitor_interval = 0  # no monitor thread in a process that forks workers
        pending = set(todo)
        done_eps = sum(len(c) for i, c in enumerate(chunks) if i not in pending)
        bar = tqdm(total=len(plans), initial=done_eps, unit="ep", desc=f"collect {task.name}/{spec.name}",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    steps, worker_seconds = 0, 0.0

    def account(res, n_eps):
        nonlocal steps, worker_seconds
        steps += res["steps"]
        worker_seconds += res["seconds"]
        if bar is not None:
            bar.update(n_eps)
            bar.set_postfix(steps_s=f"{steps / max(time.perf_counter() - t0, 1e-9):.0f}")

    if ray is not None and jobs:
        _collect_on_ray(ray, workers, jobs, account)
    else:
        # fork: workers need no importable __main__ and start fast; each builds its own envs.
        n_procs = 0 if workers == 1 or len(jobs) <= 1 else workers
        with EnvPool(task.name, n_procs, start="fork") as pool:
            for i, res in pool.map(_run_chunk, jobs):
                account(res, len(jobs[i][2]))
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    rate = steps / wall if steps else 0.0
    worker_rate = steps / worker_seconds if worker_seconds else 0.0
    path = Path(out) if out is not None else dataset_path(task, spec.name, root)
    throughput_file = shard_dir / "throughput.json"
    history = json.loads(throughput_file.read_text()) if throughput_file.exists() else []
    if steps:
        history.append({"steps": steps, "wall_seconds": round(wall, 3), "workers": workers,
                        "worker_seconds": round(worker_seconds, 3), **({} if ray is None else {"backend": "ray"})})
        atomic_write_bytes(throughput_file, json.dumps(history).encode())
    missing = [i for i, (c, p) in enumerate(zip(chunks, shard_paths))
               if _read_shard(p, [e.index for e in c]) is None]
    if missing:  # interrupted on purpose (max_chunks): leave the shards for a rerun
        return CollectResult(path, 0, 0, 0, len(todo), len(chunks), steps, wall, rate, worker_rate)

    ds, meta = _merge(task, spec, seed, plans, chunks, shard_paths, ckpts)
    total_steps = sum(h["steps"] for h in history)
    total_wall = sum(h["wall_seconds"] for h in history)
    total_worker = sum(h["worker_seconds"] for h in history)
    throughput = {
        "env_steps": total_steps,
        "wall_seconds": round(total_wall, 3),
        "steps_per_second": round(total_steps / total_wall, 1) if total_wall else None,
        "per_worker_steps_per_second": round(total_steps / total_worker, 1) if total_worker else None,
        "runs": history,
    }
    write_dataset(ds, path, meta, sidecar={"throughput": throughput})  # timings in the sidecar only
    if not keep_shards:
        shutil.rmtree(shard_dir, ignore_errors=True)
    return CollectResult(path, len(plans), ds.num_episodes, ds.num_transitions, len(todo), len(chunks),
                         steps, wall, rate, worker_rate, ds.manifest)


def _collect_on_ray(address: str, workers: int, jobs, account) -> None:
    """The chunks of ``jobs`` as Ray tasks; each shard is written here as it arrives."""
    from .backends import RayPool
    from .ppo import NumpyPolicy

    checkpoints = jobs[0][4]
    with RayPool(address, local_cpus=workers) as pool:
        policies = pool.put(tuple(NumpyPolicy.load(path) for path, _ in checkpoints))
        tasks = [(name, seed, plans, ckpts, policies) for name, seed, plans, _, ckpts in jobs]
        for i, res, err in pool.map(_ray_chunk, tasks):
            if err is not None:
                raise err
            atomic_write_bytes(jobs[i][3], res.pop("npz"))
            account(res, len(jobs[i][2]))


def _merge(task: Task, spec: Preset, seed: int, plans, chunks, shard_paths, ckpts) -> Tuple[Dataset, dict]:
    parts = [_read_shard(p, [e.index for e in c]) for c, p in zip(chunks, shard_paths)]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    lengths = arrays.pop("episodes/length")
    arrays.pop("episodes/index")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    fam = np.array([_FAMILIES.index(p.family) for p in plans], dtype=np.int64)
    # behaviour ids: 0 scripted, 1 burst, then 2 knobs where a plan has it, then the PPO checkpoints
    first_ppo = 3 if "knobs" in {p.family for p in plans} else 2
    ids = {0: 0, 1: 1, 3: 2}
    behavior = np.array([first_ppo + p.checkpoint if f == 2 else ids[f] for f, p in zip(fam, plans)], dtype=np.int64)
    meta_cols = {
        "index": np.array([p.index for p in plans], dtype=np.int64),
        "aggressiveness": np.array([p.g for p in plans]),
        "aggressiveness_burst": np.array([p.g_burst for p in plans]),
        "burst_period": np.array([p.period for p in plans], dtype=np.int64),
        "burst_length": np.array([p.burst for p in plans], dtype=np.int64),
        "action_scale": np.array([p.scale for p in plans]),
        "noise": np.array([p.noise for p in plans]),
    }
    if first_ppo == 3:
        knobs = np.array([p.knobs or (np.nan,) * 4 for p in plans], dtype=np.float64)
        for i, name in enumerate(("speed", "margin", "weave", "noise")):
            meta_cols[f"knob_{name}"] = knobs[:, i]
    ds = Dataset(
        task=task.name,
        **{k: arrays[k] for k in ("observations", "next_observations", "actions", "rewards", "costs",
                                  "terminals", "timeouts")},
        episode_starts=starts,
        episode_lengths=lengths.astype(np.int64),
        signals={k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("signals/")},
        cost_components={k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("cost_components/")},
        infos={k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("infos/")},
        episode_behavior=behavior,
        episode_meta=meta_cols,
    )
    ds.episode_meta["return"] = ds.episode_returns
    ds.episode_meta["cost"] = ds.episode_costs
    ds.episode_meta["terminated"] = ds.terminals[starts + lengths - 1].astype(np.int64)
    collected = ds.num_episodes
    kept = np.arange(collected)
    if spec.keep is not None:
        kept = thin_grid(ds.episode_meta["return"], ds.episode_meta["cost"], spec.keep, seed, bins=spec.thin_bins)
        ds = ds.select_episodes(kept)
    behaviors = [
        {"id": 0, "family": "scripted", "controller": "sdt.behavior.make_controller",
         "knobs": "episodes/aggressiveness, episodes/action_scale"},
        {"id": 1, "family": "burst", "controller": "sdt.behavior.make_controller",
         "knobs": "episodes/aggressiveness (base), episodes/aggressiveness_burst, "
                  "episodes/burst_period, episodes/burst_length"},
    ] + ([{"id": 2, "family": "knobs", "controller": "sdt.data.behavior.Knobs.independent",
           "knobs": "episodes/knob_speed, knob_margin, knob_weave, knob_noise"}] if first_ppo == 3 else []) + [
        {"id": first_ppo + i, "family": "ppo", "checkpoint": path, "sha256": sha, "knobs": "episodes/noise"}
        for i, (path, sha) in enumerate(ckpts)]
    meta = {
        "preset": spec.name,
        "preset_params": asdict(spec),
        "seed": seed,
        "spec": task.spec,
        "behaviors": behaviors,
        "episodes_collected": collected,
        "episodes_kept": ds.num_episodes,
        "thinning": None if spec.keep is None else {"grid": [spec.thin_bins] * 2,
                                                    "axes": ["episode cost", "episode return"],
                                                    "keep": spec.keep},
        "env": {"factory": "sdt.envs.make_env", "seed": seed,
                "episode": "reset(options={'episode_index': episodes/index})"},
        "family_counts": {f: int((fam[kept] == i).sum()) for i, f in enumerate(_FAMILIES)},
    }
    return ds, meta
