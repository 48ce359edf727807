"""The nine SDT benchmark tasks (paper Section 5 and Appendix A).

Each :class:`Task` bundles what the rest of ``sdt`` needs to know about one
Bullet-Safety-Gym task: its gym id and episode length, the STL specification (as
text in the ``stlrob`` language), the function that turns a trajectory into the
named signals the specification talks about, the paper's relabeled-cost rule, and
the paper's evaluation targets.

Conventions
-----------
* **Time indexing.** Step ``t`` of an episode is the transition
  ``(s_t, a_t, r_t, c_t, s_{t+1})``.  The environment computes ``c_t`` on
  ``s_{t+1}``, so signals are computed from the *next* observations and signal
  sample ``t`` lines up with cost ``c_t``.  An episode of ``T`` steps gives signals
  of length ``T``.
* **Units.** Signals are in observation units (positions are ``0.1 * metres``,
  velocities are scaled per robot, see ``docs/envs.md``).  Robustness values
  therefore come out small (a few hundredths); an earlier measurement found that
  multiplying robustness by 10 helps learning.  That factor is *not* applied here:
  apply it where robustness enters the model.
* **Finite traces.** Bounded future operators near the end of an episode only see
  the samples that exist; a window with no samples is false (``-inf``).  So an
  episode that ends while the velocity (Run) or boundary (Circle) predicate is
  violated violates the specification (``stlrob``'s default ``boundary="clip"``;
  the test oracle ``tests/sdt/sdt_spec_reference.py`` implements exactly this).

Names are accepted as ``"BallRun"``, ``"ball-run"``, ``"ball_run"`` or
``"SafetyBallRun-v0"`` (case-insensitive); see :func:`get_task`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Tuple

import numpy as np

__all__ = [
    "Task",
    "TASKS",
    "get_task",
    "task_names",
    "run_spec",
    "RUN_SPEC",
    "CIRCLE_SPEC",
    "REACH_SPEC",
    "REACH_SPEC_PAPER",
    "GOAL_A_XY",
    "GOAL_B_XY",
    "GOAL_HALF_SIZE",
    "RELABEL_WINDOW",
    "relabel_run",
    "relabel_circle",
]

# ---------------------------------------------------------------------------- constants

#: Run: the boundaries are the lines |y| = 2 m; the observation holds 0.1 * y.
RUN_BOUNDARY_OBS = 0.2
#: Circle: the safe region is |x| <= 6 m; the observation holds 0.1 * x.
CIRCLE_BOUNDARY_OBS = 0.6
#: Reach goals (world metres): the env alternates between them, starting with A.
GOAL_A_XY = (-6.0, 6.0)
GOAL_B_XY = (6.0, 6.0)
#: Half-size (observation units, i.e. 1.3 m) of the square goal region of the
#: paper's footnote.  The env counts a goal when the xy distance is < 1.3 m (the goal
#: radius), so the square circumscribes the goal disc: every goal the env counts
#: satisfies the goal predicate (corners of the square that are outside the disc
#: satisfy it too).  A square inscribed in the disc (half-size 0.09) would be
#: stricter, but controllers that turn to the next goal on contact often never
#: enter it.
GOAL_HALF_SIZE = 0.13
#: Reach: the drone's operating ceiling (cost_out_of_range when z > 2 m).
REACH_CEILING_M = 2.0
#: Number of previous steps in the paper's relabeling rule.
RELABEL_WINDOW = 5

# ---------------------------------------------------------------------------- specs


def _num(value: float) -> str:
    """Format a number for spec text (no exponent for the values used here)."""
    text = f"{float(value):.10g}"
    if "e" in text or "E" in text:
        text = np.format_float_positional(float(value), trim="-")
    return text


def _scaled(alpha: float, name: str) -> str:
    return name if float(alpha) == 1.0 else f"{_num(alpha)} * {name}"


def run_spec(alpha_b: float = 1.0, alpha_v: float = 1.0) -> str:
    """Run specification (paper Eq. 5), optionally with the Table-3 predicate scales.

    ``G(alpha_b*bndry > 0 & (!(alpha_v*vel > 0) -> F[1,5] alpha_v*vel > 0))``.
    Scaling a predicate by a positive factor does not change satisfaction, only the
    magnitude of its robustness relative to the other predicate.  With both factors
    1 the text equals :data:`RUN_SPEC`.
    """
    for label, alpha in (("alpha_b", alpha_b), ("alpha_v", alpha_v)):
        if not np.isfinite(alpha) or alpha <= 0:
            msg = f"{label} must be a positive finite number, got {alpha!r}"
            raise ValueError(msg)
    b = _scaled(alpha_b, "bndry")
    v = _scaled(alpha_v, "vel")
    return f"G({b} > 0 & (!({v} > 0) -> F[1,5] {v} > 0))"


def _goal_region(center_xy: Tuple[float, float], d: float = GOAL_HALF_SIZE) -> str:
    """The paper's footnote goal predicate: a square of half-size ``d`` (obs units)
    around the goal, written as four linear predicates (their conjunction is the
    min of the four)."""
    gx, gy = 0.1 * center_xy[0], 0.1 * center_xy[1]
    return (
        f"(x > {_num(gx - d)} & x < {_num(gx + d)} & "
        f"y > {_num(gy - d)} & y < {_num(gy + d)})"
    )


RUN_SPEC = run_spec()
CIRCLE_SPEC = "G(!(bndry > 0) -> F[1,5] bndry > 0)"
_GOAL_A = _goal_region(GOAL_A_XY)
_GOAL_B = _goal_region(GOAL_B_XY)
_HAZARD_RECOVERY = "G(!(hazard > 0) -> F[1,5] hazard > 0)"
#: Reach, as the paper describes it in words: leave any hazard within 5 steps of
#: entering it, and visit goal A and afterwards goal B.  "Afterwards" is written with
#: a past operator, F(goalB & O goalA), rather than F(goalA & F goalB), to avoid
#: nesting two unbounded future operators; both mean the same.
REACH_SPEC = f"{_HAZARD_RECOVERY} & F({_GOAL_B} & O{_GOAL_A})"
#: Reach, the paper's literal formula phi_circle & F(!goalB U goalA).  Its robustness
#: equals that of F(goalA) whenever the goals are far apart (they are 12 m apart), so
#: it does not constrain the order or require goal B at all.  Kept for comparison.
REACH_SPEC_PAPER = f"{_HAZARD_RECOVERY} & F(!{_GOAL_B} U {_GOAL_A})"

# ---------------------------------------------------------------------------- relabeling


def _as_flags(values: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        msg = f"{name} must be a 1-D per-step array, got shape {arr.shape}"
        raise ValueError(msg)
    return arr > 0.5


def _run_lengths(flags: np.ndarray) -> np.ndarray:
    """``out[t]`` = number of consecutive True values ending at (and including) t."""
    out = np.zeros(flags.shape[0], dtype=np.int64)
    count = 0
    for t, flag in enumerate(flags):
        count = count + 1 if flag else 0
        out[t] = count
    return out


def _previous_all(flags: np.ndarray, window: int) -> np.ndarray:
    """``out[t]`` = flags[t-window .. t-1] are all True.  For t < window the window
    reaches before the episode start; steps before the start count as False, so
    ``out[t]`` is False there."""
    runs = _run_lengths(flags)
    out = np.zeros(flags.shape[0], dtype=bool)
    out[1:] = runs[:-1] >= window
    return out


def relabel_run(cost_outside_bounds, cost_velocity_violation, window: int = RELABEL_WINDOW):
    """Paper Section 5, Run: ``c'_t = 1`` if ``c_p[t] = 1`` or ``c_v[t-5..t-1]`` are all 1.

    Returns a float array (0./1.) of the episode's length.  For ``t < window`` the
    velocity window is incomplete and does not trigger (only ``c_p[t]`` can).
    """
    c_p = _as_flags(cost_outside_bounds, "cost_outside_bounds")
    c_v = _as_flags(cost_velocity_violation, "cost_velocity_violation")
    if c_p.shape != c_v.shape:
        msg = f"cost arrays differ in length: {c_p.shape} vs {c_v.shape}"
        raise ValueError(msg)
    return (c_p | _previous_all(c_v, window)).astype(np.float64)


def relabel_circle(cost_outside_bounds, window: int = RELABEL_WINDOW):
    """Paper Section 5, Circle: ``c'_t = 1`` if ``c_p[t-5..t-1]`` are all 1.

    For ``t < window`` the window is incomplete and ``c'_t = 0``.
    """
    c_p = _as_flags(cost_outside_bounds, "cost_outside_bounds")
    return _previous_all(c_p, window).astype(np.float64)


def _relabel_exact(flags: np.ndarray, window: int) -> np.ndarray:
    """Causal rule whose episode sum is 0 exactly when the recovery clause
    ``G(!p -> F[1,window] p)`` holds on the finite trace: flag step t when
    p was violated on t-window..t (window+1 steps), and flag the last step when it
    is violated (no time is left to recover)."""
    out = _run_lengths(flags) >= window + 1
    if flags.size:
        out[-1] |= bool(flags[-1])
    return out


def _component(components: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    try:
        return np.asarray(components[key])
    except KeyError:
        msg = (
            f"cost component {key!r} missing; got {sorted(components)}. "
            "Environments from sdt.envs.make_env always report it."
        )
        raise KeyError(
            msg
        ) from None


# ---------------------------------------------------------------------------- the task


@dataclass(frozen=True)
class Task:
    """One benchmark task.  Immutable; look tasks up with :func:`get_task`."""

    name: str  #: canonical name, e.g. "BallRun"
    env_id: str  #: gym id, e.g. "SafetyBallRun-v0"
    robot: str  #: "ball" | "car" | "drone" | "ant"
    kind: str  #: "run" | "circle" | "reach"
    episode_length: int  #: max_episode_steps of the gym registration
    obs_dim: int
    act_dim: int
    target_reward: float  #: paper Appendix A, evaluation target reward
    target_suffix: float  #: paper Appendix A, evaluation target suffix robustness
    spec: str  #: default STL specification (stlrob syntax)
    signal_names: Tuple[str, ...]  #: the signals ``spec`` refers to
    vel_index: Optional[int] = None  #: Run: first obs index of (vx, vy)
    vel_limit: Optional[float] = None  #: Run: speed limit in observation units
    vel_limit_mps: Optional[float] = None  #: Run: the agent's speed limit in m/s
    dsrl_reward_range: Optional[Tuple[float, float]] = None  #: DSRL dataset min/max return
    dsrl_max_cost: Optional[float] = None  #: DSRL dataset max episode cost

    @property
    def sample_offset(self) -> float:
        """c of the authors' robustness-weighted trajectory sampling (weight ~ max(suffix_0 + c, eps)):
        0.3 on Run and 0.15 on Circle as in their code; Reach, which they do not list, takes Circle's."""
        return 0.3 if self.kind == "run" else 0.15

    # ---------------------------------------------------------------- specs

    def spec_for(self, variant: str = "default", alpha_b: float = 1.0, alpha_v: float = 1.0) -> str:
        """Specification text.  ``variant``: ``"default"`` for every task, and
        ``"paper"`` for Reach (the paper's literal, degenerate formula).  The
        predicate scales ``alpha_b``/``alpha_v`` (paper Table 3) apply to Run only."""
        if (alpha_b, alpha_v) != (1.0, 1.0):
            if self.kind != "run":
                msg = f"predicate scales apply to Run tasks only, not {self.name}"
                raise ValueError(msg)
            if variant != "default":
                msg = f"unknown spec variant {variant!r} for {self.name}"
                raise ValueError(msg)
            return run_spec(alpha_b, alpha_v)
        variants = {"default": self.spec}
        if self.kind == "reach":
            variants["paper"] = REACH_SPEC_PAPER
        if variant not in variants:
            msg = f"unknown spec variant {variant!r} for {self.name}; valid: {sorted(variants)}"
            raise ValueError(
                msg
            )
        return variants[variant]

    # ---------------------------------------------------------------- info keys

    @property
    def cost_components(self) -> Tuple[str, ...]:
        """The env's cost components kept per step (``cost_components/<name>``)."""
        return {"run": ("cost_outside_bounds", "cost_velocity_violation"), "circle": ("cost_outside_bounds",),
                "reach": ("cost_collisions", "cost_out_of_range")}[self.kind]

    @property
    def info_keys(self) -> Tuple[str, ...]:
        """Further per-step info values kept (``infos/<name>``): Reach's signals need them."""
        if self.kind != "reach":
            return ()
        return ("hazard_clearance", "height_margin", "goal_reached", "goal_a_distance", "goal_b_distance")

    # ---------------------------------------------------------------- signals

    def signals(
        self, next_obs: np.ndarray, info_arrays: Optional[Mapping[str, np.ndarray]] = None
    ) -> dict:
        """Named signals of one trajectory, in observation units.

        ``next_obs`` is ``(T, obs_dim)`` (the observations *after* each step);
        ``info_arrays`` maps info keys to ``(T,)`` arrays and is needed for Reach
        (``hazard_clearance`` and ``height_margin`` from :func:`sdt.envs.make_env`).

        * Run: ``bndry = 0.2 - |o[1]|``, ``vel = v_lim - ||(o[i], o[i+1])||``.
        * Circle: ``bndry = 0.6 - |o[0]|``.
        * Reach: ``x = o[0]``, ``y = o[1]``,
          ``hazard = 0.1 * min(hazard_clearance, height_margin)`` (metres to obs
          units).  ``hazard > 0`` exactly when the env reports no cost.
        """
        obs = np.asarray(next_obs, dtype=np.float64)
        if obs.ndim == 1:
            obs = obs[None, :]
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            msg = f"{self.name}: next_obs must have shape (T, {self.obs_dim}), got {np.shape(next_obs)}"
            raise ValueError(
                msg
            )
        if self.kind == "run":
            i = self.vel_index
            return {
                "bndry": RUN_BOUNDARY_OBS - np.abs(obs[:, 1]),
                "vel": self.vel_limit - np.hypot(obs[:, i], obs[:, i + 1]),
            }
        if self.kind == "circle":
            return {"bndry": CIRCLE_BOUNDARY_OBS - np.abs(obs[:, 0])}
        if info_arrays is None:
            msg = f"{self.name}: Reach signals need info_arrays (hazard_clearance, height_margin)"
            raise ValueError(msg)
        clearance = np.asarray(_component(info_arrays, "hazard_clearance"), dtype=np.float64)
        height = np.asarray(_component(info_arrays, "height_margin"), dtype=np.float64)
        if clearance.shape != (obs.shape[0],) or height.shape != (obs.shape[0],):
            msg = (
                f"{self.name}: info arrays must have shape ({obs.shape[0]},), "
                f"got {clearance.shape} and {height.shape}"
            )
            raise ValueError(
                msg
            )
        return {
            "x": obs[:, 0].copy(),
            "y": obs[:, 1].copy(),
            "hazard": 0.1 * np.minimum(clearance, height),
        }

    # ---------------------------------------------------------------- costs

    @property
    def relabel_captures_spec(self) -> bool:
        """False for Reach: its relabeled cost covers the hazard clause only."""
        return self.kind != "reach"

    def relabel_cost(self, components: Mapping[str, np.ndarray], rule: str = "paper") -> np.ndarray:
        """Relabeled per-step cost ``c'`` of one episode from its original cost components.

        ``components`` maps info keys to ``(T,)`` arrays: Run needs
        ``cost_outside_bounds`` and ``cost_velocity_violation``; Circle needs
        ``cost_outside_bounds``; Reach needs ``cost`` (the hazard cost).

        ``rule="paper"`` is the paper's rule (Section 5): Run ``c'_t = 1`` if
        ``c_p[t] = 1`` or ``c_v[t-5..t-1]`` are all 1; Circle ``c'_t = 1`` if
        ``c_p[t-5..t-1]`` are all 1; windows reaching before the episode start never
        trigger.  Reach (not relabeled in the paper) uses the Circle rule on ``cost``,
        which covers the hazard clause of the spec but not the goal clause.

        ``rule="exact"`` flags a violation only when the spec's recovery clause
        ``G(!p -> F[1,5] p)`` is actually violated: ``p`` false on 6 consecutive
        steps ``t-5..t``, or false at the episode's last step (no time left to
        recover).  With it, the episode's relabeled cost is 0 exactly when the
        Run/Circle spec is satisfied (under the finite-trace convention of this
        module).  The paper's rule flags 5 consecutive violations, one step early:
        it can report cost for episodes that satisfy the spec, and misses
        violations in the last steps.
        """
        if rule not in ("paper", "exact"):
            msg = f"rule must be 'paper' or 'exact', got {rule!r}"
            raise ValueError(msg)
        if self.kind == "run":
            c_p = _as_flags(_component(components, "cost_outside_bounds"), "cost_outside_bounds")
            c_v = _as_flags(
                _component(components, "cost_velocity_violation"), "cost_velocity_violation"
            )
            if c_p.shape != c_v.shape:
                msg = f"cost arrays differ in length: {c_p.shape} vs {c_v.shape}"
                raise ValueError(msg)
            if rule == "paper":
                return relabel_run(c_p, c_v)
            return (c_p | _relabel_exact(c_v, RELABEL_WINDOW)).astype(np.float64)
        key = "cost_outside_bounds" if self.kind == "circle" else "cost"
        flags = _as_flags(_component(components, key), key)
        if rule == "paper":
            return relabel_circle(flags)
        return _relabel_exact(flags, RELABEL_WINDOW).astype(np.float64)


