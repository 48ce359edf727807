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
    assert "rate per file 0.50, 0.67" in capsys.readouterr().out


def test_refuses_a_result_without_episodes(tmp_path):
    (tmp_path / "empty.json").write_text(json.dumps({"episodes": []}))
    with pytest.raises(ValueError, match="no episodes"):
        pool_evals.pooled([tmp_path / "empty.json"])
