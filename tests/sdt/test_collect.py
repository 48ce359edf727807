"""sdt.data.collect and the sdt CLI: determinism across workers, resume, thinning, end to end."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("bullet_safety_gym")

from sdt.data.collect import Preset, collect, get_preset, plan_episodes, thin_grid  # noqa: E402
from sdt.data.dataset import _arrays, load_dataset  # noqa: E402
from sdt.data.tasks import get_task  # noqa: E402

TINY = Preset("tiny", episodes=8, chunk=2, burst_fraction=0.5, slow_fraction=0.5)
KNOBS = Preset("tiny-knobs", episodes=8, keep=6, chunk=4, knobs_fraction=0.5, ppo_fraction=0.5, thin_bins=4)


def _same(a, b):
    """Every array the dataset file stores (sdt.data's own list of them) is identical."""
    xa, xb = _arrays(a), _arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k], equal_nan=xa[k].dtype.kind == "f"), k


def test_plan_is_deterministic():
    a = plan_episodes("BallRun", get_preset("BallRun", "small"), seed=3)
    assert a == plan_episodes("BallRun", get_preset("BallRun", "small"), seed=3)
    assert a != plan_episodes("BallRun", get_preset("BallRun", "small"), seed=4)
    fams = {p.family for p in a}
    assert fams == {"scripted", "burst", "knobs"}  # no checkpoints: no PPO episodes
    knobs = [p.knobs for p in a if p.family == "knobs"]
    assert 0.6 < len(knobs) / len(a) < 0.8  # the preset's 70 %
    lo, hi = get_preset("BallRun", "small").margin_range
    assert all(len(k) == 4 and 0 <= min(k) and max(k) <= 1 and lo <= k[1] <= hi for k in knobs)
    ppo = plan_episodes("AntRun", get_preset("AntRun", "default"), seed=0, n_checkpoints=3)
    assert {p.checkpoint for p in ppo if p.family == "ppo"} == {0, 1, 2}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref")
    res = collect("BallRun", TINY, seed=5, workers=1, root=root, progress=False)
    return res, load_dataset(path=res.path)


def test_collect_writes_valid_dataset(reference):
    res, ds = reference
    task = get_task("BallRun")
    assert res.episodes_kept == 8 and ds.num_transitions == 8 * task.episode_length
    assert res.chunks_run == res.chunks_total == 4 and res.steps_per_second > 0
    assert res.manifest["throughput"]["env_steps"] == 800 and "throughput" not in ds.manifest
    assert json.loads(res.path.with_suffix(".json").read_text())["throughput"]["env_steps"] == 800
    assert ds.timeouts.sum() == 8 and not ds.terminals.any()
    comp = ds.cost_components
    np.testing.assert_array_equal(ds.costs,
                                  np.minimum(1, comp["cost_outside_bounds"] + comp["cost_velocity_violation"]))
    # signals are the task's signals of next_observations and their signs match the costs
    np.testing.assert_allclose(ds.signals["bndry"], 0.2 - np.abs(ds.next_observations[:, 1]), atol=1e-7)
    np.testing.assert_array_equal(comp["cost_velocity_violation"] > 0, ds.signals["vel"] <= 0)
    np.testing.assert_array_equal(ds.observations[1:100], ds.next_observations[:99])
    assert set(ds.episode_behavior.tolist()) <= {0, 1}
    np.testing.assert_allclose(ds.episode_meta["return"], ds.episode_returns)


def test_same_data_for_any_worker_count(reference, tmp_path):
    _, ref = reference
    res = collect("BallRun", TINY, seed=5, workers=2, root=tmp_path, progress=False)
    _same(ref, load_dataset(path=res.path))
    first, _ = reference  # the file itself: no timestamps, no timings (those are in the sidecar)
    assert res.path.read_bytes() == first.path.read_bytes()


