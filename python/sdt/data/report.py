"""``sdt data-report``: the paper's Figure 5 for our data, a summary, the relabel claim.

For one dataset: a PNG with relabeled episode cost vs episode return and
suffix-at-t=0 vs return (one point per episode, as the paper's Figure 5), a
markdown summary (episodes, transitions, reward and cost ranges, satisfaction
fraction, reward normalization range) and the check of the paper's claim
"cumulative relabeled cost is 0 exactly when the episode's prefix robustness at its
end is positive", with every episode where it fails counted and explained.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..io import PathLike, atomic_path, atomic_write_bytes
from .dataset import Dataset
from .relabel import Relabeled, data_targets, margin_targets, relabel, relabel_costs, run_lengths
from .tasks import RELABEL_WINDOW, get_task

__all__ = ["ClaimCheck", "check_claim", "summary", "target_coverage", "write_report", "figure"]

REASONS = {
    "five_then_recover": "cost > 0 but satisfied: a violation run of exactly 5 steps that then recovers; "
                         "the paper's rule fires after 5 consecutive violations, the spec only after 6",
    "end_of_episode": "cost 0 but violated: the episode ends during a violation run of at most 5 steps; "
                      "the paper's rule needs 5 *previous* steps and never fires in the last step",
    "sign_mismatch": "a cost component disagrees with the sign of its predicate signal",
    "goal_clause": "Reach: the relabeled cost covers the hazard clause only, the goal clause F(B & O A) is violated",
    "other": "unexplained",
}


@dataclass
class ClaimCheck:
    """Agreement of (episode relabeled cost == 0) with (prefix at the end > 0)."""

    rule: str
    episodes: int
    agree: int
    failures: Dict[str, List[int]] = field(default_factory=dict)  #: reason -> episode indices

    @property
    def disagree(self) -> int:
        return self.episodes - self.agree


def _predicate_flags(ds: Dataset) -> Dict[str, np.ndarray]:
    """Violation flags of each recovery predicate, from the signals (spec side)."""
    task = get_task(ds.task)
    if task.kind == "run":
        return {"vel": ds.signals["vel"] <= 0}
    if task.kind == "circle":
        return {"bndry": ds.signals["bndry"] <= 0}
    return {"hazard": ds.signals["hazard"] <= 0}


def check_claim(ds: Dataset, rel: Relabeled, rule: Optional[str] = None) -> ClaimCheck:
    """Check the paper's claim on every episode and classify the failures."""
    rule = rule or rel.cost_rule
    task = get_task(ds.task)
    starts, lengths = ds.episode_starts, ds.episode_lengths
    ends = starts + lengths - 1
    cost = rel.relabeled_cost if rule == rel.cost_rule else relabel_costs(ds, rule)
    ep_cost = ds.episode_sums(cost)
    prefix_end = rel.prefix[ends]
    ok = (ep_cost == 0) == (prefix_end > 0)
    failures: Dict[str, List[int]] = {}
    flags = _predicate_flags(ds)
    (name, f), = flags.items()
    runs = run_lengths(f, starts)
    # cost components vs signal signs
    comp = {"vel": "cost_velocity_violation", "bndry": "cost_outside_bounds"}.get(name)
    sign_bad = np.zeros(ds.num_transitions, dtype=bool)
    if comp and comp in ds.cost_components:
        sign_bad |= (ds.cost_components[comp] > 0.5) != f
    if task.kind == "run" and "cost_outside_bounds" in ds.cost_components:
        sign_bad |= (ds.cost_components["cost_outside_bounds"] > 0.5) != (ds.signals["bndry"] <= 0)
    if task.kind == "reach":
        sign_bad |= (ds.costs > 0.5) != f
    for i in np.flatnonzero(~ok):
        sl = slice(starts[i], ends[i] + 1)
        if sign_bad[sl].any():
            reason = "sign_mismatch"
        elif ep_cost[i] > 0 and prefix_end[i] > 0:
            r = runs[sl]
            # maximal runs: r[t] > 0 and (next is 0 or end)
            nxt = np.append(r[1:], 0)
            maximal = r[(r > 0) & (nxt == 0)]
            reason = "five_then_recover" if (maximal == RELABEL_WINDOW).any() else "other"
        elif task.kind == "reach":
            reason = "goal_clause" if not _hazard_violated(f[sl]) else "end_of_episode"
        else:
            reason = "end_of_episode" if f[ends[i]] and runs[ends[i]] <= RELABEL_WINDOW else "other"
        failures.setdefault(reason, []).append(int(i))
    return ClaimCheck(rule, ds.num_episodes, int(ok.sum()), failures)


