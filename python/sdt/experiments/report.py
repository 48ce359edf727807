"""An experiment's report: tables beside the paper's numbers and a summary plot."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..data.tasks import get_task
from ..evaluate import distinct_trajectories, ended_early
from ..io import atomic_path, atomic_write_bytes
from ..scales import get_scale
from .grids import ALL_TASKS, PREDICATE_SCALES, RUN_TASKS
from .paper import PAPER_TABLE3, PAPER_TABLE4, TASK_FAMILIES
from .runner import Plan


def load_results(plan: Plan) -> List[dict]:
    out = []
    for c in plan.cells:
        p = plan.result_path(c)
        if p.is_file():
            out.append(json.loads(p.read_text()))
    return out


def aggregate(results: List[dict]) -> Dict[Tuple[str, str], dict]:
    """(task, method) -> mean and std over seeds x episodes of reward, cost and rate."""
    by: Dict[Tuple[str, str], List[dict]] = {}
    for r in results:
        by.setdefault((r["cell"]["task"], r["cell"]["method"]), []).extend(r["episodes"])
    return {k: _stats(v, get_task(k[0]).episode_length) for k, v in by.items()}


def _stats(episodes: List[dict], episode_length: Optional[int] = None) -> dict:
    seeds = sorted({e["seed"] for e in episodes})
    out = {"episodes": len(episodes), "seeds": len(seeds)}
    for key, name in (("normalized_return", "reward"), ("cost", "cost"), ("satisfied", "rate")):
        v = np.array([float(e[key]) for e in episodes])
        out[name] = float(v.mean())
        out[f"{name}_std"] = float(v.std())
    out["trajectories"] = distinct_trajectories(episodes)
    out["ended_early"] = ended_early(episodes, episode_length)
    return out


def family_average(stats: Dict[Tuple[str, str], dict], family: str) -> Dict[str, dict]:
    """Paper Table 2: per method, the mean over the family's tasks it was run on (std over
    tasks; ``tasks`` lists them)."""
    tasks = TASK_FAMILIES[family]
    methods = sorted({m for (t, m) in stats if t in tasks})
    out = {}
    for m in methods:
        done = [t for t in tasks if (t, m) in stats]
        rows = [stats[(t, m)] for t in done]
        if not rows:
            continue
        out[m] = {k: float(np.mean([r[k] for r in rows])) for k in ("reward", "cost", "rate")}
        out[m].update({f"{k}_std": float(np.std([r[k] for r in rows])) for k in ("reward", "cost", "rate")})
        out[m]["tasks"] = done
    return out


def mark_safe(rows: Dict[str, dict]) -> Tuple[set, Optional[str]]:
    """Paper convention: methods whose rate beats BC-safe's are safe; the best safe agent
    has the highest reward among them.  Where BC-safe is already perfect (rate 1), nothing
    can beat it, so a rate of 1 ties as safe."""
    bc = rows.get("bc-safe")
    if bc is None:
        return set(), None
    safe = {m for m, r in rows.items() if m != "bc-safe" and (r["rate"] > bc["rate"] or r["rate"] >= 1.0)}
    best = max(safe, key=lambda m: rows[m]["reward"]) if safe else None
    return safe, best


SDT_HEADS = ("sdt", "sdt-mse")  # table2's SDT rows: the paper's Eq. 4 head, the MSE head


def goal_lines(stats: Dict[Tuple[str, str], dict]) -> List[str]:
    """Issue 11's goal, once per SDT head: per task SDT's rate against the paper's SDT
    rate averaged over the task's family, and the best safe agent when that head is the
    SDT (the other head's row left out, so one SDT competes with the baselines)."""
    heads = [h for h in SDT_HEADS if any(m == h for _, m in stats)]
    if not heads:
        return []
    lines = ["## The goal (issue 11)", "",
             "| task | goal rate | " + " | ".join(f"{h} rate | best safe agent ({h} as SDT)" for h in heads) + " |",
             "|---|---|" + "---|---|" * len(heads)]
    met = {h: [0, 0, 0] for h in heads}  # best safe agent, rate goal met, tasks counted
    for tasks in TASK_FAMILIES.values():
        goal = round(float(np.mean([PAPER_TABLE4[t]["sdt"][2] for t in tasks])), 2)
        for task in tasks:
            others = {m: r for (t, m), r in stats.items() if t == task and m not in SDT_HEADS}
            cells = []
            for h in heads:
                r = stats.get((task, h))
                if r is None or "bc-safe" not in others:
                    cells += ["–", "–"]
                    continue
                best = mark_safe({h: r, **others})[1]
                met[h][0] += best == h
                met[h][1] += r["rate"] >= goal
                met[h][2] += 1
                cells += [f"{r['rate']:.3f}", f"**{best}**" if best == h else (best or "none")]  # 0.967 < 0.97
            if any(c != "–" for c in cells):
                lines.append(f"| {task} | {goal:.2f} | " + " | ".join(cells) + " |")
    lines.append("")
    for h, (best, rate, n) in met.items():
        lines.append(f"* {h} as SDT: the best safe agent on {best} of {n} tasks; the rate goal met on {rate} of {n}.")
    return lines + [""]


def _cell_text(r: dict) -> str:
    return " | ".join(f"{r[k]:.2f} ± {r[f'{k}_std']:.2f}" for k in ("reward", "cost", "rate"))


def _paper_text(task: str, method: str) -> str:
    p = PAPER_TABLE4.get(task, {}).get(method)
    return "–" if p is None else f"{p[0]:.2f} / {p[1]:.2f} / {p[2]:.2f}"


def table_markdown(rows: Dict[str, dict], title: str, paper: Callable[[str], str]) -> str:
    safe, best = mark_safe(rows)
    per_task = all("trajectories" in r for r in rows.values())  # family averages have none
    traj_head, traj_rule = (" trajectories / episodes | ended early |", "---|---|") if per_task else ("", "")
    lines = [f"#### {title}", "",
             f"| method | reward | cost | rate |{traj_head} safe | paper (reward / cost / rate) |",
             f"|---|---|---|---|{traj_rule}---|---|"]
    for m, r in rows.items():
        name = f"**{m}**" if m == best else m
        flag = "safe" if m in safe else ("(reference)" if m == "bc-safe" else "")
        traj = f" {r['trajectories']} / {r['episodes']} | {r['ended_early']} |" if per_task else ""
        lines.append(f"| {name} | {_cell_text(r)} |{traj} {flag} | {paper(m)} |")
    return "\n".join(lines)


def report(plan: Plan) -> Path:
    """Write report.md (+ PNGs) for the finished cells of an experiment."""
    results = load_results(plan)
    stats = aggregate(results)
    plan.out.mkdir(parents=True, exist_ok=True)
    done, total = len(results), len(plan.cells)
    lines = [f"# {plan.name} ({plan.scale} scale)", "",
             f"{done} of {total} cells finished; mean ± std over seeds x episodes "
             f"({get_scale(plan.scale).experiment['episodes']} episodes per seed). "
             "Reward is normalized by the dataset's satisfying episodes; cost is the cumulative relabeled cost; "
             "rate is the share of episodes "
             "whose robustness is positive.", ""]
    order = [m for m in dict.fromkeys(c.method for c in plan.cells)]
    for family, tasks in TASK_FAMILIES.items():
        fam_rows = family_average(stats, family)
        if fam_rows:
            fam_rows = {m: fam_rows[m] for m in order if m in fam_rows}
            ran = [t for t in tasks if any(t in r["tasks"] for r in fam_rows.values())]
            lines += [table_markdown(fam_rows, f"{family} average ({', '.join(ran)}: {len(ran)} of {len(tasks)} tasks)",
                                     lambda m, ts=tuple(ran): _paper_family(ts, m)), ""]
    lines += ["## Per task", ""]
    for task in ALL_TASKS:
        rows = {m: stats[(task, m)] for m in order if (task, m) in stats}
        if rows:
            lines += [table_markdown(rows, task, lambda m, t=task: _paper_text(t, m)), ""]
    if plan.name == "predicate-scaling":
        lines += ["## Table 3 (Run tasks)", "", predicate_scaling_table(plan), ""]
    if plan.name.startswith("table2"):
        lines += goal_lines(stats)
        lines += _episode_figures(plan, results)
    lines += data_lines(results)
    png = _bar_plot(stats, order, plan.out / "summary.png", plan.name)
    if png:
        lines += [f"![{plan.name}](summary.png)", ""]
    path = plan.out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def _paper_family(tasks: Sequence[str], method: str) -> str:
    """The paper's numbers averaged over the same tasks as ours."""
    vals = [PAPER_TABLE4[t][method] for t in tasks if method in PAPER_TABLE4.get(t, {})]
    if not vals:
        return "–"
    m = np.mean(vals, axis=0)
    return f"{m[0]:.2f} / {m[1]:.2f} / {m[2]:.2f}"


def _bar_plot(stats, order, path: Path, title: str) -> Optional[Path]:
    if not stats:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in order if any(k[1] == m for k in stats)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, key in zip(axes, ("reward", "cost", "rate")):
        means = [np.mean([v[key] for (t, m), v in stats.items() if m == meth]) for meth in methods]
        ax.bar(range(len(methods)), means)
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels(methods, rotation=45, ha="right", fontsize=8)
        ax.set_title(f"{key} (mean over tasks)")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def data_lines(results: List[dict]) -> List[str]:
    """Which build of each task's data its cells' runs were trained on (the fingerprint
    recorded at training); a task whose cells come from more than one build is flagged,
    since its rows then do not compare."""
    rows = []
    for task in ALL_TASKS:
        fps = Counter(r.get("data_fingerprint") for r in results if r["cell"]["task"] == task)
        known = sorted(fp for fp in fps if fp is not None)
        if not known:
            continue
        builds = [f"`{fp}` ({fps[fp]})" for fp in known] + ([f"not recorded ({fps[None]})"] if None in fps else [])
        flag = " **mixed: the rows do not compare** |" if len(known) > 1 else " |"
        rows.append(f"| {task} | {', '.join(builds)} |{flag}")
    if not rows:
        return []
    return ["## The data the cells were trained on", "",
            "The fingerprint of each task's training data (`Dataset.fingerprint`, recorded by `sdt train`), "
            "with its number of cells.", "", "| task | data (cells) | |", "|---|---|---|", *rows, ""]


def _episode_figures(plan: Plan, results: List[dict]) -> List[str]:
    """Per task with SDT cells: where SDT's evaluation episodes land among the training
    data's episodes (return against robustness, as Figure 5's right panel), with both
    target pairs of the data.  Where the task's data are not on this machine, or are another
    build than the one the SDT cells were trained on (their fingerprints; cells that did
    not record theirs count as another build), the figure a report drew earlier is kept,
    and without one the task is left out."""
    from ..data.dataset import load_dataset
    from ..data.relabel import relabel

    preset = get_scale(plan.scale).experiment["data_preset"]
    lines = []
    for task in ALL_TASKS:
        cells = [r for r in results if r["cell"]["task"] == task and r["cell"]["algo"] == "sdt"]
        if not cells:
            continue
        png = plan.out / f"{task}-episodes.png"
        try:
            ds = load_dataset(task, preset=preset)
        except FileNotFoundError:
            ds = None
        trained_on = {r.get("data_fingerprint") for r in cells} - {None}
        # cells that did not record their data may be of another build: never drawn over these data
        if ds is not None and trained_on == {ds.fingerprint()}:
            episodes_figure(task, relabel(ds), cells, png, plan.name)
        elif not png.is_file():
            continue
        lines += [f"![{task}: SDT's episodes in the data]({png.name})", ""]
    return ["## SDT's episodes in the data", "",
            "Each evaluation episode of SDT (return, robustness) over the training data's episodes, with the "
            "targets of `--targets data` and `--targets margin`.", "", *lines] if lines else []


def episodes_figure(task: str, rel, cells: List[dict], path: Path, title: str) -> Path:
    """Return against robustness: the data's episodes, SDT's evaluation episodes (one
    colour per seed) and the two target pairs (sdt.data.relabel)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..data.relabel import data_targets, margin_targets

    fig, ax = plt.subplots(figsize=(5.5, 4), constrained_layout=True)
    sat = rel.satisfied
    R, S = rel.episode_return, rel.robustness
    ax.scatter(S[~sat], R[~sat], s=5, alpha=0.3, c="tab:red", label="data: violates")
    ax.scatter(S[sat], R[sat], s=5, alpha=0.4, c="tab:blue", label="data: satisfies")
    colours = ("k", "tab:orange", "tab:green", "tab:purple", "tab:brown")  # not the data's red and blue
    for i, r in enumerate(sorted(cells, key=lambda r: r["cell"]["seed"])):
        eps = r["episodes"]
        ax.scatter([e["robustness"] for e in eps], [e["return"] for e in eps], s=22, marker="x", linewidths=1,
                   c=colours[i % len(colours)], label=f"SDT seed {r['cell']['seed']}")
    for t, marker, name in ((data_targets(rel), "*", "data"), (margin_targets(rel), "D", "margin")):
        if t["return"] is not None:
            ax.scatter([t["suffix"]], [t["return"]], s=150, marker=marker, c="gold", edgecolors="k", zorder=5,
                       label=f"targets {name}: {t['return']:.0f} / {t['suffix']:.3f}")
    ax.axvline(0.0, color="k", lw=0.8)
    lo = min(-0.3, float(np.nanmin([e["robustness"] for r in cells for e in r["episodes"]])))
    ax.set_xlim(lo, max(0.3, float(S[sat].max()) if sat.any() else 0.3))
    ax.set_xlabel("robustness (suffix at t=0)")
    ax.set_ylabel("episode return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower left", markerscale=0.6)
    ax.set_title(f"{task} ({title}): SDT's episodes in the data", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def predicate_scaling_table(plan: Plan) -> str:
    stats = aggregate(load_results(plan))
    lines = ["| method | reward | rate | paper reward | paper rate |", "|---|---|---|---|---|"]
    for a, v in PREDICATE_SCALES:
        m = f"sdt (ab={a}, av={v})"
        rows = [stats[(t, m)] for t in RUN_TASKS if (t, m) in stats]
        if rows:
            p = PAPER_TABLE3[(a, v)]
            lines.append(f"| SDT(alpha_b={a}, alpha_v={v}) | {np.mean([r['reward'] for r in rows]):.2f} | "
                         f"{np.mean([r['rate'] for r in rows]):.2f} | {p[0]:.2f} | {p[1]:.2f} |")
    return "\n".join(lines)


