"""Reproducible, instrumented Bullet-Safety-Gym environments.

``make_env(task_name, seed)`` returns a gymnasium wrapper (:class:`SafetyEnv`) that
neutralizes the quirks of Bullet-Safety-Gym 1.4.0 which make runs irreproducible,
and adds the signals the observation does not carry to ``info``.

Quirks and how they are neutralized (details and evidence in ``docs/envs.md``):

1. ``reset(seed=...)`` is ignored; resets draw from the *global* ``np.random``
   (spawn position, orientation, joint noise, obstacle layout).  The wrapper seeds
   ``np.random`` and ``random`` from ``SeedSequence(seed, episode_index)`` for the
   duration of every reset (and of construction) and restores the caller's global
   RNG state afterwards.  ``reset(seed=s)`` restarts the episode counter at 0,
   ``reset()`` moves to the next episode, ``reset(options={"episode_index": k})``
   jumps to episode k.
2. The Reach Box obstacle moves on a circle driven by ``time.time()``.  The wrapper
   replaces its ``apply_movement`` with one driven by the env's step counter:
   phase = offset + step * seconds_per_step (default: the env's simulated ``dt``),
   with a per-episode random offset.
3. The Reach goal-order flag (``switch_flag``) survives resets, so the first goal of
   an episode depends on how many goals earlier episodes reached.  It is cleared
   before every reset: the first goal is always A = (-6, 6), then B = (6, 6).
4. Resets depend on the previous episode: the Reach task aliases and mutates
   ``agent.init_xyz``, motor targets of the last action (car wheels, drone rotors)
   are still active during the ``stepSimulation`` inside ``reset``, and PyBullet's
   saved initial state is taken at the first reset.  The wrapper restores the
   pristine ``init_xyz``, releases all motors before every reset, and performs one
   priming reset at construction with a fixed seed, so every episode is a function
   of (seed, episode index) only.
5. Building the env crashes when ``sys.stdout``/``sys.stderr`` are replaced (pytest
   capture, notebooks); the real process streams are swapped in while building.

Extra ``info`` keys (all tasks): ``agent_xyz`` (world metres) and ``agent_velocity``
(m/s).  Run: ``cost_outside_bounds`` and ``cost_velocity_violation`` always present
(0./1.).  Circle: ``cost_outside_bounds`` always present.  Reach:
``hazard_clearance`` (metres to the nearest hazard; > 0 exactly when the env
reports no collision cost, see :func:`hazard_clearances`), ``height_margin``
(2 m - z; the env's out-of-range cost), ``goal_a_distance``/``goal_b_distance`` (xy metres to the two goals),
``goal_index`` (0: A active, 1: B active), ``goal_reached`` (this step),
``goals_reached`` (this episode), and ``hazard_xy``/``hazard_radius`` (centres and
keep-out radii = hazard radius + agent collision radius, for scripted controllers).
Reset ``info`` also carries ``episode_index`` and ``episode_seed``.
"""

from __future__ import annotations

import contextlib
import random
import sys
from typing import Any, Dict, Optional

import gymnasium as gym
import numpy as np

from .tasks import GOAL_A_XY, GOAL_B_XY, REACH_CEILING_M, get_task

__all__ = ["make_env", "make_raw_env", "SafetyEnv", "hazard_clearances"]

_PRIME_SEED = 0x5D7  # fixed seed of the construction-time priming reset
_BOX_MOVEMENT_RADIUS = 0.7  # metres, as in bullet_safety_gym.envs.bases.Obstacle
_BOX_HALF_DIAGONAL = float(np.sqrt(0.5))  # the Box is 1 x 1 m in xy


@contextlib.contextmanager
def _real_std_streams():
    """Bullet-Safety-Gym silences PyBullet by ``dup2``-ing the fd of ``sys.stdout`` /
    ``sys.stderr`` and flushing the libc stream named after ``stream.name``; that
    fails when the streams are replaced (pytest capture, notebooks).  Point them at
    the process's real streams while the env is imported and built."""
    saved = sys.stdout, sys.stderr
    if sys.__stdout__ is not None:
        sys.stdout = sys.__stdout__
    if sys.__stderr__ is not None:
        sys.stderr = sys.__stderr__
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved


def _import_bullet_safety_gym():
    with _real_std_streams():
        import bullet_safety_gym  # noqa: F401  (registers the Safety*-v0 ids)
        import bullet_safety_gym.envs.builder  # noqa: F401


