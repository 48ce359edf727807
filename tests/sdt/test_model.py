"""SDT model, training windows, trainer and evaluator."""

import json

import numpy as np
import pytest
import torch
from sdt.algos.conditioning import reward_prefix, shifted_prefix
from sdt.algos.model import DecisionTransformer, ModelConfig, sample_tanh_gaussian, sdt_loss, tanh_gaussian_log_prob
from sdt.algos.registry import ALGOS
from sdt.algos.sequences import Normalizer, Sequences
from sdt.data.relabel import relabel
from sdt.data.tasks import get_task
from sdt.evaluate import EvalConfig, ended_early, evaluate, load_policy, suffix_schedule
from sdt.io import load_checkpoint
from sdt.train import TrainConfig, train
from sdt_testdata import synthetic_dataset

torch.set_num_threads(1)


def tiny_model(tokens=("suffix", "prefix", "rtg"), dropout=0.0):
    return DecisionTransformer(ModelConfig(state_dim=3, act_dim=2, tokens=tokens, context=4, embed=16,
                                           layers=2, heads=2, dropout=dropout, max_timestep=50))


def random_inputs(B=3, K=4, tokens=("suffix", "prefix", "rtg"), seed=0):
    g = torch.Generator().manual_seed(seed)
    cond = {k: torch.randn(B, K, generator=g) for k in tokens}
    return (cond, torch.randn(B, K, 3, generator=g), torch.rand(B, K, 2, generator=g) * 2 - 1,
            torch.arange(K).repeat(B, 1), torch.ones(B, K, dtype=torch.bool))


def test_causal_the_action_at_t_sees_nothing_after_its_state():
    model = tiny_model().eval()
    cond, s, a, ts, valid = random_inputs()
    mean, _ = model(cond, s, a, ts, valid)
    a2, s2 = a.clone(), s.clone()
    a2[:, 2:] = 0.7  # a_t itself and everything later
    s2[:, 3:] = -5.0
    cond2 = {k: v.clone() for k, v in cond.items()}
    cond2["suffix"][:, 3:] = 9.0
    mean2, _ = model(cond2, s2, a2, ts, valid)
    torch.testing.assert_close(mean[:, :3], mean2[:, :3])
    assert not torch.allclose(mean[:, 3], mean2[:, 3])  # step 3 does see its own state and tokens


def test_left_padding_is_invisible():
    model = tiny_model().eval()
    cond, s, a, ts, valid = random_inputs()
    valid[:, :2] = False
    mean, _ = model(cond, s, a, ts, valid)
    s[:, :2], a[:, :2] = 100.0, -1.0
    for v in cond.values():
        v[:, :2] = 50.0
    mean2, _ = model(cond, s, a, ts, valid)
    torch.testing.assert_close(mean[:, 2:], mean2[:, 2:])


def _reference_forward(model, cond, s, a, ts, valid):
    """The model as first written: every block over every token with one (B, 1, L, L)
    mask (causal, padding invisible, a padded query sees itself), then the state tokens."""
    B, K = s.shape[:2]
    P = model.per_step
    L = K * P
    key_ok = valid.repeat_interleave(P, dim=1)
    mask = ((torch.ones(L, L, dtype=torch.bool).tril() & key_ok[:, None, :]) | torch.eye(L, dtype=torch.bool))[:, None]
    x = model.ln_in(model.embed(cond, s, a, ts))
    for block in model.blocks:
        x = block(x, mask)
    mean, log_std = model.head(model.ln_out(x).view(B, K, P, -1)[:, :, -2]).chunk(2, dim=-1)
    cfg = model.cfg
    return mean, cfg.log_std_min + 0.5 * (cfg.log_std_max - cfg.log_std_min) * (torch.tanh(log_std) + 1)


