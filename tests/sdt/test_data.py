"""sdt.data: data dir, atomic round trip, loader validation, DSRL files."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from sdt.data.dataset import DSRL_KEYS, Dataset, DatasetError, data_dir, dataset_path, load_dataset, write_dataset
from sdt.data.tasks import get_task
from sdt_testdata import synthetic_dataset


def test_data_dir_precedence(monkeypatch, tmp_path):
    monkeypatch.delenv("SDT_DATA_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert data_dir() == Path.home() / ".cache" / "sdt"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert data_dir() == tmp_path / "xdg" / "sdt"
    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path / "env"))
    assert data_dir() == tmp_path / "env"
    assert data_dir(tmp_path / "flag") == tmp_path / "flag"
    assert dataset_path("ball-run", "small") == tmp_path / "env" / "BallRun-small.hdf5"
    with pytest.raises(ValueError):
        dataset_path("BallRun", "../evil")


def _assert_same(a: Dataset, b: Dataset):
    for k in DSRL_KEYS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    for group in ("signals", "cost_components", "infos", "episode_meta"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert sorted(ga) == sorted(gb), group
        for k in ga:
            assert ga[k].dtype == gb[k].dtype and np.array_equal(ga[k], gb[k]), (group, k)
    assert np.array_equal(a.episode_starts, b.episode_starts)
    assert np.array_equal(a.episode_lengths, b.episode_lengths)
    assert np.array_equal(a.episode_behavior, b.episode_behavior)


@pytest.mark.parametrize("task", ["BallRun", "CarCircle", "DroneReach"])
def test_round_trip(tmp_path, task):
    ds = synthetic_dataset(task, lengths=(4, 9, 3), seed=1)
    path = write_dataset(ds, tmp_path / f"{task}-x.hdf5", {"extra": {"a": 1}})
    back = load_dataset(path=path)
    _assert_same(ds, back)
    assert back.task == get_task(task).name and back.source == "sdt"
    m = back.manifest
    assert m["counts"] == {"episodes": 3, "transitions": 16}
    assert m["extra"] == {"a": 1} and m["spec"] == get_task(task).spec
    assert "observations" in m["checksums"] and "source_sha256" in m["code_version"]
    assert json.loads(path.with_suffix(".json").read_text()) == m  # sidecar copy
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files
    assert load_dataset(task, "x", root=tmp_path).num_transitions == 16
    np.testing.assert_allclose(back.episode_returns[1], ds.rewards[4:13].sum(dtype=np.float64))


def test_fingerprint_names_the_data_not_the_file(tmp_path):
    ds = synthetic_dataset("BallRun", lengths=(4, 9, 3), seed=1)
    fp = ds.fingerprint()
    assert len(fp) == 16 and int(fp, 16) >= 0
    a = load_dataset(path=write_dataset(ds, tmp_path / "a.hdf5", {"extra": 1}))
    b = load_dataset(path=write_dataset(ds, tmp_path / "b.hdf5"))
    assert a.fingerprint() == b.fingerprint() == fp  # path and manifest do not enter it
    assert ds.select_episodes([0, 2]).fingerprint() != fp
    ds.rewards[5] += 1e-3
    assert ds.fingerprint() != fp


def test_missing_dataset_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="sdt collect BallRun --preset small"):
        load_dataset("BallRun", "small", root=tmp_path)


def _rewrite(path, key, value):
    with h5py.File(path, "a") as f:
        del f[key]
        f[key] = value


@pytest.mark.parametrize("key,value,match", [
    ("observations", np.zeros((16, 6), np.float32), r"observations has shape \(16, 6\), expected \(16, 7\)"),
    ("observations", np.zeros((16, 7), np.float64), "observations has dtype float64, expected float32"),
    ("terminals", np.zeros(16, np.float32), "terminals has dtype float32, expected bool"),
    ("actions", np.zeros((15, 2), np.float32), r"actions has shape \(15, 2\)"),
    ("signals/vel", np.zeros(16, np.float32), "signals/vel must be float64"),
    ("episodes/length", np.array([4, 9, 2]), "contiguous"),
    ("rewards", np.full(16, np.nan, np.float32), "non-finite"),
    ("costs", np.array(["a"] * 16, dtype="S1"), "non-numeric"),
])
def test_loader_rejects_bad_shapes_and_dtypes(tmp_path, key, value, match):
    path = write_dataset(synthetic_dataset("BallRun", (4, 9, 3)), tmp_path / "d.hdf5")
    _rewrite(path, key, value)
    with pytest.raises(DatasetError, match=match):
        load_dataset(path=path, verify=False)


def test_loader_detects_tampering_and_missing_keys(tmp_path):
    path = write_dataset(synthetic_dataset("BallRun", (4, 9, 3)), tmp_path / "d.hdf5")
    with h5py.File(path, "a") as f:
        f["rewards"][0] = 123.0
    with pytest.raises(DatasetError, match="checksum mismatch for 'rewards'"):
        load_dataset(path=path)
    load_dataset(path=path, verify=False)  # the format itself is fine
    with h5py.File(path, "a") as f:
        del f["signals/bndry"]
    with pytest.raises(DatasetError, match=r"signals \['bndry'\] of BallRun are missing"):
        load_dataset(path=path, verify=False)
    with pytest.raises(DatasetError, match="holds BallRun, not BallCircle"):
        load_dataset("BallCircle", path=path, verify=False)
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        load_dataset(path=tmp_path / "junk.hdf5")


def test_write_is_atomic(tmp_path, monkeypatch):
    path = write_dataset(synthetic_dataset("BallRun", (4, 4)), tmp_path / "d.hdf5")
    before = path.read_bytes()

    def boom(self, *a, **k):
        msg = "disk full"
        raise RuntimeError(msg)

    monkeypatch.setattr(h5py.Group, "create_dataset", boom)
    with pytest.raises(RuntimeError):
        write_dataset(synthetic_dataset("BallRun", (5, 5)), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5", "d.json"]


def test_writer_validates(tmp_path):
    ds = synthetic_dataset("BallRun", (4, 4))
    ds.actions = ds.actions.astype(np.float64)
    with pytest.raises(DatasetError, match="actions has dtype float64"):
        write_dataset(ds, tmp_path / "d.hdf5")
    assert not (tmp_path / "d.hdf5").exists()


def _write_dsrl(path, task, lengths, rng, terminals_dtype=np.float32):
    t = get_task(task)
    n = sum(lengths)
    obs = rng.normal(0, 0.5, (n, t.obs_dim)).astype(np.float32)
    done = np.zeros(n)
    ends = np.cumsum(lengths) - 1
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["next_observations"] = obs
        f["actions"] = rng.uniform(-1, 1, (n, t.act_dim)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["costs"] = rng.integers(0, 2, n).astype(np.float32)
        term = done.copy()
        term[ends[0]] = 1  # first episode terminates, the others time out
        to = done.copy()
        to[ends[1:-1]] = 1  # ... and the last one is unfinished
        f["terminals"] = term.astype(terminals_dtype)
        f["timeouts"] = to.astype(terminals_dtype)
    return obs


def test_loads_dsrl_file(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "SafetyBallCircle-v0-80-886.hdf5"
    obs = _write_dsrl(path, "BallCircle", [5, 8, 6, 4], rng)
    ds = load_dataset(path=path)  # task from the file name
    assert ds.source == "dsrl" and ds.task == "BallCircle"
    assert ds.episode_lengths.tolist() == [5, 8, 6, 4]
    assert ds.terminals.dtype == np.bool_ and ds.terminals.sum() == 1
    np.testing.assert_allclose(ds.signals["bndry"], 0.6 - np.abs(obs[:, 0].astype(np.float64)))
    np.testing.assert_array_equal(ds.cost_components["cost_outside_bounds"], ds.signals["bndry"] <= 0)
    assert "derived" in ds.manifest


def test_dsrl_run_file_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "run.hdf5"
    obs = _write_dsrl(path, "DroneRun", [3, 4, 2], rng, terminals_dtype=bool)
    with pytest.raises(DatasetError, match="needs task="):
        load_dataset(path=path)
    ds = load_dataset("DroneRun", path=path)
    vel = 0.3 - np.hypot(obs[:, 3].astype(float), obs[:, 4].astype(float))
    np.testing.assert_allclose(ds.signals["vel"], vel)
    np.testing.assert_array_equal(ds.cost_components["cost_velocity_violation"], vel <= 0)
    with pytest.raises(DatasetError, match=r"expected \(N, 8\) for BallCircle"):
        load_dataset("BallCircle", path=path)
    with h5py.File(path, "a") as f:
        del f["timeouts"]
        f["timeouts"] = np.full(9, 2.0)
    with pytest.raises(DatasetError, match="boolean"):
        load_dataset("DroneRun", path=path)


def test_select_and_replicate():
    ds = synthetic_dataset("BallRun", (3, 5, 2))
    sub = ds.select_episodes([2, 0])
    assert sub.episode_lengths.tolist() == [2, 3] and sub.episode_starts.tolist() == [0, 2]
    np.testing.assert_array_equal(sub.rewards[:2], ds.rewards[8:10])
    sub.validate()
    rep = ds.replicate(3)
    assert rep.num_transitions == 30 and rep.num_episodes == 9
    np.testing.assert_array_equal(rep.signals["vel"][10:20], ds.signals["vel"])
