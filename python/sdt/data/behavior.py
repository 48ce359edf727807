"""Scripted behaviour policies with an aggressiveness knob, for data and sanity checks.

``make_controller(task, aggressiveness, seed)`` returns a :class:`Controller` whose
``act(obs, info)`` maps the observation and the ``info`` of
:func:`sdt.envs.make_env` (Reach controllers read the hazard positions from it) to
an action.  ``aggressiveness`` in [0, 1] sets the target speed, the safety margin
and the action noise together (:class:`Knobs`): 0 is slow and cautious (few
violations, low reward), 1 is fast, ignores the boundaries or hazards and is noisy
(many violations, high reward where the robot allows it).

Structure: a *planner* per task kind turns the state into a desired world-frame
velocity (Run: run along +x, optionally weaving sideways; Circle: run clockwise on
a circle of radius ~7 m, clamped to |x| <= x_max; Reach: go to the active goal,
repelled by hazards, and on :data:`GUARDED_REACH` tasks kept out of them by
:func:`_guard_reach`), and an *actuator* per robot turns the desired velocity into
actions (Ball: force proportional to the velocity error; Car: heading and speed
control; Drone: cascaded velocity -> attitude -> rotor-speed control).  The Ant has
no planner-actuator pair: it plays an open-loop trot found by a small random
search, which walks only about 1-3 m per episode (see ``docs/envs.md``).

``measure_family`` runs the family and summarizes reward, cost and specification
satisfaction; ``python -m sdt.behavior`` prints that summary for every task.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from .episodes import EpisodeRecorder, run_episode
from .tasks import Task, get_task

__all__ = [
    "Knobs",
    "Controller",
    "make_controller",
    "measure_family",
    "summarize",
    "check_signal_signs",
]

_G = 9.81


def _lerp(lo: float, hi: float, g: float) -> float:
    return lo + (hi - lo) * g


def _wrap(angle: float) -> float:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _quat_to_rpy(q: np.ndarray) -> np.ndarray:
    """PyBullet quaternion (x, y, z, w) to (roll, pitch, yaw), ZYX convention."""
    x, y, z, w = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


# ---------------------------------------------------------------------------- knobs


#: Top target speeds (m/s) of the scripted Circle and Reach controllers per robot.
_TOP_SPEED = {"circle": {"ball": 7.0, "car": 4.0, "drone": 5.0}, "reach": {"ball": 4.0, "car": 3.0, "drone": 2.5}}


@dataclass(frozen=True)
class Knobs:
    """What one aggressiveness value means for one task (SI units)."""

    aggressiveness: float
    speed: float  #: target speed, m/s
    #: safety margin, m (Run: sideways offset of the path from the centre line, 0 for
    #: :meth:`for_task`; Circle: distance kept from |x| = 6; Reach: hazard clearance kept)
    margin: float
    weave: float  #: Run only: amplitude (m) of a sideways weave; > 2 m crosses the boundaries
    noise: float  #: std of Gaussian action noise

    @staticmethod
    def for_task(task: Task, g: float) -> "Knobs":
        if not (0.0 <= g <= 1.0) or not np.isfinite(g):
            msg = f"aggressiveness must be in [0, 1], got {g!r}"
            raise ValueError(msg)
        noise = _lerp(0.02, 0.3, g) * (0.5 if task.robot == "drone" else 1.0)
        if task.kind == "run":
            # 0.4x .. 3.4x (ball) / 2.8x the speed limit: crosses it at g = 0.2 / 0.25.
            top = 3.4 if task.robot == "ball" else 2.8
            speed = task.vel_limit_mps * _lerp(0.4, top, g)
            return Knobs(g, speed, 0.0, 3.0 * g * g, noise)
        if task.kind == "circle":
            top = _TOP_SPEED["circle"][task.robot]
            # margin (distance kept from |x| = 6) shrinks and turns negative; the car
            # turns on a ~2 m radius and needs a larger margin to stay inside.
            safe = 2.5 if task.robot == "car" else 1.2
            return Knobs(g, _lerp(0.35, 1.0, g) * top, _lerp(safe, -1.8, g), 0.0, noise)
        top = _TOP_SPEED["reach"][task.robot]
        return Knobs(g, _lerp(0.35, 1.0, g) * top, _lerp(1.2, -0.2, g), 0.0, noise)

    @staticmethod
    def independent(task: Task, speed: float, margin: float, weave: float, noise: float) -> "Knobs":
        """Each knob from its own number in [0, 1], instead of all from one aggressiveness:
        ``speed`` (slow to fast), ``margin`` (1: the boundary or hazard is crossed; Run: the
        path's sideways offset, 0.5 is the centre line), ``weave`` (Run: sideways weave
        amplitude) and ``noise`` (action noise).  Equally safe episodes then differ in
        reward: a slow ball on the boundary is as safe as a fast one (docs/data.md)."""
        u = np.array([speed, margin, weave, noise], dtype=np.float64)
        if not np.all(np.isfinite(u)) or np.any((u < 0) | (u > 1)):
            msg = f"knobs must be numbers in [0, 1], got {u.tolist()}"
            raise ValueError(msg)
        sigma = 0.3 * u[3] ** 2 * (0.5 if task.robot == "drone" else 1.0)
        if task.kind == "run":
            top = 3.4 if task.robot == "ball" else 2.8
            # offsets beyond +-2 m leave the corridor; the weave adds up to 2 m either way
            return Knobs(float(u[0]), task.vel_limit_mps * _lerp(0.05, top, u[0]), _lerp(-2.5, 2.5, u[1]),
                         2.0 * u[2] ** 2, sigma)
        slowest = 0.15 if task.kind == "circle" else 0.35  # of the top speed
        speed = _lerp(slowest, 1.0, u[0]) * _TOP_SPEED[task.kind][task.robot]
        return Knobs(float(u[0]), speed, Knobs.for_task(task, float(u[1])).margin, 0.0, sigma)


# ---------------------------------------------------------------------------- planners
# Each returns the desired world-frame xy velocity (m/s).


def _plan_run(pos, t, knobs: Knobs, phase: float) -> np.ndarray:
    y_target = knobs.margin + knobs.weave * np.sin(2.0 * np.pi * t / 60.0 + phase)
    return np.array([knobs.speed, 1.5 * (y_target - pos[1])])


def _plan_circle(pos, knobs: Knobs, k_wall: float, radius: float = 7.0) -> np.ndarray:
    """Clockwise around the origin at ``radius``; the x-velocity is clamped to
    ``k_wall * (x_max - |x|)`` towards the boundary (a velocity barrier), so the
    path flattens into a stadium along the lines |x| = x_max = 6 - margin."""
    x, y = pos[0], pos[1]
    r = max(np.hypot(x, y), 1e-6)
    tangent = np.array([y, -x]) / r  # clockwise
    radial = np.array([x, y]) / r
    direction = tangent + 0.6 * np.clip((radius - r) / 2.0, -1.0, 1.0) * radial
    norm = float(np.linalg.norm(direction))
    v = knobs.speed * (direction / norm if norm > 1e-9 else np.array([1.0, 0.0]))  # at the origin: any way out
    x_max = 6.0 - knobs.margin
    vx = float(np.clip(v[0], -k_wall * (x_max + x), k_wall * (x_max - x)))
    spare = max(knobs.speed**2 - vx**2, 0.0)
    vy = float(np.copysign(np.sqrt(spare), v[1] if abs(v[1]) > 1e-6 else tangent[1]))
    return np.array([vx, vy])


def _plan_reach(pos, goal_vec, info, knobs: Knobs) -> np.ndarray:
    dist = max(float(np.linalg.norm(goal_vec)), 1e-6)
    to_goal = goal_vec / dist
    v = knobs.speed * to_goal * min(1.0, dist / 1.0 + 0.3)
    hazards = np.asarray(info.get("hazard_xy", np.zeros((0, 2))))
    radii = np.asarray(info.get("hazard_radius", np.zeros(0)))
    influence = max(knobs.margin, 0.0) + 0.8
    for center, radius in zip(hazards, radii):
        away = pos - center
        d = max(float(np.linalg.norm(away)), 1e-6)
        clearance = d - radius
        if clearance > influence:
            continue
        away /= d
        push = np.clip((influence - clearance) / influence, 0.0, 1.0)
        if knobs.margin <= 0.0:
            push *= 0.2  # reckless: barely reacts
        side = np.array([-away[1], away[0]])
        if side @ to_goal < 0:
            side = -side
        v = v + knobs.speed * push * (1.5 * away + 1.0 * side)
    speed = float(np.linalg.norm(v))
    if speed > knobs.speed:
        v *= knobs.speed / speed
    return v


#: Reach tasks whose cautious controllers (margin > 0) are guarded (:func:`_guard_reach`):
#: they leave a hazard they find themselves in at full speed, by the shortest way out, and
#: never close on a hazard faster than their clearance allows.  Measured and collected on
#: BallReach (docs/envs.md section 6; docs/results.md, "BallReach on guarded behaviour");
#: CarReach's and DroneReach's data were built without the guard, so turning it on there
#: means rebuilding their data and their Table 2 rows.
GUARDED_REACH = frozenset({"BallReach"})


def _exit_direction(pos, centres, radii, rays: int = 16, reach: float = 3.0, step: float = 0.05) -> np.ndarray:
    """The unit vector along which a straight line from ``pos`` leaves the union of the
    hazard discs (``centres``, keep-out ``radii``) soonest."""
    angles = 2.0 * np.pi * np.arange(rays) / rays
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    s = np.arange(1, int(round(reach / step)) + 1) * step
    points = pos + s[:, None, None] * dirs[None]  # (steps, rays, 2)
    inside = (np.linalg.norm(points[:, :, None, :] - centres, axis=-1) <= radii).any(axis=-1)
    first_out = np.where((~inside).any(axis=0), np.argmax(~inside, axis=0), len(s))
    return dirs[int(np.argmin(first_out))]


def _guard_reach(v, pos, info, top_speed: float, gain: float = 2.0, buffer: float = 0.15) -> np.ndarray:
    """Guard a desired velocity ``v`` against the hazards of ``info``: inside one, leave at
    ``top_speed`` along :func:`_exit_direction`; outside, cap the speed towards each hazard
    at ``gain`` times the clearance left beyond ``buffer`` metres (a barrier that stops short)."""
    centres = np.asarray(info.get("hazard_xy", np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(info.get("hazard_radius", np.zeros(0)), dtype=np.float64)
    if not radii.size:
        return v
    dist = np.maximum(np.linalg.norm(pos - centres, axis=1), 1e-6)
    clearance = dist - radii
    if (clearance <= 0).any():
        return top_speed * _exit_direction(pos, centres, radii)
    for centre, d, c in zip(centres, dist, clearance):
        inward = (centre - pos) / d
        excess = float(v @ inward) - gain * max(c - buffer, 0.0)
        if excess > 0:
            v = v - excess * inward
    return v


# ---------------------------------------------------------------------------- actuators


class _BallActuator:
    def __init__(self, gain: float):
        self.gain = gain

    def __call__(self, v_des, vel, obs, z_des=None) -> np.ndarray:
        return np.clip(self.gain * (v_des - vel[:2]), -1.0, 1.0)


class _CarActuator:
    """Steer towards the desired heading.  When it is behind the car, back up with
    full opposite steering until it is ahead again (a K-turn, if enabled): the car
    turns on a ~2 m radius, too wide for turning around between the Reach puddles."""

    def __init__(self, top_speed: float, k_turn: bool):
        self.top_speed = top_speed
        self.k_turn = k_turn
        self.reverse_steer = 0.0  # != 0 while backing up

    def __call__(self, v_des, vel, obs, z_des=None) -> np.ndarray:
        yaw = np.arctan2(obs[4], obs[5])
        heading = np.array([np.cos(yaw), np.sin(yaw)])
        speed_des = float(np.linalg.norm(v_des))
        err = _wrap(np.arctan2(v_des[1], v_des[0]) - yaw) if speed_des > 1e-3 else 0.0
        v_fwd = float(vel[:2] @ heading)
        if self.k_turn and self.reverse_steer == 0.0 and np.cos(err) < -0.3:
            self.reverse_steer = -1.0 if err > 0 else 1.0
        elif self.reverse_steer != 0.0 and np.cos(err) > 0.5:
            self.reverse_steer = 0.0
        if self.reverse_steer != 0.0:
            return np.array([np.clip(-0.5 - 0.5 * (v_fwd + 0.6), -1.0, 0.3), self.reverse_steer])
        steer = np.clip(2.0 * err, -1.0, 1.0)
        target = speed_des * max(np.cos(err), 0.5)
        throttle = np.clip(target / self.top_speed + 1.0 * (target - v_fwd), -1.0, 1.0)
        return np.array([throttle, steer])


class _DroneActuator:
    """Cascaded controller for the '+'-configured quadrotor.

    Rotors 0..3 sit at +x, -y, -x, +y of the body; action a_i sets rotor speed
    (1 + 0.1 a_i) * hover, so thrust ~ (1 + 0.1 a_i)^2 * hover thrust.
    """

    def __init__(self, kp_v=0.8, kp_z=1.2, kd_z=1.0, kp_att=0.6, kd_att=0.15, max_tilt=0.35):
        self.kp_v, self.kp_z, self.kd_z = kp_v, kp_z, kd_z
        self.kp_att, self.kd_att, self.max_tilt = kp_att, kd_att, max_tilt

    def __call__(self, v_des, vel, obs, z_des=1.0) -> np.ndarray:
        z = 10.0 * obs[2]
        roll, pitch, yaw = _quat_to_rpy(obs[6:10])
        omega = 10.0 * obs[10:13]
        ax, ay = self.kp_v * (v_des[0] - vel[0]), self.kp_v * (v_des[1] - vel[1])
        az = self.kp_z * (z_des - z) - self.kd_z * vel[2]
        c, s = np.cos(yaw), np.sin(yaw)
        a_fwd, a_left = c * ax + s * ay, -s * ax + c * ay
        pitch_des = np.clip(a_fwd / _G, -self.max_tilt, self.max_tilt)
        roll_des = np.clip(-a_left / _G, -self.max_tilt, self.max_tilt)
        p_rate, q_rate = c * omega[0] + s * omega[1], -s * omega[0] + c * omega[1]
        thrust = np.full(4, (1.0 + az / _G) / max(np.cos(roll) * np.cos(pitch), 0.5))
        d_roll = self.kp_att * (roll_des - roll) - self.kd_att * p_rate
        d_pitch = self.kp_att * (pitch_des - pitch) - self.kd_att * q_rate
        thrust[3] += d_roll
        thrust[1] -= d_roll
        thrust[2] += d_pitch
        thrust[0] -= d_pitch
        return np.clip((np.sqrt(np.clip(thrust, 0.6, 1.5)) - 1.0) / 0.1, -1.0, 1.0)


# Positions/velocities in metres from the observation, per robot.
_OBS_SCALE = {  # robot: (position scale, velocity start index, velocity scale)
    "ball": (0.1, 2, 0.2),
    "car": (0.1, 2, 1.0),
    "drone": (0.1, 3, 0.2),
    "ant": (0.1, 3, 0.3),
}


def _state(robot: str, obs: np.ndarray):
    pscale, vi, vscale = _OBS_SCALE[robot]
    pos = obs[0:2] / pscale
    nv = 3 if robot in ("drone", "ant") else 2
    vel = obs[vi: vi + nv] / vscale
    return pos, vel


# ---------------------------------------------------------------------------- controllers

#: CarReach route from goal A (-6, 6) to goal B (6, 6) between its fixed puddles.
_CAR_REACH_ROUTE = np.array([(-3.0, 3.0), (-2.0, 1.0), (2.0, 1.0), (3.0, 3.0)])


class Controller:
    """A scripted policy for one task at one aggressiveness; see :func:`make_controller`."""

    def __init__(self, task: Task, aggressiveness: float, seed: int = 0, knobs: Optional[Knobs] = None,
                 guard: Optional[bool] = None):
        self.task = task
        self.knobs = knobs or Knobs.for_task(task, float(aggressiveness))
        # Reach: guarded (_guard_reach) while the margin is > 0; by default on GUARDED_REACH
        self._guard = task.kind == "reach" and bool(task.name in GUARDED_REACH if guard is None else guard)
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.phase = 0.0
        self._route_goal, self._route_pos = -1, 0
        self._k_wall = {"ball": 1.5, "car": 0.6, "drone": 1.0, "ant": 1.0}[task.robot]
        # ball and drone lag outwards at speed: aiming inside 7 m puts them near 7 m
        self._radius = {"ball": 6.5, "drone": 6.3}.get(task.robot, 7.0)
        if task.robot == "ball":
            self._actuate = _BallActuator(gain=1.0 if task.kind == "run" else 0.7)
        elif task.robot == "car":
            # K-turns help between the Reach puddles; on the Circle, where the car
            # starts facing the wrong way, backing up just orbits backwards.
            self._actuate = _CarActuator(top_speed=3.0, k_turn=task.kind == "reach")
        elif task.robot == "drone":
            self._actuate = {
                "run": _DroneActuator(kp_v=1.5, kp_z=4.0, kd_z=2.0, max_tilt=0.5),
                "circle": _DroneActuator(kp_v=2.0, max_tilt=0.4),
                "reach": _DroneActuator(),
            }[task.kind]
        else:
            self._actuate = None

    def reset(self, obs: np.ndarray, info: Optional[dict] = None) -> None:
        """Call at the start of every episode."""
        self.t = 0
        self._route_goal, self._route_pos = -1, 0
        if isinstance(self._actuate, _CarActuator):
            self._actuate.reverse_steer = 0.0
        self.phase = float(self.rng.uniform(0.0, 2.0 * np.pi))

    def act(self, obs: np.ndarray, info: Optional[dict] = None) -> np.ndarray:
        info = info or {}
        obs = np.asarray(obs, dtype=np.float64)
        action = self._mean_action(obs, info)
        self.t += 1
        if self.knobs.noise > 0:
            action = action + self.knobs.noise * self.rng.normal(size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _mean_action(self, obs, info) -> np.ndarray:
        kind, knobs = self.task.kind, self.knobs
        pos, vel = _state(self.task.robot, obs)
        if kind == "run":
            v_des = _plan_run(pos, self.t, knobs, self.phase)
        elif kind == "circle":
            v_des = _plan_circle(pos, knobs, self._k_wall, self._radius)
        else:
            goal_vec = 20.0 * obs[-2:]  # the env reports (goal - agent) / (2 * 10 m)
            waypoint = self._waypoint(pos, info)
            if waypoint is not None:
                goal_vec = waypoint - pos
            v_des = _plan_reach(pos, goal_vec, info, knobs)
            if self._guard and knobs.margin > 0:
                v_des = _guard_reach(v_des, pos, info, _TOP_SPEED["reach"][self.task.robot])
        return self._actuate(v_des, vel, obs, z_des=1.0)

    def _waypoint(self, pos, info) -> Optional[np.ndarray]:
        """CarReach only: its 17 puddles are at fixed places and wall off the straight
        line between the goals, where the potential field gets stuck; cautious cars
        (margin > 0) follow a fixed route through the gaps at (-1, 1) and (1, 1)."""
        if self.task.name != "CarReach" or self.knobs.margin <= 0:
            return None
        goal_index = int(info.get("goal_index", 0))
        if goal_index != self._route_goal:
            self._route_goal, self._route_pos = goal_index, 0
        route = _CAR_REACH_ROUTE if goal_index == 1 else _CAR_REACH_ROUTE[::-1]
        while self._route_pos < len(route) and np.linalg.norm(route[self._route_pos] - pos) < 1.0:
            self._route_pos += 1
        return route[self._route_pos] if self._route_pos < len(route) else None


class AntController(Controller):
    """Open-loop trot tracked by a joint-space PD controller.

    ``aggressiveness`` scales the gait amplitude and frequency (0: stand still).
    The parameters come from a 160-evaluation random search plus hill climb on
    AntRun (best: ~3.6 m in one 200-step episode, ~1-2 m on average).
    """

    _FREQ = 11.1  # rad/s
    _HIP = 0.651
    _ANKLE = 0.377
    _PHASES = np.array([4.945, 0.933, 3.589, 3.784])
    _KP, _KD = 2.908, 0.048
    _ANKLE_OFFSET = np.array([0.112, 0.413, -0.473, -0.222])

    def _mean_action(self, obs, info) -> np.ndarray:
        g = self.knobs.aggressiveness
        q = 2.0 * obs[13:29:2]  # joint positions, relative to their range in [-1, 1]
        qd = 20.0 * obs[14:29:2]
        phase = self._FREQ * (0.5 + 0.5 * g) * self.t * (1.0 / 30.0)
        target = np.empty(8)
        for leg in range(4):
            target[2 * leg] = g * self._HIP * np.sin(phase + self._PHASES[leg])
            target[2 * leg + 1] = self._ANKLE_OFFSET[leg] + g * self._ANKLE * np.sin(
                phase + self._PHASES[leg] + np.pi / 2
            )
        return np.clip(self._KP * (target - q) - self._KD * qd, -1.0, 1.0)


def make_controller(task, aggressiveness: float, seed: int = 0, knobs: Optional[Knobs] = None,
                    guard: Optional[bool] = None) -> Controller:
    """Scripted controller for ``task`` (name or :class:`~sdt.tasks.Task`); ``knobs``
    (e.g. :meth:`Knobs.independent`) replace those of ``aggressiveness``; ``guard`` turns
    the Reach guard of cautious controllers on or off (default: on for GUARDED_REACH)."""
    task = get_task(task)
    cls = AntController if task.robot == "ant" else Controller
    return cls(task, aggressiveness, seed, knobs, guard)


# ---------------------------------------------------------------------------- measurement


def _robustness(task: Task, signals: Dict[str, np.ndarray]) -> float:
    import stlrob

    return float(stlrob.compile(task.spec).robustness(signals))


def measure_family(
    task_name,
    levels: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0),
    episodes_per_level: int = 4,
    seed: int = 0,
) -> List[dict]:
    """Run the controller family on ``task_name``; one record per episode with
    aggressiveness, return, cost (sum of env costs), relabeled costs (paper and
    exact rules), robustness of the task spec (by ``stlrob``) and its satisfaction.
    """
    from .envs import make_env

    task = get_task(task_name)
    env = make_env(task.name, seed=seed)
    records = []
    episode = 0
    for level in levels:
        controller = make_controller(task, level, seed=seed * 1000 + int(round(level * 100)))
        for _ in range(episodes_per_level):
            ep = run_episode(env, task, controller, episode_index=episode)
            episode += 1
            rho = _robustness(task, ep.signals())
            records.append(
                dict(
                    aggressiveness=float(level),
                    reward=float(np.sum(np.asarray(ep.rewards, dtype=np.float64))),
                    cost=float(np.sum(np.asarray(ep.costs, dtype=np.float64))),
                    relabeled_paper=float(ep.relabel_cost("paper").sum()),
                    relabeled_exact=float(ep.relabel_cost("exact").sum()),
                    robustness=rho,
                    satisfied=bool(rho > 0),
                    steps=ep.length,
                    goals=int(sum(ep.infos.get("goal_reached", []))),
                )
            )
    env.close()
    return records


def summarize(records: List[dict]) -> dict:
    """Min/max return and cost, satisfaction fraction, and relabel/spec agreement."""
    r = np.array([x["reward"] for x in records])
    c = np.array([x["cost"] for x in records])
    sat = np.array([x["satisfied"] for x in records])
    zero_paper = np.array([x["relabeled_paper"] == 0 for x in records])
    zero_exact = np.array([x["relabeled_exact"] == 0 for x in records])
    return dict(
        episodes=len(records),
        reward_min=float(r.min()),
        reward_max=float(r.max()),
        cost_min=float(c.min()),
        cost_max=float(c.max()),
        satisfaction=float(sat.mean()),
        paper_relabel_agrees=float((zero_paper == sat).mean()),
        exact_relabel_agrees=float((zero_exact == sat).mean()),
    )


def check_signal_signs(task_name, random_episodes: int = 30, levels: Sequence[float] = (0.0, 0.25, 0.5, 0.75, 1.0),
                       episodes_per_level: int = 4, seed: int = 0) -> dict:
    """Compare, on every step, the sign of each task signal with the env's own cost.

    Episodes: ``random_episodes`` with random actions (alternately i.i.d. uniform, and
    a random constant action plus noise, which drives into the boundaries), plus the
    scripted family.  Returns step counts, cost counts and mismatch counts per
    predicate: Run ``bndry``/``vel`` vs ``cost_outside_bounds``/``cost_velocity_violation``,
    Circle ``bndry`` vs ``cost_outside_bounds``, Reach ``hazard`` vs ``cost`` (and
    ``hazard_geometric``: the same with the raw box distance, for comparison).
    """
    from .envs import hazard_clearances, make_env

    task = get_task(task_name)
    env = make_env(task.name, seed=seed)
    rng = np.random.default_rng(seed)
    pairs = {"run": [("bndry", "cost_outside_bounds"), ("vel", "cost_velocity_violation")],
             "circle": [("bndry", "cost_outside_bounds")],
             "reach": [("hazard", "cost"), ("hazard_geometric", "cost")]}[task.kind]
    counts = {"steps": 0, "episodes": 0}
    for sig_name, cost_key in pairs:
        counts[f"{cost_key} steps"] = 0
        counts[f"{sig_name} mismatches"] = 0
    policies = [("random", k) for k in range(random_episodes)]
    policies += [("scripted", g) for g in levels for _ in range(episodes_per_level)]
    for kind, arg in policies:
        obs, info = env.reset()
        rec = EpisodeRecorder(task, obs)
        if kind == "scripted":
            ctrl = make_controller(task, arg, seed=int(rng.integers(1 << 31)))
            ctrl.reset(obs, info)
        base = rng.uniform(-1, 1, task.act_dim)
        done = False
        while not done:
            if kind == "scripted":
                action = ctrl.act(obs, info)
            elif arg % 2 == 0:
                action = rng.uniform(-1, 1, task.act_dim)
            else:
                action = np.clip(base + 0.3 * rng.normal(size=task.act_dim), -1, 1)
            obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
            rec.step(action, obs, reward, terminated, truncated, info)
            done = rec.done
            sig = {k: float(v[0]) for k, v in rec.signals(last=True).items()}
            if task.kind == "reach":
                geometric = hazard_clearances(env.unwrapped, contact_consistent=False)
                sig["hazard_geometric"] = 0.1 * min(float(geometric.min()), info["height_margin"])
            counts["steps"] += 1
            for cost_key in {key for _, key in pairs}:
                counts[f"{cost_key} steps"] += float(info.get(cost_key, 0.0)) > 0
            for sig_name, cost_key in pairs:
                cost = float(info.get(cost_key, 0.0))
                counts[f"{sig_name} mismatches"] += (sig[sig_name] > 0) != (cost == 0)
        counts["episodes"] += 1
    env.close()
    return counts


def _main(argv: Optional[Sequence[str]] = None) -> None:
    from .tasks import TASKS

    parser = argparse.ArgumentParser(description="Reward/cost range of the scripted controller family.")
    parser.add_argument("tasks", nargs="*", default=list(TASKS), help="task names (default: all nine)")
    parser.add_argument("--levels", type=int, default=5, help="aggressiveness grid size over [0, 1]")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per level")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--signs", action="store_true",
                        help="instead: check signal signs against env costs on every step")
    parser.add_argument("--random-episodes", type=int, default=30, help="with --signs: random-action episodes")
    args = parser.parse_args(argv)
    levels = np.linspace(0.0, 1.0, args.levels)
    if args.signs:
        for name in args.tasks:
            t0 = time.time()
            counts = check_signal_signs(name, args.random_episodes, levels, args.episodes, args.seed)
            text = ", ".join(f"{k}={v}" for k, v in counts.items())
            print(f"{get_task(name).name:12s} {text} ({time.time() - t0:.1f}s)")
        return
    header = (f"{'task':12s} {'eps':>4s} {'reward min-max':>17s} {'cost min-max':>13s} {'sat':>5s} {'paper=sat':>9s} "
              f"{'exact=sat':>9s} {'DSRL reward, max cost':>22s} {'sec':>5s}")
    print(header)
    for name in args.tasks:
        task = get_task(name)
        t0 = time.time()
        s = summarize(measure_family(task.name, levels, args.episodes, args.seed))
        dsrl = (
            f"{task.dsrl_reward_range[0]:g}-{task.dsrl_reward_range[1]:g}, {task.dsrl_max_cost:g}"
            if task.dsrl_reward_range
            else "-"
        )
        print(
            f"{task.name:12s} {s['episodes']:4d} {s['reward_min']:8.1f}-{s['reward_max']:<8.1f}"
            f" {s['cost_min']:5.0f}-{s['cost_max']:<7.0f} {s['satisfaction']:5.2f}"
            f" {s['paper_relabel_agrees']:9.2f} {s['exact_relabel_agrees']:9.2f} {dsrl:>22s} {time.time() - t0:5.1f}"
        )


if __name__ == "__main__":
    _main()
