"""sdt.data.relabel and sdt.data.report: against brute force, to-go sums, cache, claim check."""

import numpy as np
import pytest
from sdt.data.relabel import cache_key, episode_to_go, relabel, relabel_costs, run_lengths
from sdt.data.report import check_claim, write_report
from sdt.data.tasks import get_task, run_spec
from sdt_spec_reference import reference_prefix_suffix, reference_robustness
from sdt_testdata import synthetic_dataset


@pytest.mark.parametrize("task,variant", [("BallRun", "default"), ("CarCircle", "default"),
                                          ("DroneReach", "default"), ("DroneReach", "paper")])
def test_prefix_suffix_match_brute_force(tmp_path, task, variant):
    ds = synthetic_dataset(task, lengths=(1, 6, 13, 9), seed=3)
    spec = get_task(task).spec_for(variant)
    rel = relabel(ds, spec=spec, cache_dir=tmp_path)
    for i in range(ds.num_episodes):
        sl = ds.episode_slice(i)
        sig = {k: v[sl] for k, v in ds.signals.items()}
        pre, suf = reference_prefix_suffix(task, sig, variant)
        np.testing.assert_allclose(rel.prefix[sl], pre, atol=1e-12)
        np.testing.assert_allclose(rel.suffix[sl], suf, atol=1e-12)
        rho = reference_robustness(task, sig, variant)
        assert rel.robustness[i] == pytest.approx(rho, abs=1e-12)
        assert rel.prefix[sl][-1] == rel.suffix[sl][0] == rel.robustness[i]
        assert rel.satisfied[i] == (rho > 0)


def test_to_go_sums(tmp_path):
    ds = synthetic_dataset("BallRun", lengths=(4, 1, 7), seed=5, violation_rate=0.7)
    rel = relabel(ds, cache_dir=tmp_path)
    for i in range(ds.num_episodes):
        sl = ds.episode_slice(i)
        r = ds.rewards[sl].astype(np.float64)
        np.testing.assert_allclose(rel.returns_to_go[sl], np.cumsum(r[::-1])[::-1])
        c = rel.relabeled_cost[sl]
        np.testing.assert_allclose(rel.cost_to_go[sl], np.cumsum(c[::-1])[::-1])
        assert rel.episode_return[i] == pytest.approx(r.sum())
        assert rel.episode_cost[i] == c.sum()
    assert rel.cost_to_go[0] >= rel.cost_to_go[1]
    np.testing.assert_allclose(episode_to_go(np.ones(5), np.array([0, 2]), np.array([2, 3])), [2, 1, 3, 2, 1])


def test_reward_range_over_satisfying_episodes(tmp_path):
    ds = synthetic_dataset("BallCircle", lengths=(6,) * 30, seed=2, violation_rate=0.25)
    rel = relabel(ds, cache_dir=tmp_path)
    assert 0 < rel.satisfied.sum() < 30
    safe = rel.episode_return[rel.satisfied]
    assert rel.reward_range == (safe.min(), safe.max())
    assert rel.normalize_return(safe.max()) == pytest.approx(1.0)


def test_run_lengths_reset_at_episode_starts():
    flags = np.array([1, 1, 0, 1, 1, 1, 1, 0], dtype=bool)
    np.testing.assert_array_equal(run_lengths(flags, np.array([0])), [1, 2, 0, 1, 2, 3, 4, 0])
    np.testing.assert_array_equal(run_lengths(flags, np.array([0, 4])), [1, 2, 0, 1, 1, 2, 3, 0])


@pytest.mark.parametrize("task", ["BallRun", "BallCircle", "CarReach"])
@pytest.mark.parametrize("rule", ["paper", "exact"])
def test_vectorized_costs_match_task_rule(task, rule):
    t = get_task(task)
    ds = synthetic_dataset(task, lengths=(3, 11, 8, 1, 14, 9), seed=7, violation_rate=0.75)
    got = relabel_costs(ds, rule)
    for i in range(ds.num_episodes):
        sl = ds.episode_slice(i)
        comps = {k: v[sl] for k, v in ds.cost_components.items()}
        comps["cost"] = ds.costs[sl]
        np.testing.assert_array_equal(got[sl], t.relabel_cost(comps, rule=rule))


def test_exact_rule_matches_spec_on_every_episode(tmp_path):
    for task in ("BallRun", "DroneCircle"):
        ds = synthetic_dataset(task, lengths=tuple(range(1, 40)), seed=11, violation_rate=0.8)
        rel = relabel(ds, cost_rule="exact", cache_dir=tmp_path)
        assert np.array_equal(rel.episode_cost == 0, rel.satisfied)


