"""tools/pool_evals.py: per-file rates and the pooled summary of several evaluation results."""

import importlib.util
import json
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("pool_evals", Path(__file__).parents[2] / "tools" / "pool_evals.py")
pool_evals = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pool_evals)


def _episode(seed, satisfied, ret, cost):
    return {"seed": seed, "episode": 0, "return": ret, "normalized_return": ret / 100, "cost": cost,
            "robustness": 0.01 if satisfied else -0.01, "satisfied": satisfied, "monitor_share": 0.0}


def test_pools_the_episodes_of_every_file(tmp_path, capsys):
    a = [_episode(0, True, 50, 0), _episode(0, False, 70, 4)]
    b = [_episode(1, True, 30, 0), _episode(1, True, 40, 0), _episode(1, False, 90, 2)]
    for name, eps in (("a.json", a), ("b.json", b)):
        (tmp_path / name).write_text(json.dumps({"episodes": eps}))
    out = pool_evals.pooled([tmp_path / "a.json", tmp_path / "b.json"])
    assert out["rates"] == [0.5, pytest.approx(2 / 3)]
    s = out["summary"]
    assert s["episodes"] == 5 and s["rate"] == pytest.approx(3 / 5)  # pooled, not the mean of 0.5 and 2/3
    assert s["reward"] == pytest.approx((50 + 70 + 30 + 40 + 90) / 500) and s["cost"] == pytest.approx(6 / 5)
    pool_evals.main([str(tmp_path / "a.json"), str(tmp_path / "b.json")])
    se = (((0.5 - 7 / 12) ** 2 + (2 / 3 - 7 / 12) ** 2) / 1) ** 0.5 / 2 ** 0.5  # sample std over the 2 files / sqrt(2)
    assert f"rate per file 0.50, 0.67 (mean 0.583, SE over files {se:.3f})" in capsys.readouterr().out


def test_refuses_a_result_without_episodes(tmp_path):
    (tmp_path / "empty.json").write_text(json.dumps({"episodes": []}))
    with pytest.raises(ValueError, match="no episodes"):
        pool_evals.pooled([tmp_path / "empty.json"])


def _write(path, eps):
    path.write_text(json.dumps({"episodes": eps}))
    return path


def _at(ep, index, reward):
    return {**ep, "episode": index, "normalized_return": reward}


def test_paired_difference_matches_a_hand_computation(tmp_path, capsys):
    # two runs; run 1 flips episodes 1 (0 -> 1) and 2 (1 -> 0), run 2 flips episode 0 (0 -> 1)
    base = [_write(tmp_path / "b0.json", [_at(_episode(0, s, 0, 0), i, 0.5) for i, s in enumerate([1, 0, 1, 1])]),
            _write(tmp_path / "b1.json", [_at(_episode(0, s, 0, 0), i, 0.5) for i, s in enumerate([0, 1])])]
    shuffled = reversed(list(enumerate([1, 1, 0, 1])))  # pairs are matched by episode index, not by order
    new = [_write(tmp_path / "n0.json", [_at(_episode(0, s, 0, 0), i, 0.7) for i, s in shuffled]),
           _write(tmp_path / "n1.json", [_at(_episode(0, s, 0, 0), i, 0.2) for i, s in enumerate([1, 1])])]
    d = pool_evals.paired(base, new)
    diffs = [0, 1, -1, 0, 1, 0]
    assert d["pairs"] == 6 and d["rate_diff"] == pytest.approx(1 / 6)
    mean = 1 / 6
    assert d["rate_diff_se"] == pytest.approx((sum((x - mean) ** 2 for x in diffs) / 5) ** 0.5 / 6 ** 0.5)
    assert d["rate_diff_per_file"] == [pytest.approx(0.0), pytest.approx(0.5)]
    assert d["reward_diff"] == pytest.approx((4 * 0.2 + 2 * -0.3) / 6)
    pool_evals.main(["--paired", str(base[0]), str(base[1]), "--", str(new[0]), str(new[1])])
    assert "rate +0.167" in capsys.readouterr().out


def test_paired_refuses_different_starts(tmp_path):
    a = _write(tmp_path / "a.json", [_at(_episode(0, True, 0, 0), i, 0.5) for i in range(3)])
    b = _write(tmp_path / "b.json", [_at(_episode(1, True, 0, 0), i, 0.5) for i in range(3)])
    with pytest.raises(ValueError, match="same .seed, episode. starts"):
        pool_evals.paired([a], [b])
    with pytest.raises(ValueError, match="1 files, against 2"):
        pool_evals.paired([a], [a, b])
    one = _write(tmp_path / "one.json", [_at(_episode(0, True, 0, 0), 0, 0.5)])
    with pytest.raises(ValueError, match="at least 2 paired episodes"):
        pool_evals.paired([one], [one])


def test_bad_input_is_a_usage_error_naming_the_file(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        pool_evals.main([str(tmp_path / "missing.json")])
    assert e.value.code == 2 and "missing.json" in capsys.readouterr().err
    (tmp_path / "other.json").write_text(json.dumps({"summary": {}}))
    with pytest.raises(SystemExit):
        pool_evals.main([str(tmp_path / "other.json")])
    assert "other.json: not an evaluation result" in capsys.readouterr().err
    (tmp_path / "keys.json").write_text(json.dumps({"episodes": [_episode(0, True, 1, 0), {"seed": 0, "episode": 1}]}))
    with pytest.raises(SystemExit):
        pool_evals.main([str(tmp_path / "keys.json")])
    assert "keys.json: episodes without normalized_return, satisfied" in capsys.readouterr().err


def test_counts_the_episodes_the_env_ended_early(tmp_path, capsys):
    """From ``terminated`` where the record has it, else from a length short of the task's
    (DroneCircle: 300 steps); and how many of those satisfied the spec on what was flown."""
    old = [{**_episode(0, True, 10, 0), "length": 31}, {**_episode(0, False, 10, 0), "length": 120},
           {**_episode(0, True, 90, 0), "length": 300}]
    new = [{**_episode(1, True, 10, 0), "length": 40, "terminated": True},
           {**_episode(1, True, 90, 0), "length": 300, "terminated": False}]
    (tmp_path / "old.json").write_text(json.dumps({"task": "DroneCircle", "episodes": old}))
    (tmp_path / "new.json").write_text(json.dumps({"task": "DroneCircle", "episodes": new}))
    assert pool_evals.pooled([tmp_path / "old.json", tmp_path / "new.json"])["summary"]["ended_early"] == 3
    pool_evals.main([str(tmp_path / "old.json"), str(tmp_path / "new.json")])
    assert "ended early (the env ended them before the time limit) 3, 2 of them satisfied" in capsys.readouterr().out
    pool_evals.main([str(tmp_path / "new.json")])
    assert "ended early (the env ended them before the time limit) 1, 1 of them satisfied" in capsys.readouterr().out
