"""sdt.data.collect and the sdt CLI: determinism across workers, resume, thinning, end to end."""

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


def _same(a, b):
    """Every array the dataset file stores (sdt.data's own list of them) is identical."""
    xa, xb = _arrays(a), _arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k]), k


def test_plan_is_deterministic():
    a = plan_episodes("BallRun", get_preset("BallRun", "small"), seed=3)
    assert a == plan_episodes("BallRun", get_preset("BallRun", "small"), seed=3)
    assert a != plan_episodes("BallRun", get_preset("BallRun", "small"), seed=4)
    fams = {p.family for p in a}
    assert fams == {"scripted", "burst"}  # no checkpoints: no PPO episodes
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
    assert ds.manifest["throughput"]["env_steps"] == 800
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


def test_find_checkpoints_skips_duplicate_final(tmp_path):
    from sdt.data.collect import find_checkpoints

    run = tmp_path / "policies" / "AntRun" / "limit-inf-seed-0"
    run.mkdir(parents=True)
    for name in ("step-00100000.pt", "step-00200000.pt", "final.pt"):
        (run / name).write_bytes(name.encode())
    other = tmp_path / "policies" / "AntRun" / "short"
    other.mkdir()
    (other / "final.pt").write_bytes(b"x")
    names = [(p.parent.name, p.name) for p in find_checkpoints("AntRun", tmp_path)]
    assert names == [("limit-inf-seed-0", "step-00100000.pt"), ("limit-inf-seed-0", "step-00200000.pt"),
                     ("short", "final.pt")]
    assert find_checkpoints("BallRun", tmp_path) == []