def test_resume_after_interruption(reference, tmp_path):
    _, ref = reference
    part = collect("BallRun", TINY, seed=5, workers=1, root=tmp_path, progress=False, max_chunks=3)
    assert part.chunks_run == 3 and not part.path.exists()
    shards = sorted((tmp_path / "shards").rglob("chunk-*.npz"))
    assert len(shards) == 3
    shards[1].write_bytes(shards[1].read_bytes()[:100])  # a shard killed mid-write
    res = collect("BallRun", TINY, seed=5, workers=1, root=tmp_path, progress=False)
    assert res.chunks_run == 2 and res.chunks_total == 4  # the broken one and the missing one
    _same(ref, load_dataset(path=res.path))
    assert not (tmp_path / "shards").exists() or not any((tmp_path / "shards").iterdir())
    assert len(res.manifest["throughput"]["runs"]) == 2


def test_thin_grid():
    rng = np.random.default_rng(0)
    ret = np.r_[rng.normal(100, 1, 500), rng.uniform(0, 1000, 50)]  # one dense blob
    cost = np.r_[np.zeros(500), rng.uniform(0, 80, 50)]
    keep = thin_grid(ret, cost, 120, seed=1)
    assert keep.size == 120 and np.all(np.diff(keep) > 0)
    assert (keep >= 500).sum() >= 45  # the sparse episodes survive ...
    assert (keep < 500).sum() <= 75  # ... the blob is thinned
    np.testing.assert_array_equal(keep, thin_grid(ret, cost, 120, seed=1))
    assert thin_grid(ret, cost, 1000, seed=1).size == 550


def _sdt(*args, env=None):
    cmd = [sys.executable, "-c", "import sys; from sdt.cli import main; sys.exit(main())", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)