@pytest.mark.parametrize("padded", [0, 2])
@pytest.mark.parametrize("K", [4, 2])
def test_forward_matches_full_attention_over_all_tokens(padded, K):
    # The fast path (no mask without padding, the last block on the state tokens only)
    # computes the same function as full attention over every token.
    model = tiny_model().eval()
    cond, s, a, ts, valid = random_inputs(K=K)
    valid[1:, :min(padded, K - 1)] = False  # episode starts in two of the three windows
    with torch.no_grad():
        for got, want in zip(model(cond, s, a, ts, valid), _reference_forward(model, cond, s, a, ts, valid)):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_tanh_gaussian_log_prob_matches_torch_transformed_distribution():
    mean, log_std = torch.tensor([[0.3, -1.2]]), torch.tensor([[-0.5, 0.2]])
    a = torch.tensor([[0.5, -0.9]])
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()])
    expected = dist.log_prob(a).sum(-1)
    torch.testing.assert_close(tanh_gaussian_log_prob(mean, log_std, a), expected, atol=1e-5, rtol=1e-5)
    torch.manual_seed(0)
    sample, logp = sample_tanh_gaussian(mean.repeat(5, 1), log_std.repeat(5, 1))
    torch.testing.assert_close(logp, dist.log_prob(sample).sum(-1).reshape(-1), atol=1e-4, rtol=1e-4)


def test_loss_learns_a_conditioned_mapping():
    # Actions are a function of the suffix token: the model must learn to read it.
    torch.manual_seed(0)
    model = tiny_model(tokens=("suffix",))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _step in range(300):
        cond = {"suffix": torch.randn(32, 4)}
        s = torch.randn(32, 4, 3)
        a = torch.tanh(torch.stack([cond["suffix"], -cond["suffix"]], -1)) * 0.9
        batch = {"cond": cond, "states": s, "actions": a, "timesteps": torch.arange(4).repeat(32, 1),
                 "valid": torch.ones(32, 4, dtype=torch.bool)}
        loss, stats = sdt_loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = stats["nll"] if first is None else first
    assert stats["nll"] < first - 2.0
    # The temperature moves towards the target entropy (-act_dim).
    assert stats["temperature"] != pytest.approx(0.1)


def test_shifted_prefix_and_reward_prefix():
    starts, lengths = np.array([0, 3]), np.array([3, 2])
    p = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_array_equal(shifted_prefix(p, starts, 9.0), [9, 1, 2, 9, 4])
    r = np.array([1.0, 2.0, 3.0, 10.0, 20.0])
    np.testing.assert_array_equal(reward_prefix(r, starts, lengths), [0, 1, 3, 0, 10])


def test_windows_are_left_padded_within_episodes():
    ds = synthetic_dataset(lengths=(3, 6))
    rl = relabel(ds, cache=False)
    seqs = Sequences(ds, rl, Normalizer.fit(ds, rl))
    b = seqs.sample(np.random.default_rng(0), 64, 4, ("suffix", "prefix", "rtg"))
    valid, ts = b["valid"].numpy(), b["timesteps"].numpy()
    for v, t in zip(valid, ts):
        n = v.sum()
        assert v[-n:].all() and not v[:-n].any()  # padding on the left only
        np.testing.assert_array_equal(np.diff(t[-n:]), 1)  # consecutive steps of one episode
        assert n == min(4, t[-1] + 1)  # as much history as the episode has, up to K
    # The conditioning values are the relabeling's, scaled.
    norm = seqs.norm
    np.testing.assert_allclose(seqs.cond["suffix"], norm.robustness(rl.suffix))
    np.testing.assert_allclose(seqs.cond["rtg"], rl.returns_to_go / norm.return_scale, rtol=1e-6)


def test_window_inputs_are_the_dataset_rows():
    # The windows hold exactly the rows the sampler drew (oldest first, zero in the
    # padding): checked against plain NumPy indexing of the same draw.
    ds = synthetic_dataset(lengths=(3, 9, 5), seed=2)
    rl = relabel(ds, cache=False)
    seqs = Sequences(ds, rl, Normalizer.fit(ds, rl), episode_weights=np.array([1.0, 2.0, 0.5]))
    tokens, K = ("rtg", "suffix"), 4
    b = seqs.sample(np.random.default_rng(7), 32, K, tokens)
    end = seqs._draw(np.random.default_rng(7), 32)  # the same draw: sample uses the generator only here
    idx = end[:, None] - np.arange(K - 1, -1, -1)
    valid = idx >= seqs.episode_start[end][:, None]
    idx = np.where(valid, idx, end[:, None])
    np.testing.assert_array_equal(b["valid"].numpy(), valid)
    np.testing.assert_array_equal(b["timesteps"].numpy(), np.where(valid, seqs.timesteps[idx], 0))
    for key, table in (("states", seqs.states), ("actions", seqs.actions)):
        assert b[key].dtype == torch.float32
        np.testing.assert_array_equal(b[key].numpy(), np.where(valid[..., None], table[idx], 0.0))
    for t in tokens:
        np.testing.assert_array_equal(b["cond"][t].numpy(), np.where(valid, seqs.cond[t][idx], 0.0))


