"""The guard of the cautious scripted Reach controllers (sdt.data.behavior): the shortest way
out of overlapping hazards against a brute-force march, and the barrier's cap on the speed
towards a hazard."""

import numpy as np
import pytest
from sdt.data.behavior import GUARDED_REACH, _exit_direction, _guard_reach, _plan_reach, _state, make_controller
from sdt.data.tasks import get_task


def _exit_distance(pos, direction, centres, radii, step=1e-3, reach=3.0):
    """How far a straight line from ``pos`` along ``direction`` runs before it is outside
    every disc (brute force, fine steps)."""
    for s in np.arange(step, reach, step):
        if (np.linalg.norm(pos + s * direction - centres, axis=1) > radii).all():
            return s
    return np.inf


def test_exit_direction_is_the_shortest_of_its_rays():
    rng = np.random.default_rng(0)
    angles = 2 * np.pi * np.arange(16) / 16
    rays = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    for _ in range(40):
        centres = rng.uniform(-1.0, 1.0, (4, 2))
        radii = rng.uniform(0.4, 1.0, 4)
        pos = centres[0] + rng.uniform(-0.3, 0.3, 2)  # inside the first disc
        best = _exit_direction(pos, centres, radii)
        distances = [_exit_distance(pos, r, centres, radii) for r in rays]
        assert _exit_distance(pos, best, centres, radii) <= min(distances) + 0.05 + 1e-9  # the march's step


def test_exit_avoids_a_neighbouring_hazard():
    centres, radii = np.array([[0.0, 0.0], [1.2, 0.0]]), np.array([0.5, 0.8])
    pos = np.array([0.3, 0.0])  # straight away from the first disc's centre runs into the second
    straight_out = _exit_distance(pos, np.array([1.0, 0.0]), centres, radii)
    best = _exit_distance(pos, _exit_direction(pos, centres, radii), centres, radii)
    assert straight_out == pytest.approx(1.7, abs=1e-2) and best < 0.5


def test_guard_caps_the_speed_towards_a_hazard_and_keeps_the_rest():
    rng = np.random.default_rng(1)
    gain, buffer = 2.0, 0.15
    for _ in range(200):
        centre, radius = rng.uniform(-2, 2, 2), rng.uniform(0.3, 1.0)
        pos = centre + rng.uniform(radius + 0.01, radius + 2.0) * np.array([1.0, 0.0])
        v = rng.uniform(-3, 3, 2)
        out = _guard_reach(v, pos, {"hazard_xy": centre[None], "hazard_radius": np.array([radius])}, 4.0,
                           gain, buffer)
        inward = (centre - pos) / np.linalg.norm(centre - pos)
        cap = gain * max(np.linalg.norm(pos - centre) - radius - buffer, 0.0)
        assert out @ inward == pytest.approx(min(v @ inward, cap))
        side = np.array([-inward[1], inward[0]])
        assert out @ side == pytest.approx(v @ side)  # only the approach is changed
        if v @ inward <= cap:
            np.testing.assert_array_equal(out, v)  # slow enough: untouched


def test_guard_inside_leaves_at_top_speed_and_without_hazards_changes_nothing():
    info = {"hazard_xy": np.array([[0.0, 0.0]]), "hazard_radius": np.array([1.0])}
    out = _guard_reach(np.array([1.0, 0.0]), np.array([-0.2, 0.0]), info, 4.0)
    assert np.linalg.norm(out) == pytest.approx(4.0) and out[0] < 0
    v = np.array([0.3, -0.4])
    np.testing.assert_array_equal(_guard_reach(v, np.zeros(2), {}, 4.0), v)


def test_only_cautious_controllers_of_guarded_tasks_are_guarded():
    assert GUARDED_REACH == {"BallReach"}
    obs = np.zeros(get_task("BallReach").obs_dim)
    # the ball at the origin, inside a puddle centred just east of it; its goal lies east too
    obs[-2:] = [0.5, 0.0]
    info = {"hazard_xy": np.array([[0.2, 0.0]]), "hazard_radius": np.array([0.6])}
    cautious, reckless = make_controller("BallReach", 0.2), make_controller("BallReach", 1.0)
    assert cautious.knobs.margin > 0 >= reckless.knobs.margin
    assert cautious._mean_action(obs, info)[0] < 0  # flees west, away from the goal
    assert reckless._mean_action(obs, info)[0] > 0  # presses on east through the puddle
    # the same cautious ball with guard=False plays the potential field alone
    unguarded = make_controller("BallReach", 0.2, guard=False)
    pos, vel = _state("ball", obs)
    plain = _plan_reach(pos, 20.0 * obs[-2:], info, unguarded.knobs)
    np.testing.assert_array_equal(unguarded._mean_action(obs, info), unguarded._actuate(plain, vel, obs))
    np.testing.assert_array_equal(cautious._mean_action(obs, info),
                                  cautious._actuate(_guard_reach(plain, pos, info, 4.0), vel, obs))


def test_a_preset_can_switch_the_guard_for_every_episode():
    from sdt.data.collect import Preset, plan_episodes

    plans = plan_episodes("BallReach", Preset("p", episodes=20, knobs_fraction=0.5), seed=0)
    assert {p.guard for p in plans} == {None}  # the task's default
    plans = plan_episodes("BallReach", Preset("p", episodes=20, knobs_fraction=0.5, guard=False), seed=0)
    assert {p.guard for p in plans} == {False} and {p.family for p in plans} >= {"knobs", "scripted"}
