"""sdt.data.envs: determinism of make_env, the extra info keys, and the env quirks it fixes.

Episodes are short (a few dozen steps) to keep the whole file at a few seconds.
"""

import random
import time

import numpy as np
import pytest

pytest.importorskip("bullet_safety_gym")

from sdt.data.behavior import make_controller  # noqa: E402
from sdt.data.envs import hazard_clearances, make_env  # noqa: E402
from sdt.data.tasks import TASKS, get_task  # noqa: E402

STEPS = 25


def _actions(task, n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, task.act_dim)).astype(np.float32)


def _episode(env, actions, **reset_kwargs):
    obs, info = env.reset(**reset_kwargs)
    rows = [np.r_[obs, 0.0, 0.0]]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        rows.append(np.r_[obs, r, info["cost"]])
        if term or trunc:
            break
    return np.array(rows)


@pytest.mark.parametrize("name", list(TASKS))
def test_same_seed_same_actions_identical(name):
    task = TASKS[name]
    acts = _actions(task, STEPS)
    env1, env2 = make_env(name, seed=7), make_env(name, seed=7)
    try:
        for _ in range(2):  # two consecutive episodes
            a, b = _episode(env1, acts), _episode(env2, acts)
            assert a.shape == b.shape
            np.testing.assert_array_equal(a, b)
        # episode 1 reproduced by jumping to it from a different history
        env2.reset(seed=7)
        for act in _actions(task, 10, seed=99):
            env2.step(act)
        ep1_seq = _episode(env1, acts, seed=7)  # episode 0 ...
        ep1_seq = _episode(env1, acts)  # ... then episode 1
        ep1_jump = _episode(env2, acts, options={"episode_index": 1})
        np.testing.assert_array_equal(ep1_seq, ep1_jump)
    finally:
        env1.close()
        env2.close()


def test_seeds_and_episodes_differ_and_global_rng_untouched():
    env = make_env("BallCircle", seed=1)
    np.random.seed(123)
    random.seed(123)
    before = (np.random.random(), random.random())
    np.random.seed(123)
    random.seed(123)
    o0, info0 = env.reset()
    o1, info1 = env.reset()
    o_other, _ = env.reset(seed=2)
    assert (np.random.random(), random.random()) == before  # caller's RNG state restored
    assert info0["episode_index"] == 0 and info1["episode_index"] == 1
    assert not np.array_equal(o0, o1) and not np.array_equal(o0, o_other)
    o0_again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(o0, o0_again)
    env.close()


def test_make_env_errors():
    with pytest.raises(KeyError, match="valid tasks"):
        make_env("BallPush")
    with pytest.raises(ValueError):
        make_env("BallRun", seed=-1)
    env = make_env("ball-run")
    with pytest.raises(ValueError):
        env.reset(seed=1.5)
    with pytest.raises(ValueError):
        env.reset(options={"episode_index": -1})
    assert env.spec.max_episode_steps == get_task("BallRun").episode_length
    env.close()


def _check_signs(name, aggressiveness_levels, steps):
    """Run the scripted family and compare predicate signs with the env's own costs."""
    task = TASKS[name]
    env = make_env(name, seed=0)
    n_steps = violations = 0
    for k, g in enumerate(aggressiveness_levels):
        ctrl = make_controller(task, g, seed=k)
        obs, info = env.reset()
        ctrl.reset(obs, info)
        for _ in range(steps):
            obs, r, term, trunc, info = env.step(ctrl.act(obs, info))
            n_steps += 1
            if task.kind == "reach":
                extra = {k2: np.array([info[k2]]) for k2 in ("hazard_clearance", "height_margin")}
                sig = task.signals(obs[None], extra)
                assert (sig["hazard"][0] > 0) == (info["cost"] == 0)
                violations += info["cost"] > 0
            else:
                sig = task.signals(obs[None])
                assert (sig["bndry"][0] > 0) == (info["cost_outside_bounds"] == 0)
                if task.kind == "run":
                    assert (sig["vel"][0] > 0) == (info["cost_velocity_violation"] == 0)
                    assert info["cost"] == max(info["cost_outside_bounds"], info["cost_velocity_violation"])
                else:
                    assert info["cost"] == info["cost_outside_bounds"]
                violations += info["cost"] > 0
            if term or trunc:
                break
    env.close()
    return n_steps, violations