def test_bc_safe_samples_only_satisfying_episodes():
    ds = synthetic_dataset(lengths=(5,) * 20, violation_rate=0.2, seed=3)
    rl = relabel(ds, cache=False)
    assert 0 < rl.satisfied.sum() < len(rl.satisfied)
    seqs = Sequences(ds, rl, Normalizer.fit(ds, rl), episodes=rl.satisfied)
    ep = np.repeat(np.arange(20), 5)
    assert set(ep[seqs.rows]) == set(np.flatnonzero(rl.satisfied))


def test_weighted_sampling_follows_the_episode_weights():
    from sdt.algos.sequences import robustness_weights

    ds = synthetic_dataset(lengths=(10,) * 4, violation_rate=0.0, seed=5)
    rl = relabel(ds, cache=False)
    w = robustness_weights(np.array([-1.0, 0.0, 0.1, 0.3]), offset=0.3)
    assert w == pytest.approx([1e-3, 0.3, 0.4, 0.6])
    seqs = Sequences(ds, rl, Normalizer.fit(ds, rl), episode_weights=w)
    rows = np.concatenate([seqs._draw(np.random.default_rng(s), 4000) for s in range(5)])
    share = np.bincount(rows // 10, minlength=4) / rows.size
    assert share == pytest.approx(w / w.sum(), abs=0.01)
    with pytest.raises(ValueError, match="weights"):
        Sequences(ds, rl, Normalizer.fit(ds, rl), episode_weights=np.zeros(4))


def test_sdt_trains_weighted_by_default(tmp_path, tiny_data):
    run = train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    meta = json.loads((run / "config.json").read_text())
    assert meta["sampling"] == {"weighted": True, "offset": 0.3}
    run = train(_tiny_cfg(tmp_path / "off", steps=2, weighting="off"), data=tiny_data, progress=False)
    assert json.loads((run / "config.json").read_text())["sampling"]["weighted"] is False
    run = train(_tiny_cfg(tmp_path / "cdt", steps=2, algo="cdt"), data=tiny_data, progress=False)
    assert json.loads((run / "config.json").read_text())["sampling"]["weighted"] is False


def _tiny_cfg(tmp_path, **kw):
    return TrainConfig(task="BallRun", algo=kw.pop("algo", "sdt"), run_dir=str(tmp_path / "run"),
                       steps=kw.pop("steps", 12),
                       batch_size=8, log_every=4, checkpoint_every=6, **kw)


@pytest.fixture
def tiny_data():
    ds = synthetic_dataset(lengths=(20, 30, 25), seed=1, violation_rate=0.0)  # all satisfy the spec
    return get_task("BallRun"), ds, relabel(ds, cache=False)


def test_training_relabels_crashes_as_violations_by_default(tmp_path, monkeypatch):
    """`sdt train` relabels the episodes the env ended early as violations unless told
    `--no-crash-violates`: a drone that flipped inside the circle leaves the satisfying set."""
    from sdt.cli import build_parser, from_args
    from sdt.data.dataset import dataset_path, write_dataset
    from sdt.train import load_training_data

    monkeypatch.setenv("SDT_DATA_DIR", str(tmp_path))  # the relabel cache too
    ds = synthetic_dataset("DroneCircle", lengths=(12, 8, 15), seed=3, violation_rate=0.0)
    end = ds.episode_starts[1] + ds.episode_lengths[1] - 1
    ds.terminals[end], ds.timeouts[end] = True, False  # episode 1 flipped over
    write_dataset(ds, dataset_path("DroneCircle", "flips"))
    parse = build_parser().parse_args
    for argv, satisfied in (([], [True, False, True]), (["--no-crash-violates"], [True, True, True])):
        args = parse(["train", "DroneCircle", "--data-preset", "flips", *argv])
        cfg = from_args(TrainConfig, args)
        _, _, rl = load_training_data(cfg)
        assert cfg.crash_violates == (not argv) and rl.satisfied.tolist() == satisfied


def test_resume_continues_exactly(tmp_path, tiny_data):
    # an interruption at step 6 of 12 (constant rate, so that the 6-step run has the same
    # schedule; a decay is anchored at the last step: the test below resumes into one)
    assert json.loads((train(_tiny_cfg(tmp_path / "d", steps=12), data=tiny_data, progress=False)
                       / "config.json").read_text())["train"]["decay"] == 3  # the cpu scale's quarter
    full = train(_tiny_cfg(tmp_path / "a", decay=0), data=tiny_data, progress=False)
    train(_tiny_cfg(tmp_path / "b", steps=6, decay=0), data=tiny_data, progress=False)
    resumed = train(_tiny_cfg(tmp_path / "b", resume=True, decay=0), data=tiny_data, progress=False)
    a, b = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(resumed / "checkpoint.pt")
    assert a["step"] == b["step"] == 12
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)
    import csv

    logs = [list(csv.DictReader((r / "metrics.csv").read_text().splitlines())) for r in (full, resumed)]
    assert [int(r["step"]) for r in logs[0]] == [4, 8, 12]
    assert [int(r["step"]) for r in logs[1]] == [4, 6, 8, 12]  # the interrupted run logged step 6
    assert logs[0][-1]["nll"] == logs[1][-1]["nll"]  # same losses after the resume


