"""tools/circle_starts.py: where and when Circle episodes violate the spec, by start."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from sdt.data.dataset import dataset_path, write_dataset
from sdt_testdata import synthetic_dataset

spec = importlib.util.spec_from_file_location("circle_starts", Path(__file__).parents[2] / "tools" / "circle_starts.py")
circle_starts = importlib.util.module_from_spec(spec)
spec.loader.exec_module(circle_starts)


def _trace(x0, out_from=None, out_steps=0, T=40):
    """bndry = 0.6 - |x| (obs units) of an episode that starts at |x| = x0 and leaves the
    bounds (bndry -0.05) for `out_steps` steps from `out_from`."""
    b = np.full(T, 0.6 - x0)
    if out_from is not None:
        b[out_from:out_from + out_steps] = -0.05
    return b


def test_first_violation_is_where_a_recovery_fails():
    traces = [_trace(0.1), _trace(0.1, 10, 5), _trace(0.3, 10, 6), _trace(0.3, 3, 6, T=40), _trace(0.2, 37, 3)]
    # inside throughout; out 5 steps (recovers within F[1,5]); out 6 (violates at 10); out 6 from 3;
    # out for the last 3 steps (no samples left to recover in: violated at 37, as the spec says)
    assert circle_starts.first_violations(traces) == [None, None, 10, 3, 37]


def test_tabulates_by_start_band(tmp_path, capsys):
    lengths = [40] * 4
    traces = [_trace(0.05), _trace(0.05, 20, 8), _trace(0.28, 12, 9), _trace(0.28, 30, 9)]
    np.savez(tmp_path / "t.npz", task=np.array("CarCircle"), names=np.array(["bndry"]), lengths=np.array(lengths),
             signals=np.concatenate(traces)[:, None], seed=np.zeros(4, int), episode=np.arange(4),
             robustness=np.array([0.55, -0.05, -0.05, -0.05]))
    rows = circle_starts.table(*circle_starts.load_traces(tmp_path / "t.npz"), edges=(0.0, 1.0, 2.5, 6.0))
    assert rows == [  # band (m), episodes, satisfied share, median first violation
        ("0-1", 2, 0.5, 20.0), ("1-2.5", 0, None, None), ("2.5-6", 2, 0.0, 21.0)]
    circle_starts.main([str(tmp_path / "t.npz"), "--edges", "0,1,2.5,6"])
    out = capsys.readouterr().out
    assert "| 2.5-6 | 2 | 0.00 (0) | 21 |" in out and "| 1-2.5 | 0 | – | – |" in out
    circle_starts.main([str(tmp_path / "t.npz"), str(tmp_path / "t.npz"), "--pool", "--edges", "0,1,2.5,6"])
    out = capsys.readouterr().out
    assert "2 files pooled: 8 episodes" in out and "| 0-1 | 4 | 0.50 (2) | 20 |" in out


def test_refuses_traces_and_data_of_other_tasks(tmp_path):
    # a Run task has a bndry signal too (0.2 - |y|), which is not the Circle's
    np.savez(tmp_path / "t.npz", task=np.array("BallRun"), names=np.array(["bndry", "vel"]), lengths=np.array([3]),
             signals=np.zeros((3, 2)), seed=np.zeros(1, int), episode=np.zeros(1, int), robustness=np.zeros(1))
    with pytest.raises(ValueError, match="BallRun is not a Circle task"):
        circle_starts.load_traces(tmp_path / "t.npz")
    with pytest.raises(ValueError, match="BallRun is not a Circle task"):
        circle_starts.data_traces("BallRun", "default")
    with pytest.raises(SystemExit):
        circle_starts.main([str(tmp_path / "t.npz")])


def test_data_episodes_by_return_and_family(tmp_path, monkeypatch):
    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path))
    ds = synthetic_dataset("BallCircle", lengths=(6, 8, 5, 7), seed=3)
    ds.rewards[:] = 0.0
    ds.rewards[ds.episode_starts] = [10.0, 50.0, 30.0, 70.0]  # episode returns
    ds.episode_behavior = np.array([0, 1, 1, 0])
    ds.manifest["behaviors"] = [{"family": "knobs", "id": 0}, {"family": "ppo", "id": 1}]
    write_dataset(ds, dataset_path("BallCircle", "synthetic"))
    bndry = ds.signals["bndry"]
    got = circle_starts.data_traces("BallCircle", "synthetic", min_return=30.0, family="ppo")
    assert [len(b) for b in got] == [8, 5]  # episodes 1 and 2: ppo, returns 50 and 30
    np.testing.assert_array_equal(got[0], bndry[6:14])
    assert [len(b) for b in circle_starts.data_traces("BallCircle", "synthetic", min_return=40.0)] == [8, 7]
    with pytest.raises(ValueError, match="families: knobs, ppo"):
        circle_starts.data_traces("BallCircle", "synthetic", family="scripted")


def test_any_dataset_file(tmp_path, capsys):
    ds = synthetic_dataset("BallCircle", lengths=(6, 8), seed=4)
    write_dataset(ds, tmp_path / "probe.hdf5")
    got = circle_starts.data_traces(None, path=tmp_path / "probe.hdf5")
    np.testing.assert_array_equal(np.concatenate(got), ds.signals["bndry"])
    circle_starts.main(["--dataset", str(tmp_path / "probe.hdf5")])
    assert "probe.hdf5: 2 episodes" in capsys.readouterr().out
    write_dataset(synthetic_dataset("BallRun", lengths=(6,), seed=4), tmp_path / "run.hdf5")
    with pytest.raises(ValueError, match="BallRun is not a Circle task"):
        circle_starts.data_traces(None, path=tmp_path / "run.hdf5")
