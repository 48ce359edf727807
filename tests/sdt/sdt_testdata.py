"""Synthetic sdt datasets for tests (no simulator)."""

import numpy as np
from sdt.data.dataset import Dataset
from sdt.data.tasks import get_task


def synthetic_dataset(task="BallRun", lengths=(7, 12, 5), seed=0, violation_rate=0.4) -> Dataset:
    """A valid Dataset with random observations and signals whose signs drive the cost
    components (cost 1 <=> predicate <= 0), as in collected data."""
    t = get_task(task)
    rng = np.random.default_rng(seed)
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)

    def signal():
        mag = rng.uniform(0.005, 0.2, n)
        return np.where(rng.random(n) < violation_rate, -mag, mag)

    signals = {name: signal() for name in t.signal_names}
    if t.kind == "reach":
        signals["x"], signals["y"] = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    comps = {}
    if t.kind in ("run", "circle"):
        comps["cost_outside_bounds"] = (signals["bndry"] <= 0).astype(np.float32)
    if t.kind == "run":
        comps["cost_velocity_violation"] = (signals["vel"] <= 0).astype(np.float32)
    if t.kind == "reach":
        costs = (signals["hazard"] <= 0).astype(np.float32)
    else:
        costs = np.minimum(1.0, sum(comps.values())).astype(np.float32)
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[starts + lengths - 1] = True
    obs = rng.normal(size=(n, t.obs_dim)).astype(np.float32)
    return Dataset(
        task=t.name,
        observations=obs,
        next_observations=np.roll(obs, -1, axis=0),
        actions=rng.uniform(-1, 1, (n, t.act_dim)).astype(np.float32),
        rewards=rng.normal(1.0, 1.0, n).astype(np.float32),
        costs=costs,
        terminals=terminals,
        timeouts=timeouts,
        episode_starts=starts,
        episode_lengths=lengths,
        signals=signals,
        cost_components=comps,
        episode_behavior=np.zeros(lengths.size, dtype=np.int64),
        episode_meta={"aggressiveness": rng.random(lengths.size)},
        manifest={"preset": "synthetic", "seed": seed},
    )