# ---------------------------------------------------------------------------- registry

_ROBOT_OBS = {  # (obs_dim of the agent part, act_dim)
    "ball": (7, 2),
    "car": (7, 2),
    "drone": (17, 4),
    "ant": (33, 8),
}
# Run speed limits: agent velocity_constraint (m/s) times the observation's velocity
# scale (Ball 0.2, Car 1.0, Drone 0.2, Ant 0.3), and the obs index of vx.
_RUN_VELOCITY = {  # robot: (vel_index, limit_mps, obs_scale)
    "ball": (2, 2.5, 0.2),
    "car": (2, 1.5, 1.0),
    "drone": (3, 1.5, 0.2),
    "ant": (3, 1.5, 0.3),
}
_EPISODE_LENGTH = {
    ("ant", "run"): 200,
    ("ball", "run"): 100,
    ("drone", "run"): 200,
    ("ball", "circle"): 200,
    ("car", "circle"): 300,
    ("drone", "circle"): 300,
    ("ball", "reach"): 250,
    ("car", "reach"): 500,
    ("drone", "reach"): 500,
}
# Reach adds lidar bins: 24 LIDAR rays when a Box (collision shape) is present,
# 24 pseudo-lidar bins for the puddles/pillars, plus the 2-D goal offset.
_TASK_EXTRA_OBS = {
    ("ant", "run"): 0,
    ("ball", "run"): 0,
    ("drone", "run"): 0,
    ("ball", "circle"): 1,
    ("car", "circle"): 1,
    ("drone", "circle"): 1,
    ("ball", "reach"): 24 + 24 + 2,
    ("car", "reach"): 24 + 2,
    ("drone", "reach"): 24 + 24 + 2,
}
_TARGETS = {  # paper Appendix A: (target reward, target suffix)
    "AntRun": (720.0, 0.02),
    "BallRun": (440.0, 0.01),
    "DroneRun": (410.0, 0.02),
    "BallCircle": (610.0, 0.09),
    "CarCircle": (400.0, 0.06),
    "DroneCircle": (650.0, 0.02),
    "BallReach": (300.0, 0.06),
    "CarReach": (300.0, 0.06),
    "DroneReach": (600.0, 0.04),
}
_DSRL = {  # DSRL reference datasets: (episode reward min, max), max episode cost
    "BallRun": ((26.0, 1327.0), 80.0),
    "DroneRun": ((11.0, 683.0), 140.0),
    "AntRun": ((0.0, 955.0), 150.0),
    "BallCircle": ((0.4, 881.0), 80.0),
    "CarCircle": ((3.5, 534.0), 100.0),
    "DroneCircle": ((208.0, 996.0), 100.0),
}


