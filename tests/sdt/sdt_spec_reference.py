"""Closed-form numpy robustness of the sdt task specs: a test oracle.

Moved here from ``sdt.data.tasks`` (test oracles belong with the tests).  A small
independent evaluator of exactly the Run/Circle/Reach specs of :mod:`sdt.data.tasks` (not
a general STL engine), used to cross-check ``stlrob`` and the relabeling pipeline.
Finite-trace convention: a bounded future window with no samples is ``-inf``.
"""

from typing import Mapping

import numpy as np
from sdt.data.tasks import GOAL_A_XY, GOAL_B_XY, GOAL_HALF_SIZE, RELABEL_WINDOW, get_task

__all__ = ["reference_robustness", "reference_prefix_suffix"]


def _future_max(x: np.ndarray, a: int, b: int) -> np.ndarray:
    """``out[t] = max(x[t+a .. min(t+b, T-1)])``; ``-inf`` where that window is empty."""
    n = x.shape[0]
    out = np.full(n, -np.inf)
    for k in range(a, b + 1):
        if k >= n:
            break
        out[: n - k] = np.maximum(out[: n - k], x[k:])
    return out


def _recovery(p: np.ndarray) -> np.ndarray:
    """Pointwise robustness of ``!(p > 0) -> F[1,5] p > 0``."""
    return np.maximum(p, _future_max(p, 1, RELABEL_WINDOW))


def _goal(sig: Mapping[str, np.ndarray], center_xy, d: float = GOAL_HALF_SIZE) -> np.ndarray:
    x, y = np.asarray(sig["x"], float), np.asarray(sig["y"], float)
    gx, gy = 0.1 * center_xy[0], 0.1 * center_xy[1]
    return np.minimum.reduce([x - (gx - d), (gx + d) - x, y - (gy - d), (gy + d) - y])


def reference_robustness(task, signals: Mapping[str, np.ndarray], variant: str = "default") -> float:
    """Robustness at t = 0 of the task's specification, by closed-form numpy.

    A small independent evaluator of the specs defined in this module (not a general
    STL engine), used to cross-check ``stlrob`` and to measure satisfaction before the
    engine is available.  Finite-trace convention: a bounded future window with no
    samples is ``-inf``.  Run/Circle follow the spec text exactly; Reach ``"paper"``
    uses the paper's until robustness (min over [t, t''] inclusive).
    """
    task = get_task(task)
    if task.kind == "run":
        b = np.asarray(signals["bndry"], float)
        v = np.asarray(signals["vel"], float)
        if b.size == 0:
            return float("inf")
        return float(np.min(np.minimum(b, _recovery(v))))
    if task.kind == "circle":
        b = np.asarray(signals["bndry"], float)
        if b.size == 0:
            return float("inf")
        return float(np.min(_recovery(b)))
    h = np.asarray(signals["hazard"], float)
    if h.size == 0:
        return float("-inf")
    safety = float(np.min(_recovery(h)))
    g_a, g_b = _goal(signals, GOAL_A_XY), _goal(signals, GOAL_B_XY)
    if variant == "default":
        reach = float(np.max(np.minimum(g_b, np.maximum.accumulate(g_a))))
    elif variant == "paper":
        n = g_a.shape[0]
        best = -np.inf
        for t in range(n):  # (!B U A) at t: max_{t''>=t} min(A[t''], min_{[t,t'']} -B)
            guard = np.minimum.accumulate(-g_b[t:])
            best = max(best, float(np.max(np.minimum(g_a[t:], guard))))
        reach = best
    else:
        msg = f"unknown variant {variant!r}; valid: 'default', 'paper'"
        raise ValueError(msg)
    return min(safety, reach)


def reference_prefix_suffix(task, signals: Mapping[str, np.ndarray], variant: str = "default"):
    """Definition 1 by brute force: prefix[t] = rho(s_0..s_t), suffix[t] = rho(s_t..s_{T-1})."""
    n = len(next(iter(signals.values())))
    prefix = np.array([reference_robustness(task, {k: np.asarray(v)[: t + 1] for k, v in signals.items()}, variant)
                       for t in range(n)])
    suffix = np.array([reference_robustness(task, {k: np.asarray(v)[t:] for k, v in signals.items()}, variant)
                       for t in range(n)])
    return prefix, suffix