def test_learning_rate_schedule_warms_up_holds_then_decays():
    from sdt.algos.registry import lr_factor

    got = [lr_factor(s, warmup=2, steps=10, decay=4) for s in range(11)]
    np.testing.assert_allclose(got, [0.5, 1, 1, 1, 1, 1, 1, 0.75, 0.5, 0.25, 0.0])
    assert [lr_factor(s, warmup=2, steps=10, decay=0) for s in (0, 9, 50)] == [0.5, 1.0, 1.0]


def test_a_constant_rate_run_resumes_into_its_decay_phase(tmp_path, tiny_data):
    # warmup-stable-decay: 8 steps at a constant rate, resumed with a 4-step decay to 12,
    # is the same run as 12 steps with that decay from the start
    full = train(_tiny_cfg(tmp_path / "a", decay=4), data=tiny_data, progress=False)
    train(_tiny_cfg(tmp_path / "b", steps=8, decay=0), data=tiny_data, progress=False)
    resumed = train(_tiny_cfg(tmp_path / "b", decay=4, resume=True), data=tiny_data, progress=False)
    a, b = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(resumed / "checkpoint.pt")
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)
    const = load_checkpoint(train(_tiny_cfg(tmp_path / "c", decay=0), data=tiny_data, progress=False)
                            / "checkpoint.pt")
    assert any(not torch.equal(a["model"][k], const["model"][k]) for k in a["model"])  # the decay did act
    import csv

    lrs = [float(r["lr"]) for r in csv.DictReader((full / "metrics.csv").read_text().splitlines())]
    assert lrs[-1] < lrs[0]


def test_refuses_to_overwrite_a_run(tmp_path, tiny_data):
    train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    with pytest.raises(FileExistsError):
        train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)


def test_checkpoint_holds_only_tensors_and_plain_data(tmp_path, tiny_data):
    run = train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    ck = torch.load(run / "checkpoint.pt", weights_only=True)  # raises on pickled objects
    meta = json.loads(ck["meta"])
    assert meta["algo"]["name"] == "sdt" and meta["task"] == "BallRun"
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 2


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_every_algorithm_trains_and_loads(tmp_path, tiny_data, algo):
    run = train(_tiny_cfg(tmp_path, algo=algo, steps=3), data=tiny_data, progress=False)
    policy = load_policy(run)
    assert policy.algo.name == algo