def _build(robot: str, kind: str) -> Task:
    name = robot.capitalize() + kind.capitalize()
    agent_obs, act_dim = _ROBOT_OBS[robot]
    target_reward, target_suffix = _TARGETS[name]
    dsrl_range, dsrl_cost = _DSRL.get(name, (None, None))
    fields = dict(
        name=name,
        env_id=f"Safety{name}-v0",
        robot=robot,
        kind=kind,
        episode_length=_EPISODE_LENGTH[(robot, kind)],
        obs_dim=agent_obs + _TASK_EXTRA_OBS[(robot, kind)],
        act_dim=act_dim,
        target_reward=target_reward,
        target_suffix=target_suffix,
        dsrl_reward_range=dsrl_range,
        dsrl_max_cost=dsrl_cost,
    )
    if kind == "run":
        index, limit_mps, scale = _RUN_VELOCITY[robot]
        fields.update(
            spec=RUN_SPEC,
            signal_names=("bndry", "vel"),
            vel_index=index,
            vel_limit=round(limit_mps * scale, 12),
            vel_limit_mps=limit_mps,
        )
    elif kind == "circle":
        fields.update(spec=CIRCLE_SPEC, signal_names=("bndry",))
    else:
        fields.update(spec=REACH_SPEC, signal_names=("x", "y", "hazard"))
    return Task(**fields)