@pytest.mark.parametrize("task", ["DroneCircle", "DroneRun", "AntRun"])
def test_crash_violates_is_the_spec_and_an_alive_clause(tmp_path, task):
    """``crash_violates`` against stlrob on ``phi & G(alive > 0)``, with an ``alive`` signal
    that never binds in flight and is CRASH_ROBUSTNESS at the step that ended the episode;
    episodes that ran to the time limit keep their labels, and the default keeps its key."""
    import stlrob
    from sdt.data.relabel import CRASH_ROBUSTNESS

    ds = synthetic_dataset(task, lengths=(6, 9, 1, 7), seed=2, violation_rate=0.05)
    ends = ds.episode_starts + ds.episode_lengths - 1
    ds.terminals[ends[[1, 2]]], ds.timeouts[ends[[1, 2]]] = True, False  # the env ended two early
    spec = get_task(task).spec
    plain = relabel(ds, cache_dir=tmp_path)
    crash = relabel(ds, cache_dir=tmp_path, crash_violates=True)
    assert crash.crash_violates and not plain.crash_violates
    assert cache_key(ds, spec, "paper") == cache_key(ds, spec, "paper", False) == plain.key != crash.key
    alive = np.where(ds.terminals, CRASH_ROBUSTNESS, 1e6)
    reference = stlrob.compile(f"({spec}) & G(alive > 0)")
    for i in range(ds.num_episodes):
        sl = ds.episode_slice(i)
        sig = {**{k: v[sl] for k, v in ds.signals.items()}, "alive": alive[sl]}
        np.testing.assert_allclose(crash.prefix[sl], reference.prefix(sig), atol=1e-12)
        np.testing.assert_allclose(crash.suffix[sl], reference.suffix(sig), atol=1e-12)
        if i in (0, 3):  # ran to the limit: unchanged
            np.testing.assert_array_equal(crash.suffix[sl], plain.suffix[sl])
            np.testing.assert_array_equal(crash.prefix[sl], plain.prefix[sl])
    assert plain.satisfied[[1, 2]].any()  # a crash that the paper's labels call satisfied
    np.testing.assert_array_equal(crash.satisfied, plain.satisfied & [True, False, False, True])
    again = relabel(ds, cache_dir=tmp_path, crash_violates=True)  # cached under its own key
    assert again.from_cache and again.crash_violates
    np.testing.assert_array_equal(again.suffix, crash.suffix)


def test_cache_hit_and_miss(tmp_path):
    ds = synthetic_dataset("BallRun", lengths=(5, 8), seed=1)
    first = relabel(ds, cache_dir=tmp_path)
    assert not first.from_cache and len(list(tmp_path.glob("BallRun-*.npz"))) == 1
    again = relabel(ds, cache_dir=tmp_path)
    assert again.from_cache and again.key == first.key
    for k in ("prefix", "suffix", "returns_to_go", "relabeled_cost", "cost_to_go", "robustness", "satisfied"):
        np.testing.assert_array_equal(getattr(again, k), getattr(first, k))
    assert again.reward_range == pytest.approx(first.reward_range, nan_ok=True)
    assert not relabel(ds, spec=run_spec(10, 100), cache_dir=tmp_path).from_cache  # spec change
    assert not relabel(ds, cost_rule="exact", cache_dir=tmp_path).from_cache  # rule change
    ds.signals["vel"] = ds.signals["vel"].copy()
    ds.signals["vel"][3] += 1e-9  # data change
    changed = relabel(ds, cache_dir=tmp_path)
    assert not changed.from_cache and changed.key != first.key
    assert len(list(tmp_path.glob("BallRun-*.npz"))) == 4
    path = tmp_path / f"BallRun-{changed.key}.npz"
    path.write_bytes(b"garbage")  # a broken cache file is recomputed, not trusted
    assert not relabel(ds, cache_dir=tmp_path).from_cache
    assert relabel(ds, cache_dir=tmp_path).from_cache
    assert not relabel(ds, cache=False).from_cache
    assert cache_key(ds, "G(vel > 0)", "paper") != cache_key(ds, "G(vel > 1)", "paper")


def test_relabel_rejects_bad_input(tmp_path):
    ds = synthetic_dataset("BallRun", lengths=(5,))
    with pytest.raises(ValueError, match="cost_rule"):
        relabel(ds, cost_rule="nope", cache_dir=tmp_path)
    with pytest.raises(KeyError, match="speed"):
        relabel(ds, spec="G(speed > 0)", cache_dir=tmp_path)


def _episode(bndry_flags):
    f = np.asarray(bndry_flags, dtype=bool)
    return np.where(f, -0.05, 0.05)