def test_suffix_schedules():
    np.testing.assert_array_equal(suffix_schedule("fixed", 0.5, 4), [0.5] * 4)
    np.testing.assert_allclose(suffix_schedule("linear", 0.3, 4), [0.0, 0.1, 0.2, 0.3])
    stats = {"mean": [0.1, 0.2], "max": [0.3, 0.4]}
    np.testing.assert_array_equal(suffix_schedule("mean", 9, 4, stats), [0.1, 0.2, 0.2, 0.2])
    with pytest.raises(ValueError, match="needs"):
        suffix_schedule("max", 9, 4, {})
    with pytest.raises(ValueError, match="unknown schedule"):
        suffix_schedule("bogus", 9, 4)


def test_evaluation_records_match_an_offline_recomputation(tmp_path, tiny_data):
    """Two real BallRun episodes; the metrics must agree with stlrob and the task's rule
    applied to what the rollout saw."""
    import stlrob

    run = train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    res = evaluate(run, EvalConfig(episodes=2, seeds=(0,), workers=1))
    assert [r["episode"] for r in res["episodes"]] == [0, 1]
    for r in res["episodes"]:
        assert r["length"] == 100  # BallRun episodes run to the time limit
        assert r["satisfied"] == (r["robustness"] > 0)
        lo, hi = json.loads((run / "config.json").read_text())["reward_range"]
        assert r["normalized_return"] == pytest.approx((r["return"] - lo) / (hi - lo))
    s = res["summary"]
    assert s["episodes"] == 2 and 0 <= s["rate"] <= 1 and 0 <= s["monitor_share"] < 1
    targets = json.loads((run / "config.json").read_text())["targets"]  # the result names what it asked for
    assert res["targets"] == {"return": targets["return"], "suffix": max(targets["suffix"], 0.05)}
    # Rollouts are reproducible for a seed.
    assert [r["terminated"] for r in res["episodes"]] == [False, False] and s["ended_early"] == 0
    again = evaluate(run, EvalConfig(episodes=2, seeds=(0,), workers=1))
    assert [r["return"] for r in again["episodes"]] == [r["return"] for r in res["episodes"]]
    assert stlrob.compile(get_task("BallRun").spec).signals == ("bndry", "vel")


def test_a_drone_that_flips_ends_early_and_is_counted():
    """A drone flips over under a constant pitching thrust and the env ends its episode
    before the time limit; the episode is still judged by what it flew, and
    ``ended_early`` counts it (from ``terminated``, or for records written before it was
    kept, from a length short of the task's)."""
    import stlrob
    from sdt.data.envs import make_env
    from sdt.data.episodes import run_episode

    task = get_task("DroneCircle")

    class Pitch:
        def reset(self, obs, info):
            pass

        def act(self, obs, info):
            return np.array([1.0, 0.0, -1.0, 0.0])  # rotors at +x and -x: full and least

    env = make_env(task.name, seed=0)
    rec = run_episode(env, task, Pitch(), episode_index=0)
    env.close()
    assert rec.terminated and len(rec.rewards) < task.episode_length
    robustness = stlrob.compile(task.spec).robustness(rec.signals())
    assert robustness > 0  # it flipped inside the boundary: the spec holds on what was flown
    records = [{"terminated": True, "length": 12}, {"terminated": False, "length": 12}, {"length": 299},
               {"length": task.episode_length}]
    assert ended_early(records, task.episode_length) == 2
    assert ended_early(records) == 1  # without the length, only what was recorded