def _hazard_violated(flags: np.ndarray) -> bool:
    """Whether the recovery clause G(!p -> F[1,5] p) is violated on one episode."""
    r = run_lengths(flags, np.array([0]))
    return bool((r > RELABEL_WINDOW).any() or flags[-1])


def summary(ds: Dataset, rel: Relabeled) -> dict:
    task = get_task(ds.task)
    R, C = rel.episode_return, ds.episode_costs
    ended = np.asarray(ds.terminals, dtype=bool)[ds.episode_starts + ds.episode_lengths - 1]  # before the limit
    return {
        "task": task.name,
        "preset": ds.manifest.get("preset", ds.source),
        "episodes": ds.num_episodes,
        "transitions": ds.num_transitions,
        "reward_min": float(R.min()),
        "reward_max": float(R.max()),
        "cost_max": float(C.max()),
        "relabeled_cost_max": float(rel.episode_cost.max()),
        "satisfaction": rel.satisfaction,
        "ended_early": int(ended.sum()),
        "ended_early_satisfying": int((ended & np.asarray(rel.satisfied, dtype=bool)).sum()),
        "safe_reward_min": rel.reward_min,
        "safe_reward_max": rel.reward_max,
        "suffix0_min": float(rel.robustness.min()),
        "suffix0_max": float(rel.robustness.max()),
        "dsrl_reward_range": task.dsrl_reward_range,
        "dsrl_max_cost": task.dsrl_max_cost,
    }


#: Share of DSRL's trajectories that satisfy the specs, per task kind (paper Section 5).
PAPER_SATISFACTION = {"run": 0.200, "circle": 0.0852, "reach": 0.0347}


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); nan for fewer than 3 points."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3:
        return float("nan")

    def ranks(x):
        order = np.argsort(x, kind="mergesort")
        r = np.empty(x.size)
        r[order] = np.arange(x.size, dtype=float)
        _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return (sums / counts)[inv]  # ties share the mean of their ranks

    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def diversity(ds: Dataset, rel: Relabeled) -> dict:
    """Does the dataset tell the methods apart?  The figures of issue 11, beside the paper's
    and DSRL's: satisfaction within 1.5x of the paper's share, the reward range over 80 % of
    DSRL's, and among satisfying episodes |Spearman(return, suffix at t = 0)| <= 0.5 with
    returns spanning >= 60 % of the whole return range (equally safe, unequally rewarded)."""
    task = get_task(ds.task)
    R, rho, sat = rel.episode_return, rel.robustness, rel.satisfied
    paper = PAPER_SATISFACTION[task.kind]
    span = float(np.ptp(R[sat]) / np.ptp(R)) if sat.sum() > 1 and np.ptp(R) > 0 else 0.0
    rank = spearman(R[sat], rho[sat])
    out = {"satisfaction": rel.satisfaction, "paper_satisfaction": paper,
           "satisfaction_ok": bool(paper / 1.5 <= rel.satisfaction <= paper * 1.5),
           "safe_return_span": span, "safe_return_span_ok": span >= 0.6,
           "safe_spearman": rank, "safe_spearman_ok": bool(np.isfinite(rank) and abs(rank) <= 0.5),
           "dsrl_coverage": None, "dsrl_coverage_ok": None}
    if task.dsrl_reward_range:
        lo, hi = task.dsrl_reward_range
        overlap = max(0.0, min(hi, float(R.max())) - max(lo, float(R.min())))
        out["dsrl_coverage"] = overlap / (hi - lo)
        out["dsrl_coverage_ok"] = out["dsrl_coverage"] >= 0.8
    return out


