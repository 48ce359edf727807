"""tools/ppo_runs.py: a sweep's training table from its runs' logs."""

import importlib.util
import json
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("ppo_runs", Path(__file__).parents[2] / "tools" / "ppo_runs.py")
ppo_runs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ppo_runs)


def _run(root: Path, limit: float, returns, costs, lams, every=2):
    run = root / f"limit-{limit:g}-seed-0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"cost_limit": limit, "checkpoint_every": every}))
    rows = [{"steps": 1 + i, "ep_return": r, "ep_cost": c, "lagrange": lam, "seconds": 1.5}
            for i, (r, c, lam) in enumerate(zip(returns, costs, lams))]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_table_of_a_sweep(tmp_path, capsys):
    # steps 1..4, checkpoints every 2 steps: rows at steps 2 and 4, averaged over 2 epochs
    _run(tmp_path, 10.0, [10, 20, 30, 50], [4, 8, 2, 0], [0.0, 3.0, 1.0, 0.5])
    _run(tmp_path, float("inf"), [100, 200, 300, 400], [9, 9, 9, 9], [0, 0, 0, 0])
    ppo_runs.main([str(tmp_path), "--window", "2"])
    out = capsys.readouterr().out.splitlines()
    table = out[out.index("| limit | 2 | 4 | largest multiplier | mean | seconds |"):]
    assert table[2] == "| inf | 150 / 9 | 350 / 9 | - | 250 / 9 | 6 |"  # the unconstrained run first
    assert table[3] == "| 10 | 15 / 6 | 40 / 1 | 3.0 | 28 / 4 | 6 |"


def test_refuses_a_folder_without_runs(tmp_path):
    with pytest.raises(SystemExit):
        ppo_runs.main([str(tmp_path)])
