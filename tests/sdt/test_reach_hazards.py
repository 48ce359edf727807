"""tools/reach_hazards.py: the steps at which a Reach episode breaks its hazard clause,
attributed to a puddle or the Box."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location("reach_hazards", Path(__file__).parents[2] / "tools" / "reach_hazards.py")
reach_hazards = importlib.util.module_from_spec(spec)
spec.loader.exec_module(reach_hazards)

PUDDLE = (np.array([[2.0, 0.0]]), np.array([1.0]), "puddle")  # centre (m), contact radius, kind


def _traces(xy_m, clearance):
    rows = np.array([(0.1 * h, 0.1 * x, 0.1 * y) for (x, y), h in zip(xy_m, clearance)])
    return {"names": np.array(["hazard", "x", "y"]), "signals": rows, "lengths": np.array([len(rows)])}


def test_a_long_stay_in_a_puddle_breaks_the_clause_and_a_short_touch_does_not():
    # 10 steps: steps 1-2 in the puddle (a touch that recovers within 5 steps: allowed), then
    # steps 4-9 at x = 6 touching something that is not the puddle (the Box) until the end
    xy = [(0, 0), (1.5, 0), (2.5, 0), (3.5, 0)] + [(6, 0)] * 6
    clearance = [1.0, -0.5, -0.5, 0.5] + [-0.1] * 6
    (ep,) = reach_hazards.attribute(_traces(xy, clearance), [PUDDLE])
    assert ep["fails"] == ["box"] * 6  # G(!(h>0) -> F[1,5] h>0) fails at each step of the last run
    np.testing.assert_allclose(ep["first_xy"], [6.0, 0.0])
    xy = [(0, 0)] + [(2.0, 0)] * 7 + [(4, 0)] * 2
    clearance = [1.0] + [-1.0] * 7 + [1.0] * 2
    (ep,) = reach_hazards.attribute(_traces(xy, clearance), [PUDDLE])
    assert ep["fails"] == ["puddle"] * 2  # 7 steps inside: only the first two see no recovery in 5
    assert ep["first_step"] == 1
    (ep,) = reach_hazards.attribute(_traces([(0, 0), (1.5, 0), (4, 0)], [1.0, -0.5, 1.0]), [PUDDLE])
    assert ep == {"fails": [], "first_xy": None, "first_step": None}


def test_a_trace_of_another_layout_is_refused():
    # at (2.5, 0) the puddle is 0.5 m inside contact, but the signal says 1 m of clearance
    with pytest.raises(ValueError, match="not its layout"):
        reach_hazards.attribute(_traces([(0, 0), (2.5, 0)], [1.0, 1.0]), [PUDDLE])


def test_data_families_count_the_clause_and_the_spec_per_behaviour(tmp_path, monkeypatch, capsys):
    from sdt.data.dataset import dataset_path, write_dataset
    from sdt_testdata import synthetic_dataset

    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path))
    ds = synthetic_dataset("BallReach", lengths=(8,) * 10, seed=1)
    hazard = np.full((10, 8), 0.05)
    hazard[2, 1:4] = -0.01  # a 3-step touch that recovers: the clause holds
    hazard[[3, 4, 6, 7, 8, 9], 1:7] = -0.01  # 6 steps in a hazard: the clause fails
    hazard[1, 0:2] = hazard[9, 0] = -0.01  # two start inside a hazard: 1 leaves in time, 9 does not
    x, y = np.zeros((10, 8)), np.zeros((10, 8))
    for e in (0, 5):  # goal A, then goal B: the whole spec holds
        x[e, 2], y[e, 2], x[e, 5], y[e, 5] = -0.6, 0.6, 0.6, 0.6
    ds.signals.update(hazard=hazard.ravel(), x=x.ravel(), y=y.ravel())
    ds.costs[:] = (ds.signals["hazard"] <= 0).astype(np.float32)
    ds.episode_behavior = np.repeat([0, 1], 5)
    ds.manifest["behaviors"] = [{"family": "ppo", "id": 0, "checkpoint": "p/BallReach/limit-0-step-00300000.npz"},
                                {"family": "knobs", "id": 1}]
    write_dataset(ds, dataset_path("BallReach"))
    res = reach_hazards.data_families("BallReach")
    assert res["all"] == {"episodes": 10, "keep": 0.4, "satisfy": 0.2, "start_inside": 0.2, "keep_inside": 0.5,
                          "keep_outside": 0.375}
    assert res["families"] == {"limit-0": {"episodes": 5, "keep": 0.6, "satisfy": 0.2},
                               "knobs": {"episodes": 5, "keep": 0.2, "satisfy": 0.2}}
    assert res["best"] == ("limit-0-step-00300000", 3, 5)
    reach_hazards.main(["--data", "BallReach", "--dataset", str(dataset_path("BallReach"))])
    out = capsys.readouterr().out
    assert "limit-0-step-00300000, 3 of 5 episodes" in out and "20.0% start inside a hazard" in out


def test_start_escapes_find_the_fastest_straight_way_out():
    pytest.importorskip("bullet_safety_gym")
    from sdt.data.envs import make_env
    from sdt.evaluate import EVAL_SEED_OFFSET

    with pytest.raises(ValueError, match="Ball Reach"):
        reach_hazards.start_escapes("CarReach", [0], 1)
    rows = reach_hazards.start_escapes("BallReach", [0], 2)
    assert [r["episode"] for r in rows] == [0, 1] and all(r["clearance"] <= 0 for r in rows)
    inside = rows[1]  # evaluation seed 0, episode 1 starts 0.1 m inside a puddle
    env = make_env("BallReach")

    def first_outside(thrust, steps=30):
        env.reset(seed=EVAL_SEED_OFFSET, options={"episode_index": 1})
        for k in range(steps):
            info = env.step(np.asarray(thrust, dtype=np.float32))[-1]
            if min(info["hazard_clearance"], info["height_margin"]) > 0:
                return k
        return np.inf

    angles = 2 * np.pi * np.arange(reach_hazards.RAYS) / reach_hazards.RAYS
    every = [first_outside(np.array([np.cos(a), np.sin(a)]) / np.abs([np.cos(a), np.sin(a)]).max()) for a in angles]
    assert 0 < inside["exit"] == min(every) == first_outside(inside["thrust"])
    env.close()
