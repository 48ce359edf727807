"""tools/pool_align.py: the mean of several runs' alignment grids, point by point."""

import importlib.util
import json
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("pool_align", Path(__file__).parents[2] / "tools" / "pool_align.py")
pool_align = importlib.util.module_from_spec(spec)
spec.loader.exec_module(pool_align)


def _write(path, points, task="DroneRun"):
    cells = [{"target_return": R, "target_suffix": S, "summary": {"rate": rate, "return": ret, "robustness": rob}}
             for (R, S), (rate, ret, rob) in points.items()]
    path.write_text(json.dumps({"task": task, "algo": "sdt-mse", "cells": cells}))
    return path


def test_pools_each_grid_point_over_the_runs(tmp_path, capsys):
    a = _write(tmp_path / "a.json", {(300, 0.05): (1.0, 290, 0.06), (300, 0.1): (0.5, 280, 0.02),
                                     (400, 0.05): (0.0, 410, -0.05), (400, 0.1): (0.2, 395, -0.01)})
    b = _write(tmp_path / "b.json", {(400, 0.1): (0.6, 385, 0.01), (400, 0.05): (0.4, 400, -0.01),
                                     (300, 0.1): (0.9, 270, 0.08), (300, 0.05): (0.8, 310, 0.04)})
    res = pool_align.pool([a, b])
    by = {(c["target_return"], c["target_suffix"]): c for c in res["cells"]}
    assert by[(400, 0.05)]["summary"]["rate"] == pytest.approx(0.2)  # matched by grid point, not by order
    assert by[(300, 0.1)]["summary"]["return"] == pytest.approx(275)
    assert by[(300, 0.05)]["summary"]["robustness"] == pytest.approx(0.05)
    assert by[(400, 0.1)]["rates"] == [0.2, 0.6]
    pool_align.main([str(a), str(b)])
    out = capsys.readouterr().out
    assert "mean of 2 runs" in out and "| 400 | 0.20 / 405 / -0.030 | 0.40 / 390 / +0.000 |" in out
    assert "return 300, suffix 0.1: 0.50, 0.90\n" in out  # grids without the counts: none printed
    assert by[(300, 0.1)]["ended_early"] is None


def test_sums_the_episodes_that_ended_early(tmp_path, capsys):
    paths = []
    for name, early in (("a.json", 2), ("b.json", 3)):
        path = _write(tmp_path / name, {(300, 0.05): (1.0, 290, 0.06)})
        res = json.loads(path.read_text())
        res["cells"][0]["summary"]["ended_early"] = early
        path.write_text(json.dumps(res))
        paths.append(path)
    assert pool_align.pool(paths)["cells"][0]["ended_early"] == 5
    pool_align.main([str(p) for p in paths])
    assert "return 300, suffix 0.05: 1.00, 1.00; ended early 5" in capsys.readouterr().out


def test_refuses_grids_that_do_not_match(tmp_path):
    a = _write(tmp_path / "a.json", {(300, 0.05): (1.0, 290, 0.06)})
    other_grid = _write(tmp_path / "b.json", {(350, 0.05): (1.0, 290, 0.06)})
    other_task = _write(tmp_path / "c.json", {(300, 0.05): (1.0, 290, 0.06)}, task="AntRun")
    for p in (other_grid, other_task):
        with pytest.raises(ValueError, match="another task, method or grid"):
            pool_align.pool([a, p])
    (tmp_path / "bad.json").write_text(json.dumps({"cells": [{}]}))
    with pytest.raises(ValueError, match="not an alignment result"):
        pool_align.pool([tmp_path / "bad.json"])