def test_eval_traces_are_the_monitors_inputs(tmp_path, tiny_data, capsys):
    """`sdt eval --traces`: every episode's signals, loadable without pickle; the spec
    recomputed on each trace gives the robustness the results report."""
    import stlrob
    from sdt.cli import main

    run = train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    out, traces = tmp_path / "eval.json", tmp_path / "traces.npz"
    assert main(["eval", str(run), "--episodes", "2", "--seeds", "0,1", "--workers", "1",
                 "--json", str(out), "--traces", str(traces)]) == 0
    res = json.loads(out.read_text())
    with np.load(traces, allow_pickle=False) as z:
        tr = {k: z[k] for k in z.files}
    spec = get_task("BallRun").spec
    assert tuple(tr["names"]) == stlrob.compile(spec).signals == ("bndry", "vel") and str(tr["task"]) == "BallRun"
    assert [(int(s), int(e)) for s, e in zip(tr["seed"], tr["episode"])] == [
        (r["seed"], r["episode"]) for r in res["episodes"]]
    assert tr["lengths"].tolist() == [r["length"] for r in res["episodes"]]
    rows = np.split(tr["signals"], np.cumsum(tr["lengths"])[:-1])
    monitor = stlrob.compile(spec)
    for r, trace, rho in zip(res["episodes"], rows, tr["robustness"]):
        assert trace.shape == (r["length"], 2)
        assert monitor.robustness(trace) == r["robustness"] == rho
    assert "traces" not in res  # the JSON stays plain


def test_align_prints_the_grid_its_rollouts_give(tmp_path, tiny_data, capsys):
    """`sdt align`: every grid point is an evaluation at that target pair (the same
    episodes `sdt eval` rolls out for the seed), and the printed table places each at its
    target return and suffix."""
    from sdt.cli import main

    run = train(_tiny_cfg(tmp_path, steps=2), data=tiny_data, progress=False)
    assert main(["align", str(run), "--suffixes", "0.3,-0.2", "--returns", "50,10", "--episodes", "1",
                 "--seeds", "0", "--workers", "1", "--out", str(tmp_path / "al")]) == 0
    cells = json.loads((tmp_path / "al" / "alignment.json").read_text())["cells"]
    assert [(c["target_return"], c["target_suffix"]) for c in cells] == [(50, 0.3), (50, -0.2), (10, 0.3), (10, -0.2)]
    table = capsys.readouterr().out.splitlines()
    assert table[1] == "| target return | suffix -0.2 | suffix 0.3 |"
    for c in cells:
        s = evaluate(run, EvalConfig(episodes=1, seeds=(0,), workers=1, target_return=c["target_return"],
                                     target_suffix=c["target_suffix"]))["summary"]
        assert s["return"] == c["summary"]["return"] and s["robustness"] == c["summary"]["robustness"]
        row = next(line for line in table if line.startswith(f"| {c['target_return']:g} |")).split(" | ")
        col = 1 if c["target_suffix"] < 0 else 2
        assert row[col].strip(" |") == f"{s['rate']:.2f} / {s['return']:.0f} / {s['robustness']:+.3f}"


def test_safe_suffix_statistics_per_step():
    from types import SimpleNamespace

    from sdt.data.relabel import data_targets
    from sdt.train import safe_suffix_stats

    rl = SimpleNamespace(satisfied=np.array([True, False, True]), suffix=np.array([1.0, 2, 3, 9, 9, 4, np.inf]),
                         episode_return=np.array([10.0, 50.0, 30.0]), robustness=np.array([1.0, 9.0, 4.0]))
    ds = SimpleNamespace(episode_starts=np.array([0, 3, 5]), episode_lengths=np.array([3, 2, 2]))
    stats = safe_suffix_stats(rl, ds)  # the unsafe episode is left out; inf is not a value
    assert stats == {"mean": [2.5, 2.0, 3.0], "max": [4.0, 2.0, 3.0]}
    t = data_targets(rl, top=0.5)
    assert t["return"] == 30.0 and t["episodes"] == 1  # the best half of the satisfying episodes by return
    assert t["suffix"] == 4.0  # ... and the suffix of those same episodes
    many = SimpleNamespace(satisfied=np.ones(6, bool), episode_return=np.array([1.0, 2, 3, 4, 5, 6]),
                           robustness=np.array([0.5, 0.4, 0.3, 0.004, 0.002, 0.03]))
    t = data_targets(many, top=0.5)  # returns 4, 5, 6: median return 5, median suffix 0.004 -> floor
    assert (t["return"], t["suffix"], t["episodes"]) == (5.0, 0.05, 3)
    assert data_targets(many, top=0.5, floor=0.001)["suffix"] == 0.004
    from sdt.evaluate import default_targets

    # a run trained under the former floor (0.01) is evaluated under today's
    assert default_targets(get_task("BallRun"), {"targets": {"return": 5.0, "suffix": 0.01}}) == (5.0, 0.05)
    assert default_targets(get_task("BallRun"), {"targets": {"return": 5.0, "suffix": 0.2}}) == (5.0, 0.2)


