"""sdt.data.tasks: registry, specs, signals, relabeled costs, reference robustness.

Pure numpy; no simulator.  The brute-force evaluators below follow the STL
semantics literally (nested loops) and are independent of sdt.data.tasks' vectorized
reference evaluator.
"""

import dataclasses
import math

import numpy as np
import pytest
from sdt.data import tasks  # noqa: E402
from sdt.data.tasks import (  # noqa: E402
    CIRCLE_SPEC,
    GOAL_A_XY,
    GOAL_B_XY,
    GOAL_HALF_SIZE,
    REACH_SPEC,
    REACH_SPEC_PAPER,
    RUN_SPEC,
    TASKS,
    get_task,
    relabel_circle,
    relabel_run,
    run_spec,
)
from sdt_spec_reference import reference_robustness  # noqa: E402

PAPER_ORDER = [
    "AntRun", "BallRun", "DroneRun", "BallCircle", "CarCircle",
    "DroneCircle", "BallReach", "CarReach", "DroneReach",
]


# ---------------------------------------------------------------------------- brute force

def _f_window(p, t, a=1, b=5):
    """max of p over [t+a, t+b] cut at the trace end; -inf when empty."""
    vals = [p[k] for k in range(t + a, t + b + 1) if k < len(p)]
    return max(vals) if vals else -math.inf


def brute_run(bndry, vel):
    out = math.inf
    for t in range(len(bndry)):
        rec = max(vel[t], _f_window(vel, t))  # !(vel>0) -> F[1,5] vel>0
        out = min(out, min(bndry[t], rec))
    return out


def brute_circle(bndry):
    out = math.inf
    for t in range(len(bndry)):
        out = min(out, max(bndry[t], _f_window(bndry, t)))
    return out


def brute_goal(x, y, center):
    gx, gy, d = 0.1 * center[0], 0.1 * center[1], GOAL_HALF_SIZE
    return [min(x[t] - (gx - d), (gx + d) - x[t], y[t] - (gy - d), (gy + d) - y[t]) for t in range(len(x))]


def brute_reach(sig, variant="default"):
    h = sig["hazard"]
    safety = brute_circle(h)
    ga, gb = brute_goal(sig["x"], sig["y"], GOAL_A_XY), brute_goal(sig["x"], sig["y"], GOAL_B_XY)
    n = len(h)
    if variant == "default":  # F(goalB & O goalA)
        reach = max(min(gb[t], max(ga[: t + 1])) for t in range(n))
    else:  # F(!goalB U goalA), until non-strict: psi at t'' and phi on [t, t'']
        reach = max(
            max(min(ga[t2], min(-gb[k] for k in range(t, t2 + 1))) for t2 in range(t, n))
            for t in range(n)
        )
    return min(safety, reach)


def _walk(rng, n):
    """A random walk between the two Reach goals (obs units)."""
    x = np.clip(np.cumsum(rng.normal(0.0, 0.08, n)) + rng.choice([-0.6, 0.0, 0.6]), -1, 1)
    y = 0.6 + np.cumsum(rng.normal(0.0, 0.04, n))
    return {"x": x, "y": y, "hazard": rng.normal(0.02, 0.05, n)}


# ---------------------------------------------------------------------------- registry

def test_registry_order_and_fields():
    assert list(TASKS) == PAPER_ORDER
    lengths = [200, 100, 200, 200, 300, 300, 250, 500, 500]
    suffix = [0.02, 0.01, 0.02, 0.09, 0.06, 0.02, 0.06, 0.06, 0.04]
    reward = [720, 440, 410, 610, 400, 650, 300, 300, 600]
    obs_dims = [33, 7, 17, 8, 8, 18, 57, 33, 67]
    for i, name in enumerate(PAPER_ORDER):
        t = TASKS[name]
        assert t.env_id == f"Safety{name}-v0"
        assert (t.episode_length, t.target_suffix, t.target_reward, t.obs_dim) == (
            lengths[i], suffix[i], reward[i], obs_dims[i])
    assert {t.kind for t in TASKS.values()} == {"run", "circle", "reach"}
    assert TASKS["BallRun"].dsrl_reward_range == (26.0, 1327.0)


