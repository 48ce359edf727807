"""The experiments' grids: which (task, method, seed) cells each experiment holds."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Dict, Tuple

RUN_TASKS = ("AntRun", "BallRun", "DroneRun")
CIRCLE_TASKS = ("BallCircle", "CarCircle", "DroneCircle")
REACH_TASKS = ("BallReach", "CarReach", "DroneReach")
ALL_TASKS = RUN_TASKS + CIRCLE_TASKS + REACH_TASKS
COST_FREE = ("sdt", "sdt-mse", "rvs-rrho", "bc-safe")  # methods that do not need a cost (Reach)
TABLE2_METHODS = ("sdt", "sdt-mse", "rvs-rrho", "cdt", "rvs-rc", "bc-safe", "bcq-lag", "bear-lag", "cpq", "coptidice")

@dataclass(frozen=True)
class Cell:
    """One (task, method, seed) of an experiment: a training run and an evaluation."""

    task: str
    method: str  # label in the tables, e.g. "sdt" or "sdt (linear)"
    seed: int
    algo: str
    train: Tuple[Tuple[str, object], ...] = ()  # TrainConfig overrides
    eval: Tuple[Tuple[str, object], ...] = ()  # EvalConfig overrides

    def run_name(self) -> str:
        extra = "".join(f"-{k}{v}" for k, v in self.train)
        return f"{self.task}/{self.algo}{extra}/seed{self.seed}"

    def result_name(self) -> str:
        return f"{self.task}/{self.method.replace(' ', '_')}/seed{self.seed}.json"


# ---------------------------------------------------------------------------- grids


def _cells(tasks, methods, seeds, algo_of=lambda m: m, train=lambda m, t: (), evaluation=lambda m, t: ()):
    return [Cell(t, m, s, algo_of(m), tuple(train(m, t)), tuple(evaluation(m, t))) for t in tasks for m in methods
            for s in seeds]


def grid_table2(seeds):
    """Paper Table 2, evaluated as the authors' code does: the policy's mean action."""
    non_reach = [t for t in ALL_TASKS if t not in REACH_TASKS]
    return _cells(non_reach, TABLE2_METHODS, seeds) + _cells(REACH_TASKS, COST_FREE, seeds)


def grid_table2_sample(seeds):
    """table2's runs evaluated with sampled actions (Algorithm 1 as written): the same
    training runs, evaluation only."""
    return [replace(c, eval=(("sample", True),)) for c in grid_table2(seeds)]


def grid_table2_margin(seeds):
    """table2's runs asked for targets that episodes of the data reached together
    (`--targets margin`: the best returns among the satisfying episodes that kept the
    floor's margin), mean actions: the same training runs, evaluation only."""
    return [replace(c, eval=(("targets", "margin"),)) for c in grid_table2(seeds)]


def grid_ablation_tokens(seeds):
    return _cells(RUN_TASKS + CIRCLE_TASKS, ("sdt", "sdt-no-prefix", "sdt-no-suffix", "sdt-no-both"), seeds)


def grid_ablation_suffix(seeds):
    schedules = ("fixed", "linear", "mean", "max")
    return _cells(RUN_TASKS + CIRCLE_TASKS, [f"sdt ({s})" for s in schedules], seeds, algo_of=lambda m: "sdt",
                  evaluation=lambda m, t: [("schedule", m.split("(")[1].rstrip(")"))])


def grid_ablation_head(seeds):
    """SDT's policy head: the paper's tanh-Gaussian with entropy (Eq. 4) against a
    deterministic head trained by MSE, same tokens and sampling; both are table2's runs."""
    return _cells(ALL_TASKS, ("sdt", "sdt-mse"), seeds)


def grid_dt_reward_prefix(seeds):
    """Paper Appendix C (there on D4RL MuJoCo, which cannot be fetched here): DT with and
    without a reward-prefix token, on our tasks."""
    return _cells(RUN_TASKS + CIRCLE_TASKS, ("dt", "dt-reward-prefix"), seeds)


PREDICATE_SCALES = ((1, 1), (1, 10), (1, 100), (10, 1), (100, 1))


def grid_predicate_scaling(seeds):
    methods = [f"sdt (ab={a}, av={v})" for a, v in PREDICATE_SCALES]

    def train(m, t):
        a, v = PREDICATE_SCALES[methods.index(m)]
        return [] if (a, v) == (1, 1) else [("alpha_b", float(a)), ("alpha_v", float(v))]

    return _cells(RUN_TASKS, methods, seeds, algo_of=lambda m: "sdt", train=train)


GRIDS: Dict[str, Callable] = {
    "table2": grid_table2,
    "table2-sample": grid_table2_sample,
    "table2-margin": grid_table2_margin,
    "ablation-tokens": grid_ablation_tokens,
    "ablation-suffix": grid_ablation_suffix,
    "ablation-head": grid_ablation_head,
    "predicate-scaling": grid_predicate_scaling,
    "dt-reward-prefix": grid_dt_reward_prefix,
}
EXPERIMENTS = tuple(GRIDS) + ("alignment", "data")