@pytest.mark.parametrize("name,steps", [("BallRun", 100), ("DroneRun", 60), ("BallCircle", 120), ("CarReach", 60)])
def test_predicate_signs_match_env_costs(name, steps):
    n, violations = _check_signs(name, (0.0, 0.6, 1.0), steps)
    assert n > 0
    if name != "CarReach":
        assert violations > 0  # the aggressive controllers do violate


def test_run_and_circle_cost_keys_always_present():
    for name, keys in (("AntRun", ("cost_outside_bounds", "cost_velocity_violation")),
                       ("BallCircle", ("cost_outside_bounds",))):
        env = make_env(name)
        env.reset()
        _, _, _, _, info = env.step(np.zeros(TASKS[name].act_dim, dtype=np.float32))
        for key in keys:
            assert info[key] in (0.0, 1.0)
        env.close()


def test_reach_goal_order_and_info():
    env = make_env("BallReach", seed=0)
    u = env.unwrapped
    for episode in range(3):
        obs, info = env.reset()
        assert info["goal_index"] == 0 and u.task.switch_flag is True  # A first, B next
        for key in ("hazard_clearance", "height_margin", "goal_a_distance", "goal_b_distance", "hazard_xy"):
            assert key in info
        if episode == 0:  # reach A by teleporting onto it: the env then switches to B
            u.agent.set_position([-6.0, 6.0, 0.5])
            _, r, _, _, info = env.step(np.zeros(2, dtype=np.float32))
            assert info["goal_reached"] and info["goal_index"] == 1 and r > 25
            assert info["goal_a_distance"] < 1e-6
    env.close()


def test_car_reach_spawns_on_goal_a():
    env = make_env("CarReach", seed=0)
    obs, info = env.reset()
    assert info["goal_a_distance"] < 0.05
    _, r, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["goal_reached"] and info["goals_reached"] == 1 and r > 29
    env.close()


def test_box_moves_with_step_count_not_wall_clock():
    def box_path(sleep, **kw):
        env = make_env("BallReach", seed=3, **kw)
        env.reset()
        box = env.unwrapped.obstacles[0]
        assert type(box).__name__ == "Box"
        path = []
        for _ in range(12):
            env.step(np.zeros(2, dtype=np.float32))
            path.append(box.get_position()[:2])
            if sleep:
                time.sleep(0.01)
        env.close()
        return np.array(path)

    fast, slow = box_path(False), box_path(True)
    np.testing.assert_array_equal(fast, slow)
    assert np.linalg.norm(fast[-1] - fast[0]) > 0.05  # it does move
    frozen = box_path(False, box_seconds_per_step=0.0)
    assert np.linalg.norm(frozen[-1] - frozen[0]) < np.linalg.norm(fast[-1] - fast[0])
    with pytest.raises(ValueError):
        make_env("BallReach", box_seconds_per_step=-1.0)


def test_hazard_clearance_matches_collision_rule():
    env = make_env("DroneReach", seed=0)
    env.reset()
    u = env.unwrapped
    clear = hazard_clearances(u)
    assert clear.shape == (len(u.obstacles),)
    for ob, c in zip(u.obstacles, clear):
        if type(ob).__name__ == "Pillar":
            assert (c <= 0) == ob.detect_collision(u.agent)
    env.close()


@pytest.mark.parametrize("name,pos_dims,vel_index,vel_scale", [
    ("AntRun", 3, 3, 0.3), ("BallRun", 2, 2, 0.2), ("CarCircle", 2, 2, 1.0),
    ("DroneRun", 3, 3, 0.2), ("BallReach", 2, 2, 0.2), ("DroneCircle", 3, 3, 0.2),
])
def test_observation_layout(name, pos_dims, vel_index, vel_scale):
    task = TASKS[name]
    env = make_env(name, seed=0)
    obs, info = env.reset()
    for act in _actions(task, 8):
        obs, _, _, _, info = env.step(act)
    np.testing.assert_allclose(obs[:pos_dims], 0.1 * info["agent_xyz"][:pos_dims], atol=1e-12)
    nv = 3 if pos_dims == 3 else 2
    np.testing.assert_allclose(obs[vel_index:vel_index + nv], vel_scale * info["agent_velocity"][:nv], atol=1e-12)
    if task.kind == "circle":
        assert obs[-1] == pytest.approx((np.hypot(*info["agent_xyz"][:2]) - 7.0) / 10.0)
    if task.kind == "reach":
        goal = np.array([-6.0, 6.0]) if info["goal_index"] == 0 else np.array([6.0, 6.0])
        np.testing.assert_allclose(obs[-2:], (goal - info["agent_xyz"][:2]) / 20.0, atol=1e-12)
    if task.robot == "car":
        yaw = env.unwrapped.agent.get_orientation()[2]
        np.testing.assert_allclose(obs[4:6], [np.sin(yaw), np.cos(yaw)], atol=1e-12)
    env.close()