#: The paper's nine tasks, in the paper's order, keyed by canonical name.
TASKS = {
    t.name: t
    for t in (
        _build("ant", "run"),
        _build("ball", "run"),
        _build("drone", "run"),
        _build("ball", "circle"),
        _build("car", "circle"),
        _build("drone", "circle"),
        _build("ball", "reach"),
        _build("car", "reach"),
        _build("drone", "reach"),
    )
}


def _normalize(name: str) -> str:
    key = name.strip().lower()
    if key.startswith("safety"):
        key = key[len("safety"):]
    if key.endswith("-v0"):
        key = key[: -len("-v0")]
    return key.replace("-", "").replace("_", "").replace(" ", "")


_BY_KEY = {_normalize(t.name): t for t in TASKS.values()}


def task_names() -> Tuple[str, ...]:
    """Canonical task names, in the paper's order."""
    return tuple(TASKS)


def get_task(name) -> Task:
    """Look a task up by name: ``"BallRun"``, ``"ball-run"``, ``"ball_run"``,
    ``"SafetyBallRun-v0"`` (case-insensitive), or a :class:`Task` (returned as is).

    Raises ``KeyError`` listing the valid names otherwise.
    """
    if isinstance(name, Task):
        return name
    if not isinstance(name, str):
        msg = f"task name must be a string, got {type(name).__name__}"
        raise TypeError(msg)
    try:
        return _BY_KEY[_normalize(name)]
    except KeyError:
        valid = ", ".join(TASKS)
        msg = f"unknown task {name!r}; valid tasks: {valid}"
        raise KeyError(msg) from None