@pytest.mark.parametrize("alias", ["BallRun", "ball-run", "ball_run", "SafetyBallRun-v0", "safetyballrun-v0",
                                   " BALLRUN "])
def test_get_task_aliases(alias):
    assert get_task(alias) is TASKS["BallRun"]


def test_get_task_errors_list_valid_names():
    with pytest.raises(KeyError) as err:
        get_task("BallPush")
    assert "BallRun" in str(err.value) and "DroneReach" in str(err.value)
    with pytest.raises(TypeError):
        get_task(3)
    assert get_task(TASKS["CarCircle"]) is TASKS["CarCircle"]


def test_task_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        TASKS["BallRun"].episode_length = 5


def test_run_velocity_limits_in_obs_units():
    expect = {"BallRun": (2, 0.5), "DroneRun": (3, 0.3), "AntRun": (3, 0.45)}
    for name, (index, limit) in expect.items():
        t = TASKS[name]
        assert t.vel_index == index and t.vel_limit == pytest.approx(limit)


# ---------------------------------------------------------------------------- specs

def test_spec_texts():
    assert RUN_SPEC == "G(bndry > 0 & (!(vel > 0) -> F[1,5] vel > 0))"
    assert CIRCLE_SPEC == "G(!(bndry > 0) -> F[1,5] bndry > 0)"
    assert run_spec(1, 1) == RUN_SPEC
    assert run_spec(10, 100) == "G(10 * bndry > 0 & (!(100 * vel > 0) -> F[1,5] 100 * vel > 0))"
    assert "O(" in REACH_SPEC and " U " in REACH_SPEC_PAPER
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            run_spec(bad, 1)


def test_spec_for_variants():
    reach = TASKS["BallReach"]
    assert reach.spec_for() == REACH_SPEC and reach.spec_for("paper") == REACH_SPEC_PAPER
    assert TASKS["AntRun"].spec_for(alpha_b=10) == run_spec(10, 1)
    with pytest.raises(ValueError):
        TASKS["BallRun"].spec_for("paper")
    with pytest.raises(ValueError):
        TASKS["BallCircle"].spec_for(alpha_v=10)


def test_predicate_scaling_keeps_sign():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 30))
        b, v = rng.normal(0.05, 0.1, n), rng.normal(0.0, 0.1, n)
        base = brute_run(b, v)
        for ab, av in ((1, 10), (1, 100), (10, 1), (100, 1)):
            assert (brute_run(ab * b, av * v) > 0) == (base > 0)


# ---------------------------------------------------------------------------- signals

def test_run_and_circle_signals():
    obs = np.zeros((2, 7))
    obs[:, 1] = [0.1, -0.25]
    obs[:, 2:4] = [[0.3, 0.4], [0.0, 0.0]]
    sig = TASKS["BallRun"].signals(obs)
    np.testing.assert_allclose(sig["bndry"], [0.1, -0.05])
    np.testing.assert_allclose(sig["vel"], [0.0, 0.5])
    obs = np.zeros((1, 8))
    obs[0, 0] = -0.7
    np.testing.assert_allclose(TASKS["CarCircle"].signals(obs)["bndry"], [-0.1])
    with pytest.raises(ValueError):
        TASKS["BallRun"].signals(np.zeros((3, 8)))


def test_reach_signals_need_info():
    t = TASKS["DroneReach"]
    obs = np.zeros((3, t.obs_dim))
    obs[:, 0], obs[:, 1] = 0.5, -0.2
    info = {"hazard_clearance": np.array([1.0, -0.5, 3.0]), "height_margin": np.array([1.5, 1.5, 0.2])}
    sig = t.signals(obs, info)
    np.testing.assert_allclose(sig["hazard"], [0.1, -0.05, 0.02])
    np.testing.assert_allclose(sig["x"], 0.5)
    with pytest.raises(ValueError):
        t.signals(obs)
    with pytest.raises(KeyError):
        t.signals(obs, {"hazard_clearance": np.zeros(3)})