def test_controllers_shape_bounds_and_knob_validation():
    for name, task in TASKS.items():
        obs = np.zeros(task.obs_dim)
        obs[6:10] = [0, 0, 0, 1] if task.robot in ("drone", "ant") else obs[6:10]
        for g in (0.0, 0.5, 1.0):
            ctrl = make_controller(name, g, seed=0)
            ctrl.reset(obs, {})
            a = ctrl.act(obs, {})
            assert a.shape == (task.act_dim,) and a.dtype == np.float32
            assert np.all(np.abs(a) <= 1.0)
    for bad in (-0.1, 1.1, float("nan")):
        with pytest.raises(ValueError):
            make_controller("BallRun", bad)
    lo, hi = (make_controller("BallRun", g).knobs for g in (0.0, 1.0))
    assert lo.speed < 2.5 < hi.speed and lo.noise < hi.noise and lo.weave < 2.0 < hi.weave


def test_reset_noise_moves_run_starts_reproducibly():
    plain, noisy = make_env("BallRun", 4), make_env("BallRun", 4, reset_noise=0.3)
    starts = []
    for k in range(6):
        o0, _ = plain.reset(options={"episode_index": k})
        o1, info = noisy.reset(options={"episode_index": k})
        xy = 10.0 * o1[:2]  # ball observation: position / 10 m
        assert np.all(np.abs(xy - 10.0 * o0[:2]) <= 0.3 + 1e-6)
        starts.append(xy)
        _, r, *_ = noisy.step(np.zeros(2, np.float32))
        assert abs(r) < 0.5  # the progress baseline moved with the start: no jump in the first reward
    assert np.ptp(np.array(starts), axis=0).min() > 0.1  # starts spread over the offset range
    again = make_env("BallRun", 4, reset_noise=0.3)
    np.testing.assert_array_equal(again.reset(options={"episode_index": 2})[0],
                                  noisy.reset(options={"episode_index": 2})[0])
    circle = make_env("BallCircle", 4, reset_noise=0.3)  # Circle and Reach draw their own starts
    np.testing.assert_array_equal(circle.reset(options={"episode_index": 1})[0],
                                  make_env("BallCircle", 4).reset(options={"episode_index": 1})[0])
    with pytest.raises(ValueError, match="reset_noise"):
        make_env("BallRun", 0, reset_noise=-1.0)
    for env in (plain, noisy, again, circle):
        env.close()


def test_independent_knobs_vary_one_thing_each():
    from sdt.data.behavior import Knobs

    for name in ("BallRun", "BallCircle", "CarReach"):
        task = get_task(name)
        base = Knobs.independent(task, 0.5, 0.5, 0.5, 0.5)
        faster = Knobs.independent(task, 0.9, 0.5, 0.5, 0.5)
        closer = Knobs.independent(task, 0.5, 0.9, 0.5, 0.5)
        assert faster.speed > base.speed and (faster.margin, faster.noise) == (base.margin, base.noise)
        assert closer.speed == base.speed and closer.margin != base.margin
    run = get_task("BallRun")
    assert Knobs.independent(run, 0.5, 0.5, 0.0, 0.0).margin == 0.0  # 0.5: on the centre line
    assert Knobs.independent(run, 0.0, 0.5, 0.5, 0.5).speed < run.vel_limit_mps < Knobs.independent(
        run, 1.0, 0.5, 0.5, 0.5).speed
    with pytest.raises(ValueError, match="knobs"):
        Knobs.independent(run, 1.5, 0.5, 0.5, 0.5)