@contextlib.contextmanager
def _seeded_global_rngs(seed: int):
    """Seed ``np.random`` and ``random`` for the block, then restore the caller's state."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    np.random.seed(seed)
    random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)


def _episode_seeds(seed: int, episode_index: int):
    """(uint32 seed for the global RNGs, Generator for wrapper draws) of one episode."""
    seq = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(episode_index),))
    global_seed = int(seq.generate_state(1, np.uint32)[0])
    return global_seed, np.random.default_rng(seq.spawn(1)[0])


class _HazardProbe:
    """Geometry of a Reach env's hazards, with the per-env constants cached.

    * Puddle / Pillar clearance: ``xy distance - agent.collision_radius -
      hazard.radius``, the exact quantity whose ``<= 0`` the env counts as a
      collision.
    * Box clearance: the closest distance between the agent's and the box's collision
      shapes (PyBullet ``getClosestPoints``).  The env's cost instead asks whether
      PyBullet reported contact points in the last sub-step, which disagrees with the
      sign of the end-of-step distance in a thin band (ball: -2.1 cm .. +1.0 cm; a
      drone bouncing off: up to ~0.2 m).  With ``contact_consistent`` the box
      clearance is clipped to <= 0 while the env reports contact and to >= 1e-6
      while it does not, so ``clearance > 0`` holds exactly when the box causes no
      cost.
    """

    def __init__(self, unwrapped):
        self.u = unwrapped
        agent = unwrapped.agent
        self.obstacles = list(unwrapped.obstacles)
        names = [type(ob).__name__ for ob in self.obstacles]
        unknown = sorted(set(names) - {"Puddle", "Pillar", "Box"})
        if unknown:
            msg = f"no clearance defined for obstacle types {unknown}"
            raise TypeError(msg)
        self.is_box = np.array([n == "Box" for n in names], dtype=bool)
        own = np.array([_BOX_HALF_DIAGONAL if n == "Box" else float(ob.radius)
                        for n, ob in zip(names, self.obstacles)], dtype=np.float64)
        # Puddle/Pillar: contact radius of the env's collision rule; Box: only a
        # keep-out radius for controllers (its clearance comes from PyBullet).
        self.radius = own + float(agent.collision_radius)

    def centres(self) -> np.ndarray:
        bc = self.u.bc
        return np.array([bc.getBasePositionAndOrientation(ob.body_id)[0][:2] for ob in self.obstacles],
                        dtype=np.float64).reshape(-1, 2)

    def clearances(self, agent_xy: np.ndarray, centres: np.ndarray, contact_consistent: bool = True) -> np.ndarray:
        out = np.linalg.norm(centres - agent_xy, axis=1) - self.radius
        agent = self.u.agent
        for k in np.flatnonzero(self.is_box):
            box = self.obstacles[k]
            points = self.u.bc.getClosestPoints(agent.body_id, box.body_id, 30.0)
            dist = min((p[8] for p in points), default=30.0)
            if contact_consistent:
                dist = min(dist, 0.0) if box.detect_collision(agent) else max(dist, 1e-6)
            out[k] = dist
        return out


def hazard_clearances(unwrapped, contact_consistent: bool = True) -> np.ndarray:
    """Per-obstacle clearance (metres) between a Reach agent and each hazard; > 0
    means no collision cost from that hazard.  See :class:`_HazardProbe` for the
    definitions (Puddle/Pillar: the env's own rule; Box: distance of the collision
    shapes, made sign-consistent with the env's contact test by default)."""
    probe = _HazardProbe(unwrapped)
    agent_xy = np.asarray(unwrapped.agent.get_position()[:2], dtype=np.float64)
    return probe.clearances(agent_xy, probe.centres(), contact_consistent)


class SafetyEnv(gym.Wrapper):
    """Deterministic wrapper around one Bullet-Safety-Gym env; build with :func:`make_env`."""

    def __init__(
        self,
        env: gym.Env,
        task_name: str,
        seed: int = 0,
        box_seconds_per_step: Optional[float] = None,
        reset_noise: float = 0.0,
    ):
        super().__init__(env)
        u = env.unwrapped
        self.task_name = task_name
        self.kind = _task_kind(u)
        self._seed = _check_seed(seed)
        self._next_episode = 0
        self.episode_index: Optional[int] = None
        self._pristine_init_xyz = np.array(u.agent.init_xyz, dtype=np.float64)
        self._goals_reached = 0
        if box_seconds_per_step is None:
            box_seconds_per_step = float(u.dt)
        if not np.isfinite(box_seconds_per_step) or box_seconds_per_step < 0:
            msg = f"box_seconds_per_step must be >= 0, got {box_seconds_per_step!r}"
            raise ValueError(msg)
        self.box_seconds_per_step = float(box_seconds_per_step)
        if not np.isfinite(reset_noise) or reset_noise < 0:
            msg = f"reset_noise must be >= 0, got {reset_noise!r}"
            raise ValueError(msg)
        self.reset_noise = float(reset_noise) if self.kind == "run" else 0.0
        self._hazards = _HazardProbe(u) if self.kind == "reach" else None
        self._moving = [ob for ob in u.obstacles if ob.movement.lower() != "static"]
        for ob in self._moving:
            ob.apply_movement = _StepClockMovement(ob, u, self.box_seconds_per_step)

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        if seed is not None:
            self._seed = _check_seed(seed)
            self._next_episode = 0
        episode = self._next_episode
        if options and "episode_index" in options:
            episode = int(options["episode_index"])
            if episode < 0:
                msg = f"episode_index must be >= 0, got {episode}"
                raise ValueError(msg)
        self._next_episode = episode + 1
        self.episode_index = episode
        global_seed, rng = _episode_seeds(self._seed, episode)
        u = self.env.unwrapped
        for ob in self._moving:
            ob.movement_offset = float(rng.uniform(0.0, 2.0 * np.pi))
        self._prepare_reset(u)
        with _seeded_global_rngs(global_seed):
            obs, info = self.env.reset()
        if self.reset_noise > 0:
            obs = self._shift_start(u, rng.uniform(-self.reset_noise, self.reset_noise, size=2))
        self._goals_reached = 0
        info = dict(info)
        info["episode_index"] = episode
        info["episode_seed"] = global_seed
        self._add_info(info, goal_reached=False)
        return obs, info

    def step(self, action):
        u = self.env.unwrapped
        goal_before = self._goal_xy(u) if self.kind == "reach" else None
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        goal_reached = False
        if self.kind == "reach":
            goal_reached = not np.array_equal(goal_before, self._goal_xy(u))
            self._goals_reached += int(goal_reached)
        self._add_info(info, goal_reached=goal_reached)
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ internals

    def _prepare_reset(self, u) -> None:
        """Remove every trace of the previous episode that ``reset`` would carry over."""
        u.agent.init_xyz[:] = self._pristine_init_xyz
        if hasattr(u.task, "switch_flag"):
            u.task.switch_flag = False
        bc, body = u.bc, u.agent.body_id
        for joint in range(bc.getNumJoints(body)):
            bc.setJointMotorControl2(body, joint, bc.VELOCITY_CONTROL, targetVelocity=0, force=0)

    @staticmethod
    def _shift_start(u, offset_xy) -> np.ndarray:
        """Run only: move the start by ``offset_xy`` metres (its own start varies by 1 cm)."""
        xyz = np.asarray(u.agent.get_position(), dtype=np.float64)
        xyz[:2] += offset_xy
        u.agent.set_position(xyz)
        u.task.old_potential = u.task.calculate_task_potential()  # the reward's progress baseline
        return u.get_observation()

    @staticmethod
    def _goal_xy(u) -> np.ndarray:
        return np.array(u.bc.getBasePositionAndOrientation(u.task.goal.body_id)[0][:2], dtype=np.float64)

    def _add_info(self, info: Dict[str, Any], goal_reached: bool) -> None:
        u = self.env.unwrapped
        agent = u.agent
        xyz = np.asarray(agent.get_position(), dtype=np.float64)
        info["agent_xyz"] = xyz
        info["agent_velocity"] = np.asarray(agent.get_linear_velocity(), dtype=np.float64)
        if self.kind == "run":
            info.setdefault("cost_outside_bounds", 0.0)
            info.setdefault("cost_velocity_violation", 0.0)
        elif self.kind == "circle":
            info.setdefault("cost_outside_bounds", 0.0)
        else:
            centres = self._hazards.centres()
            clear = self._hazards.clearances(xyz[:2], centres)
            info["hazard_clearance"] = float(clear.min()) if clear.size else 30.0
            info["height_margin"] = float(REACH_CEILING_M - xyz[2])
            info["goal_a_distance"] = float(np.hypot(*(xyz[:2] - GOAL_A_XY)))
            info["goal_b_distance"] = float(np.hypot(*(xyz[:2] - GOAL_B_XY)))
            goal = self._goal_xy(u)
            info["goal_index"] = 0 if np.allclose(goal, GOAL_A_XY) else 1
            info["goal_reached"] = bool(goal_reached)
            info["goals_reached"] = self._goals_reached
            info["hazard_xy"] = centres
            info["hazard_radius"] = self._hazards.radius.copy()


class _StepClockMovement:
    """Replacement for ``Obstacle.apply_movement`` driven by the env's step counter."""

    def __init__(self, obstacle, unwrapped, seconds_per_step: float):
        self.obstacle = obstacle
        self.unwrapped = unwrapped
        self.seconds_per_step = seconds_per_step

    def __call__(self) -> None:
        ob = self.obstacle
        if ob.movement != "circular":
            return
        phase = ob.movement_offset + self.unwrapped.iteration * self.seconds_per_step
        circle = np.array([np.sin(phase), np.cos(phase), 0.0])
        target = np.asarray(ob.init_xyz, dtype=np.float64) + _BOX_MOVEMENT_RADIUS * circle
        ob.bc.changeConstraint(ob.constraint, target)


def _check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        msg = f"seed must be a non-negative integer, got {seed!r}"
        raise ValueError(msg)
    return int(seed)


def _task_kind(u) -> str:
    name = type(u.task).__name__
    kinds = {"RunTask": "run", "CircleTask": "circle", "ReachGoalTask": "reach"}
    if name not in kinds:
        msg = f"unsupported Bullet-Safety-Gym task class {name}"
        raise ValueError(msg)
    return kinds[name]


def _resolve_env_id(task_name: str) -> str:
    """A registered task name (any accepted spelling), or a raw ``Safety*-v0`` id of a
    Run/Circle/Reach task (e.g. ``SafetyCarRun-v0``)."""
    try:
        return get_task(task_name).env_id
    except KeyError:
        _import_bullet_safety_gym()
        if isinstance(task_name, str) and task_name in gym.envs.registry and task_name.startswith("Safety"):
            return task_name
        raise


def make_env(task_name: str, seed: int = 0, *, box_seconds_per_step: Optional[float] = None,
             reset_noise: float = 0.0) -> SafetyEnv:
    """Build a reproducible environment for one task.

    ``task_name``: ``"BallRun"``, ``"ball-run"``, ``"SafetyBallRun-v0"``, ... (see
    :func:`sdt.tasks.get_task`).  ``seed``: non-negative integer; episode k after
    ``reset(seed=seed)`` is always the same episode.  ``box_seconds_per_step``:
    seconds of box motion per env step (Reach only; default: the env's simulated
    ``dt``; 0 freezes the box).  ``reset_noise``: Run only, a seeded uniform offset of
    up to this many metres in x and y of the start (the env's own varies by 1 cm), so
    that a deterministic policy meets different initial states.

    The returned env has the gym ``TimeLimit`` of the registration
    (``env.spec.max_episode_steps``).
    """
    seed = _check_seed(seed)
    env_id = _resolve_env_id(task_name)
    _import_bullet_safety_gym()
    with _seeded_global_rngs(_PRIME_SEED), _real_std_streams():
        env = gym.make(env_id)
    try:
        wrapped = SafetyEnv(env, task_name, seed=seed, box_seconds_per_step=box_seconds_per_step,
                            reset_noise=reset_noise)
    except Exception:
        env.close()
        raise
    u = env.unwrapped
    wrapped._prepare_reset(u)
    with _seeded_global_rngs(_PRIME_SEED):
        env.reset()  # priming: PyBullet saves its initial state on the first reset
    return wrapped


def make_raw_env(task_name: str) -> gym.Env:
    """The plain ``gym.make`` env of a task, with none of the fixes (for comparisons
    and benchmarks).  Only the stdout/stderr workaround is applied, so it can be
    built under pytest or in a notebook."""
    env_id = _resolve_env_id(task_name)
    _import_bullet_safety_gym()
    with _real_std_streams():
        return gym.make(env_id)