def test_cli_end_to_end(tmp_path):
    env = dict(os.environ, SDT_DATA_DIR=str(tmp_path / "unused"))
    d = str(tmp_path / "data")
    r = _sdt("collect", "ball-run", "--preset", "tiny", "--data-dir", d, "--quiet", "--workers", "1", env=env)
    assert r.returncode == 0, r.stderr
    assert "12 episodes" in r.stdout and "steps/s" in r.stdout
    r = _sdt("relabel", "BallRun", "--preset", "tiny", "--data-dir", d, env=env)
    assert r.returncode == 0, r.stderr
    assert '"from_cache": false' in r.stdout and '"transitions": 1200' in r.stdout
    r = _sdt("relabel", "BallRun", "--preset", "tiny", "--data-dir", d, env=env)
    assert '"from_cache": true' in r.stdout
    r = _sdt("data-report", "BallRun", "--preset", "tiny", "--data-dir", d, "--out", str(tmp_path / "rep"), env=env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rep" / "BallRun-tiny.png").exists() and "| paper | 12 |" in r.stdout
    assert not (tmp_path / "unused").exists()
    r = _sdt("relabel", "BallPush", env=env)
    assert r.returncode == 2 and "unknown task" in r.stderr and "Traceback" not in r.stderr
    r = _sdt("relabel", "BallRun", "--preset", "nope", "--data-dir", d, env=env)
    assert r.returncode == 2 and "sdt collect BallRun --preset nope" in r.stderr


def test_find_checkpoints_skips_duplicate_final(tmp_path, monkeypatch):
    from sdt.data import ppo
    from sdt.data.collect import find_checkpoints

    shipped = ppo.packaged_policies("BallRun")
    monkeypatch.setattr(ppo, "POLICY_DIR", tmp_path / "shipped")  # DroneReach ships none here
    (tmp_path / "shipped" / "BallRun").mkdir(parents=True)
    for p in shipped:
        (tmp_path / "shipped" / "BallRun" / p.name).write_bytes(p.read_bytes())

    run = tmp_path / "policies" / "DroneReach" / "limit-inf-seed-0"
    run.mkdir(parents=True)
    for name in ("step-00100000.pt", "step-00200000.pt", "final.pt"):
        (run / name).write_bytes(name.encode())
    other = tmp_path / "policies" / "DroneReach" / "short"
    other.mkdir()
    (other / "final.pt").write_bytes(b"x")
    names = [(p.parent.name, p.name) for p in find_checkpoints("DroneReach", tmp_path)]
    assert names == [("limit-inf-seed-0", "step-00100000.pt"), ("limit-inf-seed-0", "step-00200000.pt"),
                     ("short", "final.pt")]
    shipped = ppo.packaged_policies("BallRun")  # no user policies for BallRun here: only the shipped ones
    assert find_checkpoints("BallRun", tmp_path) == shipped and all(p.suffix == ".npz" for p in shipped)
    assert shipped and ppo.packaged_policies("DroneReach") == []  # (the DroneReach names above are the user's)


def test_knobs_and_shipped_policy_episodes(tmp_path):
    """The DSRL-like families end to end: independent-knob controllers and an exported PPO
    policy (.npz), with their ids and knobs in the file, the same data for 1 or 2 workers."""
    import torch
    from sdt.data import ppo

    ac = ppo._actor_critic(torch, 7, 2, (8, 8), -0.5)
    sd = {k: v.detach().numpy() for k, v in ac.state_dict().items() if k.startswith("pi.") or k == "log_std"}
    policy = tmp_path / "policy.npz"
    policy.write_bytes(ppo._npz_bytes({**sd, "obs_mean": np.zeros(7), "obs_var": np.ones(7)}))
    one = collect("BallRun", KNOBS, seed=2, workers=1, root=tmp_path / "a", progress=False, checkpoints=[policy])
    two = collect("BallRun", KNOBS, seed=2, workers=2, root=tmp_path / "b", progress=False, checkpoints=[policy])
    ds = load_dataset(path=one.path)
    _same(ds, load_dataset(path=two.path))
    behaviors = {b["id"]: b["family"] for b in ds.manifest["behaviors"]}
    assert behaviors == {0: "scripted", 1: "burst", 2: "knobs", 3: "ppo"}
    plans = plan_episodes("BallRun", KNOBS, seed=2, n_checkpoints=1)
    assert {p.family for p in plans} >= {"knobs", "ppo"}
    assert ds.num_episodes == 6  # thinned from 8
    knob = ds.episode_behavior == 2
    assert knob.any() and np.all(np.isfinite(ds.episode_meta["knob_speed"][knob]))
    assert np.all(np.isnan(ds.episode_meta["knob_speed"][~knob]))


def test_preset_variants_for_data_ablations(tmp_path):
    from collections import Counter

    from sdt.cli import with_ppo_fraction, without_thinning

    base = get_preset("CarCircle", "default")  # 20 % PPO, 70 % knobs, the rest bursts and plain scripted
    variant = with_ppo_fraction(base, 0.6)
    assert variant.name == "default-ppo0.6" and variant.ppo_fraction == 0.6
    assert variant.knobs_fraction == pytest.approx(0.35)  # 0.7 x (1 - 0.6) / (1 - 0.2)
    shares = {p: Counter(e.family for e in plan_episodes("CarCircle", p, seed=0, n_checkpoints=25))
              for p in (base, variant)}
    n = base.episodes
    assert abs(shares[variant]["ppo"] / n - 0.6) < 0.03 and abs(shares[variant]["knobs"] / n - 0.35) < 0.03
    rest = {p: (n - shares[p]["ppo"] - shares[p]["knobs"]) / n for p in shares}
    assert rest[variant] == pytest.approx(rest[base] * 0.5, abs=0.02)  # bursts and plain scripted scaled alike
    assert with_ppo_fraction(base, 0.2).knobs_fraction == pytest.approx(base.knobs_fraction)
    unthinned = without_thinning(variant)
    assert (unthinned.name, unthinned.keep, unthinned.episodes) == ("default-ppo0.6-unthinned", None, 3000)
    assert base.keep == 1000  # the same episodes, all kept
    assert plan_episodes("CarCircle", unthinned, 0, 25) == plan_episodes("CarCircle", variant, 0, 25)
    r = _sdt("collect", "BallRun", "--preset", "tiny", "--ppo-fraction", "1.5", "--data-dir", str(tmp_path))
    assert r.returncode == 2 and "--ppo-fraction must be in [0, 1], got 1.5" in r.stderr
    d = tmp_path / "data"
    r = _sdt("collect", "BallRun", "--preset", "tiny", "--no-thin", "--data-dir", str(d), "--quiet", "--workers", "1")
    assert r.returncode == 0, r.stderr
    ds = load_dataset(path=d / "BallRun-tiny-unthinned.hdf5")
    assert ds.num_episodes == 12 and ds.manifest["preset"] == "tiny-unthinned"