def test_margin_targets_come_from_episodes_that_kept_the_margin(tmp_path):
    """`--targets margin` by hand: of the satisfying episodes with suffix >= 0.05 (returns
    1, 2, 3 and 6), the top half by return (3 and 6): median return 4.5, median suffix
    (0.3 + 0.06) / 2.  A run without them recorded reads them off its training data, and
    refuses data that are no longer the run's."""
    from types import SimpleNamespace

    from sdt.data.dataset import write_dataset
    from sdt.data.relabel import margin_targets
    from sdt.errors import CheckpointError
    from sdt.evaluate import default_targets

    rl = SimpleNamespace(satisfied=np.array([True] * 6 + [False]),
                         episode_return=np.array([1.0, 2, 3, 4, 5, 6, 9]),
                         robustness=np.array([0.5, 0.4, 0.3, 0.004, 0.002, 0.06, 0.2]))
    t = margin_targets(rl, top=0.5)
    assert (t["return"], t["suffix"], t["episodes"]) == (4.5, pytest.approx(0.18), 2)
    assert margin_targets(rl, floor=0.6)["return"] is None
    task = get_task("BallRun")
    assert default_targets(task, {"margin_targets": t}, "margin") == (4.5, t["suffix"])
    assert default_targets(task, {"margin_targets": {"return": None}}, "margin") == (task.target_reward,
                                                                                     task.target_suffix)
    ds = synthetic_dataset(lengths=(20, 30, 25, 40), seed=3, violation_rate=0.0)
    for name in ("bndry", "vel"):
        ds.signals[name][:50] += 0.1  # the first two episodes keep a margin
    path = write_dataset(ds, tmp_path / "BallRun-x.hdf5")
    rel = relabel(ds, cache=False)
    meta = {"task": "BallRun", "spec": rel.spec, "train": {"data_preset": "x", "dataset": str(path)},
            "dataset": {"episodes": 4, "transitions": 115}}
    want = margin_targets(rel)
    assert want["episodes"] == 1 and want["return"] == rel.episode_return[1]
    assert default_targets(task, meta, "margin") == (want["return"], want["suffix"])
    with pytest.raises(CheckpointError, match="trained on 3 episodes"):
        default_targets(task, dict(meta, dataset={"episodes": 3, "transitions": 75}), "margin")


def test_periodic_evaluation_is_logged(tmp_path, tiny_data):
    import csv

    from sdt.evaluate import periodic_eval

    run = train(_tiny_cfg(tmp_path, steps=4, eval_every=2), data=tiny_data, progress=False,
                eval_callback=periodic_eval(episodes=1))
    rows = list(csv.DictReader((run / "evals.csv").read_text().splitlines()))
    assert [int(r["step"]) for r in rows] == [2, 4]
    assert all(0.0 <= float(r["rate"]) <= 1.0 for r in rows)
    assert [r["ended_early"] for r in rows] == ["0", "0"]  # BallRun's balls never end early


def test_a_log_gains_a_column_without_losing_its_rows(tmp_path):
    """A run resumed across an upgrade that logs one more key: the earlier rows are kept
    under the widened header, with the new column empty."""
    import csv

    from sdt.train import _append_csv

    log = tmp_path / "evals.csv"
    _append_csv(log, {"step": 2, "rate": 0.5})
    _append_csv(log, {"step": 4, "rate": 0.25})
    _append_csv(log, {"step": 6, "rate": 1.0, "ended_early": 3})
    _append_csv(log, {"step": 8, "rate": 0.0, "ended_early": 0})
    rows = list(csv.DictReader(log.read_text().splitlines()))
    assert [(r["step"], r["rate"], r["ended_early"]) for r in rows] == [
        ("2", "0.5", ""), ("4", "0.25", ""), ("6", "1.0", "3"), ("8", "0.0", "0")]