def test_claim_check_explains_failures(tmp_path):
    """Circle episodes built to hit each failure mode of the paper's rule."""
    eps = [
        [0, 1, 1, 1, 1, 1, 0, 0, 0],  # 5 violations, recovers: satisfied, paper cost 1
        [0, 0, 0, 0, 0, 0, 0, 1, 1],  # violated at the end: unsatisfied, paper cost 0
        [0, 1, 1, 1, 1, 1, 1, 0, 0],  # 6 violations: both agree (violated, cost > 0)
        [0, 1, 1, 0, 0, 0, 0, 0, 0],  # short violation, recovers: both agree (satisfied, cost 0)
    ]
    ds = synthetic_dataset("BallCircle", lengths=[len(e) for e in eps])
    ds.signals["bndry"] = np.concatenate([_episode(e) for e in eps])
    ds.cost_components["cost_outside_bounds"] = (ds.signals["bndry"] <= 0).astype(np.float32)
    ds.costs = ds.cost_components["cost_outside_bounds"].copy()
    rel = relabel(ds, cache_dir=tmp_path)
    np.testing.assert_array_equal(rel.satisfied, [True, False, False, True])
    paper = check_claim(ds, rel)
    assert paper.agree == 2 and paper.failures == {"five_then_recover": [0], "end_of_episode": [1]}
    exact = check_claim(ds, rel, "exact")
    assert exact.agree == 4 and exact.failures == {}
    ends = ds.episode_starts + ds.episode_lengths - 1
    ds.terminals[ends[[0, 2]]], ds.timeouts[ends[[0, 2]]] = True, False  # the env ended two early
    out = write_report(ds, tmp_path / "rep", cache=False)
    assert out["summary"]["ended_early"] == 2 and out["summary"]["ended_early_satisfying"] == 1
    assert out["png"].stat().st_size > 1000
    text = out["markdown"].read_text()
    assert "| paper | 4 | 2 | 2 |" in text and "| exact | 4 | 4 | 0 |" in text
    assert "five_then_recover" in text and "50.0% | 2 (1) |" in text


def test_spearman_against_a_direct_rank_formula():
    from sdt.data.report import spearman

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50), rng.normal(size=50)
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))  # no ties: plain ranks
    d = ra - rb
    assert spearman(a, b) == pytest.approx(1 - 6 * (d ** 2).sum() / (50 * (50 ** 2 - 1)))
    assert spearman(a, 3 * a + 1) == pytest.approx(1.0) and spearman(a, -a) == pytest.approx(-1.0)
    assert spearman([1, 1, 2, 2], [1, 2, 3, 4]) == pytest.approx(np.corrcoef([0.5, 0.5, 2.5, 2.5], [0, 1, 2, 3])[0, 1])
    assert np.isnan(spearman([1, 2], [2, 1])) and np.isnan(spearman([1, 1, 1], [1, 2, 3]))


def test_target_coverage_counts_the_episodes_that_reach_the_targets():
    """The data report's target section against a count by hand: targets from the top
    20 % of the satisfying episodes by return (returns 5 and 6: median return 5.5, median
    suffix 0.031 floored at 0.05); the unsatisfying episode (return 9) is never counted."""
    from types import SimpleNamespace

    from sdt.data.report import coverage_row, target_coverage

    rl = SimpleNamespace(satisfied=np.array([True] * 6 + [False]),
                         episode_return=np.array([1.0, 2, 3, 4, 5, 6, 9]),
                         robustness=np.array([0.5, 0.4, 0.3, 0.004, 0.002, 0.06, -0.1]))
    c = target_coverage(rl)
    assert (c["targets"]["return"], c["targets"]["suffix"]) == (5.5, 0.05)
    # return >= 5.5: return 6 only (suffix 0.06); suffix >= 0.05: returns 1, 2, 3 and 6
    assert (c["reach_return"], c["largest_margin_at_return"]) == (1, 0.06)
    assert (c["reach_margin"], c["largest_return_at_margin"], c["both"]) == (4, 6.0, 1)
    # margin targets: of returns 1, 2, 3 and 6 (suffix >= 0.05), the top 20 % is return 6 alone
    assert coverage_row(c) == "| 6 / 0.050 | 1, 0.060 | 4, 6 | 1 | 6 / 0.060 (1) |"
    rl.robustness[5] = 0.01  # the best episode loses its margin: nothing does both
    assert target_coverage(rl)["both"] == 0
    none = SimpleNamespace(satisfied=np.zeros(2, bool), episode_return=np.ones(2), robustness=-np.ones(2))
    assert coverage_row(target_coverage(none)) == "| - | - | - | - | - |"