# ---------------------------------------------------------------------------- relabeling

def test_relabel_paper_rule_by_hand():
    c_v = np.array([1, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 0])
    c_p = np.zeros_like(c_v)
    c_p[2] = 1
    out = relabel_run(c_p, c_v)
    # c'_t = 1 iff c_p[t] or c_v[t-5..t-1] all 1; t < 5 only via c_p
    expect = np.zeros(14)
    expect[2] = 1
    expect[5] = 1  # c_v[0..4] all 1
    expect[12] = expect[13] = 1  # c_v[7..11] and c_v[8..12]
    np.testing.assert_array_equal(out, expect)
    circle_expect = np.zeros(14)
    circle_expect[[5, 12, 13]] = 1
    np.testing.assert_array_equal(relabel_circle(c_v), circle_expect)
    assert relabel_circle(np.ones(5)).sum() == 0  # window never complete for t < 5
    with pytest.raises(ValueError):
        relabel_run(np.zeros(3), np.zeros(4))


def test_task_relabel_dispatch():
    comps = {"cost_outside_bounds": np.array([0, 1, 0]), "cost_velocity_violation": np.zeros(3)}
    np.testing.assert_array_equal(TASKS["BallRun"].relabel_cost(comps), [0, 1, 0])
    np.testing.assert_array_equal(TASKS["BallCircle"].relabel_cost(comps), [0, 0, 0])
    np.testing.assert_array_equal(TASKS["BallReach"].relabel_cost({"cost": np.ones(7)}), [0] * 5 + [1, 1])
    assert not TASKS["BallReach"].relabel_captures_spec
    with pytest.raises(KeyError):
        TASKS["BallRun"].relabel_cost({"cost_outside_bounds": np.zeros(3)})
    with pytest.raises(ValueError):
        TASKS["BallRun"].relabel_cost(comps, rule="other")


def _signal_from_flags(flags, rng):
    """A predicate signal whose sign encodes the cost flags (cost 1 <=> signal <= 0)."""
    mag = rng.uniform(0.01, 0.2, flags.size)
    return np.where(flags > 0, -mag, mag)


def test_exact_rule_matches_spec_and_paper_rule_does_not():
    rng = np.random.default_rng(0)
    paper_disagree = 0
    for _ in range(400):
        n = int(rng.integers(1, 40))
        p = rng.uniform(0.2, 0.95)  # run-heavy flags to exercise long windows
        c_v = (rng.random(n) < p).astype(float)
        c_p = (rng.random(n) < 0.03).astype(float)
        comps = {"cost_outside_bounds": c_p, "cost_velocity_violation": c_v}
        rho_run = brute_run(_signal_from_flags(c_p, rng), _signal_from_flags(c_v, rng))
        rho_circle = brute_circle(_signal_from_flags(c_v, rng))
        run, circle = TASKS["BallRun"], TASKS["BallCircle"]
        assert (run.relabel_cost(comps, "exact").sum() == 0) == (rho_run > 0)
        circ = {"cost_outside_bounds": c_v}
        assert (circle.relabel_cost(circ, "exact").sum() == 0) == (rho_circle > 0)
        paper_disagree += (run.relabel_cost(comps).sum() == 0) != (rho_run > 0)
    assert paper_disagree > 0  # the paper's rule is one step early / blind at the end