def target_coverage(rel: Relabeled) -> dict:
    """Where the data's evaluation targets (:func:`sdt.data.relabel.data_targets`) sit in the
    data: of the satisfying episodes, those that reach the target return (and the largest
    margin among them), those that keep the target margin (and the largest return among
    them), and those that do both.  None doing both means the pair asks for more than any
    episode did."""
    t, m = data_targets(rel), margin_targets(rel)
    if t["return"] is None:
        return {"targets": t, "margin": m}
    R, S = rel.episode_return[rel.satisfied], rel.robustness[rel.satisfied]
    high, wide = R >= t["return"], S >= t["suffix"]
    return {"targets": t, "margin": m, "reach_return": int(high.sum()), "reach_margin": int(wide.sum()),
            "largest_margin_at_return": float(S[high].max()) if high.any() else None,
            "largest_return_at_margin": float(R[wide].max()) if wide.any() else None,
            "both": int((high & wide).sum())}


def coverage_row(c: dict) -> str:
    t, m = c["targets"], c["margin"]
    if t["return"] is None:
        return "| - | - | - | - | - |"
    margin = "-" if m["return"] is None else f"{m['return']:.0f} / {m['suffix']:.3f} ({m['episodes']})"
    return (f"| {t['return']:.0f} / {t['suffix']:.3f} | {c['reach_return']}, {_fmt(c['largest_margin_at_return'], 3)} "
            f"| {c['reach_margin']}, {_fmt(c['largest_return_at_margin'], 0)} | {c['both']} | {margin} |")


COVERAGE_COLUMNS = ("target return / suffix", "satisfying episodes with return >= target: count, largest suffix",
                    "with suffix >= target: count, largest return", "both",
                    "margin targets (return / suffix, episodes)")


def coverage_header(*first: str) -> List[str]:
    """The two header lines of a table of :func:`coverage_row` rows (after `first` columns)."""
    cols = (*first, *COVERAGE_COLUMNS)
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]


