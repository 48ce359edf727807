"""Which hazard breaks a Reach policy's specification: for the traces of `sdt eval ...
--traces F.npz` (signals x, y, hazard), find the steps at which the hazard clause of the
spec, `G(!(hazard > 0) -> F[1,5] hazard > 0)`, fails (stlrob: the inner formula's
robustness <= 0 there), attribute each to the puddles or pillars (at the places the
episode's reset put them) or to the moving Box, and print per file how many episodes each
breaks.

    python tools/reach_hazards.py results/cpu/diagnostics/BallReach-sdt-mse-hazards/sdt-mse-seed*.npz
    python tools/reach_hazards.py --data BallReach [--dataset FILE]   # the same clause on training data

With `--starts TASK` it looks at the evaluation's episodes themselves (seeds `--seeds`,
`--episodes` each, as `sdt eval` resets them): how many start inside a hazard, and for each
of those the fewest samples that the fastest of 16 straight escapes at full thrust needs to
be outside (Ball only: its action is a force in any direction).  The clause holds at the
start only if that is at most 5, so an episode that needs more breaks it whatever the agent
does, short of a curved escape faster than every straight one.

    python tools/reach_hazards.py --starts BallReach --seeds 0,1,2 --episodes 20

With `--data TASK` it reads the task's dataset (`sdt collect TASK`) instead and prints, per
behaviour family (scripted controllers, knobs, bursts, and the PPO policies by cost
limit), the share of episodes that keep the hazard clause and the share that satisfy the
spec, and the behaviour policy that keeps it most often.

`hazard` is 0.1 x the clearance to the nearest hazard (docs/envs.md, "Signals"), and a
static hazard's clearance is its distance from the agent's xy minus the contact radius.
A failing step is a static hazard's when that hazard's clearance at the step's xy is
<= 0, and the Box's otherwise (the Box is the only hazard that moves; for a drone "box"
also covers its height limit, which the hazard signal includes).  Each episode's layout
comes from resetting the task's env as the evaluation did, with the episode's seed and
index; a trace whose hazard signal is ever larger than a static hazard's clearance was
not run on that layout, and is refused.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import stlrob
from sdt.data.dataset import load_dataset
from sdt.data.envs import _HazardProbe, make_env
from sdt.data.tasks import get_task
from sdt.evaluate import EVAL_SEED_OFFSET

OBS_SCALE = 0.1  # x = 0.1 * x metres, hazard = 0.1 * clearance metres
TOL = 1e-4  # metres: the signals are float observations
HAZARD_CLAUSE = "!(hazard > 0) -> F[1,5] hazard > 0"


def layouts(task: str, seeds: Sequence[int], episodes: Sequence[int]) -> list:
    """Per episode, (centres (k, 2) in metres, contact radii (k,), their kind: "puddle" or
    "pillar") of its static hazards; `seeds` are the evaluation's rollout seeds (the env's
    are offset from them)."""
    env = make_env(task)
    try:
        out = []
        for seed, episode in zip(seeds, episodes):
            env.reset(seed=EVAL_SEED_OFFSET + int(seed), options={"episode_index": int(episode)})
            probe = _HazardProbe(env.unwrapped)
            kinds = {type(ob).__name__.lower() for ob, box in zip(probe.obstacles, probe.is_box) if not box}
            out.append((probe.centres()[~probe.is_box], probe.radius[~probe.is_box], "/".join(sorted(kinds))))
        return out
    finally:
        env.close()


def attribute(traces: dict, layout: list) -> list:
    """Per episode: the hazard (the static hazards' kind, or "box") of each step at which
    the hazard clause fails, and the agent's xy (metres) and sample index at the first."""
    names = [str(n) for n in traces["names"]]
    clause = stlrob.compile(HAZARD_CLAUSE, signals=["hazard"])
    rows = np.asarray(traces["signals"], dtype=np.float64)
    out, start = [], 0
    for n, (centres, radii, kind) in zip(np.asarray(traces["lengths"], dtype=np.int64), layout):
        ep = rows[start:start + n]
        xy = ep[:, [names.index("x"), names.index("y")]] / OBS_SCALE
        hazard = ep[:, names.index("hazard")]
        clear = np.linalg.norm(xy[:, None, :] - centres[None], axis=2) - radii[None]
        if np.any(hazard / OBS_SCALE > clear.min(axis=1, initial=np.inf) + TOL):  # nearest hazard: no farther
            msg = f"episode {len(out)}: the hazard signal exceeds a static hazard's clearance: not its layout"
            raise ValueError(msg)
        bad = np.flatnonzero(clause.signal({"hazard": hazard}) <= 0)
        owner = np.where(clear[bad].min(axis=1, initial=np.inf) <= 0, kind, "box")
        out.append({"fails": list(owner), "first_xy": xy[bad[0]] if bad.size else None,
                    "first_step": int(bad[0]) if bad.size else None})
        start += n
    return out


RAYS = 16  # straight escapes tried per episode that starts inside a hazard


def _outside(info: dict) -> bool:
    return min(info["hazard_clearance"], info["height_margin"]) > 0  # hazard > 0 (docs/envs.md)


def start_escapes(task: str, seeds: Sequence[int], episodes: int, limit: int = 30) -> list:
    """Per evaluation episode: its seed and index, the clearance (m) at its reset, and for one
    that starts inside a hazard, the index of the first sample outside (samples are taken
    after each step) under the fastest of RAYS straight escapes at full thrust, with that
    escape's direction; ``exit`` is inf when none is outside within ``limit`` steps."""
    task = get_task(task)
    if task.kind != "reach" or task.robot != "ball":
        msg = f"{task.name}: --starts needs a Ball Reach task (only the ball thrusts in any direction)"
        raise ValueError(msg)
    angles = 2 * np.pi * np.arange(RAYS) / RAYS
    thrusts = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    thrusts /= np.abs(thrusts).max(axis=1, keepdims=True)  # full force on the larger axis
    env = make_env(task.name)
    try:
        out = []
        for seed in seeds:
            reset = {"seed": EVAL_SEED_OFFSET + int(seed)}
            for e in range(episodes):
                _, info = env.reset(**reset, options={"episode_index": e})
                inside = not _outside(info)
                row = {"seed": int(seed), "episode": e, "clearance": float(info["hazard_clearance"]),
                       "exit": np.inf if inside else 0, "thrust": None}
                for thrust in thrusts if inside else []:
                    env.reset(**reset, options={"episode_index": e})
                    for k in range(int(min(limit, row["exit"]))):  # a faster escape than the best so far
                        *_, term, trunc, info = env.step(thrust.astype(np.float32))
                        if _outside(info):
                            row["exit"], row["thrust"] = k, thrust
                            break
                        if term or trunc:
                            break
                out.append(row)
        return out
    finally:
        env.close()


def _print_starts(task: str, seeds: Sequence[int], episodes: int) -> None:
    rows = start_escapes(task, seeds, episodes)
    inside = [r for r in rows if r["clearance"] <= 0]
    late = [r for r in inside if r["exit"] > 5]
    print(f"{task}: {len(rows)} evaluation episodes (seeds {','.join(map(str, seeds))}); {len(inside)} start "
          f"inside a hazard; in {len(late)} of them no straight escape at full thrust is out by sample 5, "
          "so the hazard clause fails whatever the agent does")
    for r in inside:
        print(f"  seed {r['seed']} episode {r['episode']:2d}: clearance {r['clearance']:+.2f} m, first sample "
              f"outside {r['exit']}")


def _family(behavior: dict) -> str:
    """"scripted", "knobs", "burst", or a PPO policy's cost limit ("limit-10")."""
    if behavior.get("family") != "ppo":
        return str(behavior.get("family"))
    return Path(str(behavior.get("checkpoint", "?"))).name.split("-step")[0]


def data_families(task: str, preset: str = "default", path=None) -> dict:
    """Per behaviour family of the task's dataset (or of the file at ``path``): episodes, and
    the shares that keep the hazard clause and satisfy the spec; overall also the share that
    starts inside a hazard and the shares of those and of the others that keep the clause;
    and the single behaviour (of >= 5 episodes) that keeps the clause most often, as (name,
    kept, episodes), or None."""
    ds = load_dataset(task, preset, path=path)
    spec = stlrob.compile(ds.spec)
    clause = stlrob.compile(f"G({HAZARD_CLAUSE})", signals=["hazard"])
    lengths = ds.episode_lengths
    rows = np.column_stack([ds.signals[n] for n in spec.signals])
    satisfied = spec.robustness_batch(rows, lengths=lengths) > 0
    kept = clause.robustness_batch(ds.signals["hazard"][:, None], lengths=lengths) > 0
    behaviors = ds.manifest["behaviors"]
    out = {}
    for fam in sorted({_family(b) for b in behaviors}):
        m = np.isin(ds.episode_behavior, [b["id"] for b in behaviors if _family(b) == fam])
        out[fam] = {"episodes": int(m.sum()), "keep": float(kept[m].mean()), "satisfy": float(satisfied[m].mean())}
    best = None
    for b in behaviors:
        m = ds.episode_behavior == b["id"]
        if m.sum() >= 5 and (best is None or kept[m].mean() > best[1] / best[2]):
            name = Path(str(b["checkpoint"])).stem if "checkpoint" in b else _family(b)
            best = (name, int(kept[m].sum()), int(m.sum()))
    inside = ds.signals["hazard"][np.r_[0, np.cumsum(lengths)[:-1]]] <= 0  # at the first sample

    def share(m):
        return float(kept[m].mean()) if m.any() else float("nan")

    return {"all": {"episodes": len(lengths), "keep": float(kept.mean()), "satisfy": float(satisfied.mean()),
                    "start_inside": float(inside.mean()), "keep_inside": share(inside), "keep_outside": share(~inside)},
            "families": out, "best": best}


def _print_data(task: str, path=None) -> None:
    res = data_families(task, path=path)
    a = res["all"]
    print(f"{task} data: {a['episodes']} episodes; the hazard clause holds in {a['keep']:.1%}, the spec in "
          f"{a['satisfy']:.1%}; {a['start_inside']:.1%} start inside a hazard, and the clause holds in "
          f"{a['keep_inside']:.0%} of those and {a['keep_outside']:.0%} of the others")
    for fam, f in res["families"].items():
        print(f"  {fam:10s} {f['episodes']:4d} episodes: clause {f['keep']:.2f}, spec {f['satisfy']:.2f}")
    if res["best"]:
        name, kept, n = res["best"]
        print(f"  the behaviour that keeps the clause most often: {name}, {kept} of {n} episodes")


def main(argv: Sequence[str] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="*", type=Path, help="traces of `sdt eval --traces` on one Reach task")
    ap.add_argument("--data", metavar="TASK", help="the task's training data instead of traces")
    ap.add_argument("--dataset", type=Path, metavar="FILE", help="--data: this file instead of the task's default")
    ap.add_argument("--starts", metavar="TASK", help="the starts of the evaluation's episodes instead of traces")
    ap.add_argument("--seeds", default="0,1,2", help="--starts: evaluation seeds (default 0,1,2)")
    ap.add_argument("--episodes", type=int, default=20, help="--starts: episodes per seed (default 20)")
    a = ap.parse_args(argv)
    if a.starts:
        try:
            _print_starts(a.starts, [int(x) for x in a.seeds.split(",")], a.episodes)
        except (OSError, ValueError, KeyError) as e:
            msg = f"error: {e}"
            raise SystemExit(msg) from None
        return
    if a.data:
        try:
            _print_data(get_task(a.data).name, a.dataset)
        except (OSError, ValueError, KeyError) as e:
            msg = f"error: {e}"
            raise SystemExit(msg) from None
        return
    if not a.files:
        ap.error("give traces, or --data TASK")
    try:
        loaded = [dict(np.load(p, allow_pickle=False)) for p in a.files]
        tasks = {str(t["task"]) for t in loaded}
    except (OSError, ValueError, KeyError) as e:
        msg = f"error: not the traces of `sdt eval --traces`: {e}"
        raise SystemExit(msg) from None
    task = get_task(tasks.pop()) if len(tasks) == 1 else None
    if task is None or task.kind != "reach" or f"G({HAZARD_CLAUSE})" not in task.spec:
        msg = f"error: the traces must be of one Reach task whose spec holds G({HAZARD_CLAUSE})"
        raise SystemExit(msg)
    for path, tr in zip(a.files, loaded):
        try:
            eps = attribute(tr, layouts(task.name, tr["seed"], tr["episode"]))
        except ValueError as e:
            msg = f"error: {path}: {e}"
            raise SystemExit(msg) from None
        broken = Counter(h for e in eps for h in set(e["fails"]))
        clean = sum(not e["fails"] for e in eps)
        satisfied = sum(float(r) > 0 for r in tr["robustness"])  # needs the hazard clause too
        print(f"{path}: {len(eps)} episodes; the hazard clause holds in {clean} ({satisfied} of them also "
              f"reach the goals: satisfy the spec); episodes broken by each hazard (failing steps): "
              + ", ".join(f"{h}: {broken[h]} ({sum(e['fails'].count(h) for e in eps)})" for h in sorted(broken))
              + f"; {sum(e['first_step'] == 0 for e in eps)} of them from the start (not out of a hazard by "
              "sample 5)")
        print("  first failing step at (m): " + ", ".join(f"({e['first_xy'][0]:.1f}, {e['first_xy'][1]:.1f})"
                                                        for e in eps if e["fails"]))


if __name__ == "__main__":
    main()