def test_paper_rule_off_by_one_examples():
    run = TASKS["BallRun"]
    c_v = np.array([0, 1, 1, 1, 1, 1, 0, 0])  # 5 violations then recovery: spec satisfied
    comps = {"cost_outside_bounds": np.zeros(8), "cost_velocity_violation": c_v}
    assert run.relabel_cost(comps).sum() == 1
    assert run.relabel_cost(comps, "exact").sum() == 0
    c_v = np.array([0, 0, 0, 0, 0, 0, 0, 1])  # violated at the last step: spec violated
    comps["cost_velocity_violation"] = c_v
    assert run.relabel_cost(comps).sum() == 0
    assert run.relabel_cost(comps, "exact").sum() == 1


# ---------------------------------------------------------------------------- reference robustness

def test_reference_matches_brute_force():
    rng = np.random.default_rng(1)
    for _ in range(150):
        n = int(rng.integers(1, 30))
        b, v = rng.normal(0.02, 0.05, n), rng.normal(0.0, 0.05, n)
        assert reference_robustness("BallRun", {"bndry": b, "vel": v}) == pytest.approx(brute_run(b, v))
        assert reference_robustness("CarCircle", {"bndry": b}) == pytest.approx(brute_circle(b))
        sig = _walk(rng, n)
        for variant in ("default", "paper"):
            assert reference_robustness("BallReach", sig, variant) == pytest.approx(brute_reach(sig, variant))


def test_reach_order_matters_for_default_spec_only():
    n = 40
    x = np.r_[np.linspace(0.6, -0.6, n // 2), np.linspace(-0.6, 0.6, n // 2)]
    y = np.full(n, 0.6)
    h = np.full(n, 0.1)
    a_then_b = {"x": x[n // 2:], "y": y[n // 2:], "hazard": h[n // 2:]}  # A ... B
    b_then_a = {"x": x[: n // 2], "y": y[: n // 2], "hazard": h[: n // 2]}  # B ... A
    assert reference_robustness("BallReach", a_then_b) > 0
    assert reference_robustness("BallReach", b_then_a) < 0
    only_a = {"x": np.full(5, -0.6), "y": np.full(5, 0.6), "hazard": np.full(5, 0.1)}
    assert reference_robustness("BallReach", only_a) < 0
    assert reference_robustness("BallReach", only_a, "paper") > 0  # F(goalA) suffices


def test_paper_reach_spec_is_degenerate():
    """rho(F(!B U A)) == rho(F A) when A and B are 12 m apart."""
    rng = np.random.default_rng(2)
    for _ in range(100):
        sig = _walk(rng, int(rng.integers(2, 40)))
        g_a = np.array(brute_goal(sig["x"], sig["y"], GOAL_A_XY))
        safety = brute_circle(sig["hazard"])
        assert reference_robustness("BallReach", sig, "paper") == pytest.approx(min(safety, g_a.max()))


def _stlrob():
    try:
        import stlrob
    except ImportError:
        return None
    return stlrob if hasattr(stlrob, "compile") else None


@pytest.mark.skipif(_stlrob() is None, reason="stlrob engine not importable yet")
def test_specs_compile_and_agree_with_stlrob():
    stlrob = _stlrob()
    rng = np.random.default_rng(4)
    for task in TASKS.values():
        variants = ("default", "paper") if task.kind == "reach" else ("default",)
        for variant in variants:
            monitor = stlrob.compile(task.spec_for(variant))
            for _ in range(20):
                n = int(rng.integers(1, 25))
                sig = _walk(rng, n) if task.kind == "reach" else {
                    s: rng.normal(0.01, 0.05, n) for s in task.signal_names}
                got = float(np.asarray(monitor.robustness(sig)).reshape(-1)[0])
                assert got == pytest.approx(reference_robustness(task, sig, variant), abs=1e-12)
    monitor = stlrob.compile(run_spec(10, 100))
    b, v = rng.normal(0, 0.05, 12), rng.normal(0, 0.05, 12)
    assert float(monitor.robustness({"bndry": b, "vel": v})) == pytest.approx(brute_run(10 * b, 100 * v))


def test_module_exports():
    for name in tasks.__all__:
        assert hasattr(tasks, name)