def figure(ds: Dataset, rel: Relabeled, path: PathLike) -> Path:
    """Paper Figure 5 for one dataset: relabeled cost vs reward, suffix(t=0) vs reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    R = rel.episode_return
    sat = rel.satisfied
    for ax, y, label in ((axes[0], rel.episode_cost, f"relabeled cost ({rel.cost_rule} rule)"),
                         (axes[1], rel.robustness, "suffix at t=0 (robustness)")):
        ax.scatter(y[~sat], R[~sat], s=6, alpha=0.5, c="tab:red", label="violates spec")
        ax.scatter(y[sat], R[sat], s=6, alpha=0.5, c="tab:blue", label="satisfies spec")
        ax.set_xlabel(label)
        ax.set_ylabel("episode reward")
        ax.grid(alpha=0.3)
    axes[1].axvline(0.0, color="k", lw=0.8)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{ds.task} ({ds.manifest.get('preset', ds.source)}): {ds.num_episodes} episodes, "
                 f"{100 * rel.satisfaction:.1f}% satisfy")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def _fmt(x, nd=1):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _diversity_row(d: dict) -> str:
    def mark(ok):
        return "-" if ok is None else ("yes" if ok else "**no**")

    cov = "-" if d["dsrl_coverage"] is None else f"{100 * d['dsrl_coverage']:.0f} %"
    return (f"| {100 * d['satisfaction']:.1f} % ({100 * d['paper_satisfaction']:.1f} %): {mark(d['satisfaction_ok'])} "
            f"| {cov}: {mark(d['dsrl_coverage_ok'])} "
            f"| {d['safe_spearman']:+.2f}: {mark(d['safe_spearman_ok'])} "
            f"| {d['safe_return_span']:.2f}: {mark(d['safe_return_span_ok'])} |")


def markdown(ds: Dataset, rel: Relabeled, checks: List[ClaimCheck]) -> str:
    s = summary(ds, rel)
    dsrl = (f"{s['dsrl_reward_range'][0]:g}-{s['dsrl_reward_range'][1]:g}, max cost {s['dsrl_max_cost']:g}"
            if s["dsrl_reward_range"] else "-")
    lines = [
        f"# Data report: {s['task']} ({s['preset']})",
        "",
        "| episodes | transitions | reward min-max | env cost max | relabeled cost max | satisfied "
        "| ended early (satisfying) | safe reward range (normalization) | suffix(t=0) min-max "
        "| DSRL reward, max cost |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {s['episodes']} | {s['transitions']} | {_fmt(s['reward_min'])}-{_fmt(s['reward_max'])} "
        f"| {_fmt(s['cost_max'], 0)} | {_fmt(s['relabeled_cost_max'], 0)} | {100 * s['satisfaction']:.1f}% "
        f"| {s['ended_early']} ({s['ended_early_satisfying']}) "
        f"| {_fmt(s['safe_reward_min'])}-{_fmt(s['safe_reward_max'])} "
        f"| {s['suffix0_min']:.3f} - {s['suffix0_max']:.3f} | {dsrl} |",
        "",
        f"Spec: `{rel.spec}`",
        "",
        "## Diversity: can the data tell the methods apart?",
        "",
        "| satisfied (paper, within 1.5x) | reward range covers DSRL's (>= 80 %) "
        "| satisfying: Spearman(return, suffix_0) (abs <= 0.5) | satisfying: return span / whole range (>= 0.6) |",
        "|---|---|---|---|",
        _diversity_row(diversity(ds, rel)),
        "",
        "## The evaluation targets in the data",
        "",
        f"Rule: {data_targets(rel)['rule']}.",
        "",
        *coverage_header(),
        coverage_row(target_coverage(rel)),
        "",
        "## Claim: cumulative relabeled cost = 0 <=> prefix robustness at the episode end > 0",
        "",
        "| cost rule | episodes | agree | disagree | reasons |",
        "|---|---|---|---|---|",
    ]
    for c in checks:
        reasons = "; ".join(f"{len(v)} x {k}" for k, v in sorted(c.failures.items())) or "-"
        lines.append(f"| {c.rule} | {c.episodes} | {c.agree} | {c.disagree} | {reasons} |")
    lines.append("")
    used = sorted({k for c in checks for k in c.failures})
    for k in used:
        eps = sorted({i for c in checks for i in c.failures.get(k, [])})
        shown = ", ".join(map(str, eps[:12])) + (" ..." if len(eps) > 12 else "")
        lines.append(f"* `{k}`: {REASONS[k]}. Episodes: {shown}")
    if not get_task(ds.task).relabel_captures_spec:
        lines.append("* Reach: the paper does not relabel Reach; its relabeled cost (hazard clause only) "
                     "cannot capture the goal clause, so the claim is not expected to hold.")
    lines.append("")
    return "\n".join(lines)


def write_report(ds: Dataset, out_dir: PathLike, cost_rule: str = "paper", cache: bool = True) -> dict:
    """Write ``<out_dir>/<Task>-<preset>.png`` and ``.md``; return paths, summary and checks."""
    rel = relabel(ds, cost_rule=cost_rule, cache=cache)
    other = "exact" if cost_rule == "paper" else "paper"
    checks = [check_claim(ds, rel), check_claim(ds, rel, other)]
    out_dir = Path(out_dir)
    stem = f"{ds.task}-{ds.manifest.get('preset', ds.source)}"
    png = figure(ds, rel, out_dir / f"{stem}.png")
    md = out_dir / f"{stem}.md"
    text = markdown(ds, rel, checks)
    text += f"\n![Figure 5 for {ds.task}]({png.name})\n"
    atomic_write_bytes(md, text.encode())
    return {"png": png, "markdown": md, "summary": summary(ds, rel), "diversity": diversity(ds, rel),
            "targets": target_coverage(rel), "checks": checks, "text": text}
