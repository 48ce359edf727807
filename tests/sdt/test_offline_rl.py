"""The constrained-optimization baselines (issue 6): BCQ-Lag, BEAR-Lag, CPQ, COptiDICE.

Each loss on tiny batches whose values are worked out by hand, then the agent interface
(update, act, exact resume) and the `sdt train --algo NAME` / `sdt eval` path.
"""

import io
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from sdt.algos import dice
from sdt.algos import offline_rl as orl
from sdt.algos.registry import AGENTS, ALGOS
from sdt.algos.sequences import Normalizer, Sequences
from sdt.data.relabel import relabel
from sdt.data.tasks import get_task
from sdt.evaluate import EvalConfig, evaluate, load_policy
from sdt.io import load_checkpoint
from sdt.train import TrainConfig, train
from sdt_testdata import synthetic_dataset
from torch import nn

torch.set_num_threads(1)
NAMES = ("bcq-lag", "bear-lag", "cpq", "coptidice")


@pytest.fixture(scope="module")
def tiny_data():
    ds = synthetic_dataset(lengths=(20, 30, 25), seed=1, violation_rate=0.3)
    return get_task("BallRun"), ds, relabel(ds, cache=False)


@pytest.fixture(scope="module")
def seqs(tiny_data):
    _, ds, rl = tiny_data
    return Sequences(ds, rl, Normalizer.fit(ds, rl))


def batch_of(seqs, seed=0, n=16):
    return seqs.sample_transitions(np.random.default_rng(seed), n)


# ---------------------------------------------------------------------------- BCQ / BEAR critics


def test_soft_clipped_double_q_target_by_hand():
    # Two transitions, two sampled next actions each.
    r, d = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0])
    q1 = torch.tensor([[1.0, 3.0], [5.0, 0.0]])
    q2 = torch.tensor([[2.0, 1.0], [4.0, 4.0]])
    # 0.75 min + 0.25 max: row 0 -> [1.25, 1.5] -> 1.5; row 1 -> [4.25, 1.0] -> 4.25 (but terminal)
    y = orl.bcq_target(r, d, q1, q2, gamma=0.99, lmbda=0.75)
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.99 * 1.5, 2.0]))


class _StubTwin(nn.Module):
    """Twin critics Q1(s, a) = a_0 and Q2(s, a) = 2 a_0 (ensemble of 2, num_q = 1)."""

    def forward(self, s, a):
        return torch.stack([a[:, 0], 2 * a[:, 0]])


def test_lagrangian_agents_critic_targets_by_hand(seqs):
    agent = AGENTS["bcq-lag"](7, 2, "smoke", seqs)
    agent.cfg = replace(agent.cfg, samples=2)
    agent.critic_target = agent.cost_critic_target = _StubTwin()
    # The target actor proposes these next actions: rows (state 0, sample 0), (0, 1), (1, 0), (1, 1).
    proposals = torch.tensor([[0.5, 0.0], [-1.0, 0.0], [0.2, 0.0], [0.4, 0.0]])
    agent.next_actions = lambda s2: proposals
    s2 = torch.zeros(2, 7)
    rewards, costs, dones = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.0, 1.0])
    y, yc = agent.critic_targets(s2, rewards, costs, dones)
    # Soft-clipped values: 0.5 -> 0.625, -1 -> -1.75, 0.2 -> 0.25, 0.4 -> 0.5; max per state 0.625, 0.5.
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.99 * 0.625, 0.0]))
    torch.testing.assert_close(yc, torch.tensor([0.99 * 0.625, 1.0]))


def test_ensemble_mse_sums_members_and_twin_min_splits_heads():
    qs = torch.tensor([[1.0, 2.0], [3.0, 0.0], [0.0, 5.0], [2.0, 2.0]])  # 4 members: heads of 2
    q1, q2 = orl.twin_min(qs)
    torch.testing.assert_close(q1, torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(q2, torch.tensor([0.0, 2.0]))
    target = torch.tensor([1.0, 1.0])
    # member MSEs: (0 + 1)/2, (4 + 1)/2, (1 + 16)/2, (1 + 1)/2
    assert orl.ensemble_mse(qs, target).item() == pytest.approx(0.5 + 2.5 + 8.5 + 1.0)


def test_vae_loss_and_kl_by_hand():
    a = torch.tensor([[0.5, -0.5]])
    zero, one = torch.zeros(1, 4), torch.ones(1, 4)
    assert orl.vae_loss(a, a, zero, one, beta=0.5).item() == pytest.approx(0.0)
    # KL(N(1, 1) || N(0, 1)) = 0.5 per latent; recon error 0.25 on both dims.
    assert orl.gaussian_kl(one, one).item() == pytest.approx(0.5)
    assert orl.vae_loss(a + 0.5, a, one, one, beta=0.5).item() == pytest.approx(0.25 + 0.5 * 0.5)
    std = torch.full((1, 4), math.e)  # log std = 1: -0.5 (1 + 2 - 0 - e^2) per latent
    assert orl.gaussian_kl(zero, std).item() == pytest.approx(-0.5 * (3 - math.e**2))


# ---------------------------------------------------------------------------- the PID Lagrangian


def test_pid_multiplier_by_hand_and_direction():
    pid = orl.PIDLagrangian((0.1, 0.003, 0.001), threshold=0.0)
    above = torch.ones(4)  # estimated cost 1 > threshold 0
    m1 = pid.step(above).item()  # e = 1, I = 1, D = 1
    assert m1 == pytest.approx(0.1 + 0.003 + 0.001)
    m2 = pid.step(above).item()  # e = 1, I = 2, D = 0
    assert m2 == pytest.approx(0.1 + 0.006)
    ms = [pid.step(above).item() for _ in range(5)]
    assert all(b > a for a, b in zip([m2] + ms, ms))  # rises while the cost exceeds the threshold
    assert pid.integral.item() == pytest.approx(7.0) and pid.last_error.item() == pytest.approx(1.0)
    below = -torch.ones(4)  # estimated cost -1 < threshold 0
    falling = [pid.step(below).item() for _ in range(10)]
    assert falling[0] == pytest.approx(0.003 * 6)  # e = -1: no P or D term, I = 7 - 1
    assert all(b <= a for a, b in zip(falling, falling[1:])) and falling[-1] < ms[-1]
    assert min(falling) >= 0.0 and falling[-1] == 0.0  # the integral is clipped at 0
    # The threshold is OSRL's per-step conversion of the episode cost limit (0 for d = 0).
    assert orl.qc_threshold(0.0, 0.99, 100) == 0.0
    assert orl.qc_threshold(10.0, 0.99, 100) == pytest.approx(10 * (1 - 0.99**100) / 0.01 / 100)


def test_lagrangian_actor_follows_the_multiplier(seqs):
    """With a large multiplier the actor lowers its cost value; with none it raises Q."""
    b = batch_of(seqs, n=32)
    s = b["states"]

    def values_after(integral):
        torch.manual_seed(0)
        agent = AGENTS["bcq-lag"](7, 2, "smoke", seqs)
        agent.actor.phi = 1.0  # let the actor move far
        agent.pid.integral.fill_(integral)
        agent.pid.threshold.fill_(-1e6)  # every cost exceeds it: the multiplier keeps > 0
        agent.pid.kp = agent.pid.kd = 0.0
        if integral == 0.0:
            agent.pid.ki = 0.0
        a0 = agent.act(s)
        with torch.no_grad():
            before = (agent.critic(s, a0).mean().item(), agent.cost_critic(s, a0).mean().item())
        for _ in range(20):
            agent.update_actor(s)
        a1 = agent.act(s)
        with torch.no_grad():
            after = (agent.critic(s, a1).mean().item(), agent.cost_critic(s, a1).mean().item())
        return before, after

    (q0, _), (q1, _) = values_after(0.0)
    assert q1 > q0  # no penalty: maximize Q
    (_, qc0), (_, qc1) = values_after(1e5)
    assert qc1 < qc0  # a large multiplier: minimize Qc


# ---------------------------------------------------------------------------- BEAR's MMD


def test_mmd_matches_a_brute_force_double_sum():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(2, 3, 2, generator=g), torch.randn(2, 4, 2, generator=g) + 0.5
    for kernel, sigma in (("gaussian", 0.7), ("laplacian", 0.3)):
        def k(u, v, kernel=kernel, sigma=sigma):
            d = ((u - v) ** 2).sum() if kernel == "gaussian" else (u - v).abs().sum()
            return math.exp(-float(d) / (2 * sigma))

        for row in range(2):
            xs, ys = x[row], y[row]
            kxx = sum(k(a, b) for a in xs for b in xs) / 9
            kyy = sum(k(a, b) for a in ys for b in ys) / 16
            kxy = sum(k(a, b) for a in xs for b in ys) / 12
            expected = math.sqrt(kxx + kyy - 2 * kxy + 1e-6)
            assert orl.mmd(x, y, kernel, sigma)[row].item() == pytest.approx(expected, rel=1e-5)
        # Identical sample sets: MMD^2 = 0 (up to the 1e-6 of BEAR's code).
        assert orl.mmd(x, x.clone(), kernel, sigma).max().item() == pytest.approx(1e-3, abs=1e-5)
        assert (orl.mmd(x, y, kernel, sigma) > 0.05).all()
    with pytest.raises(ValueError, match="kernel"):
        orl.mmd(x, y, "cosine")


def test_bear_alpha_rises_while_mmd_exceeds_its_threshold(seqs):
    torch.manual_seed(0)
    agent = AGENTS["bear-lag"](7, 2, "smoke", seqs)
    s = batch_of(seqs)["states"]
    agent.cfg = replace(agent.cfg, mmd_threshold=-1.0)  # always exceeded
    a0 = agent.log_alpha.item()
    agent.update_actor(s)
    assert agent.log_alpha.item() > a0
    agent.cfg = replace(agent.cfg, mmd_threshold=10.0)  # never reached
    a1 = agent.log_alpha.item()
    agent.update_actor(s)
    assert agent.log_alpha.item() < a1


# ---------------------------------------------------------------------------- CPQ


def test_cpq_target_cuts_the_future_of_unsafe_next_actions():
    r, d = torch.tensor([1.0, 1.0, 1.0]), torch.tensor([0.0, 0.0, 1.0])
    q_next, qc_next = torch.tensor([10.0, 10.0, 10.0]), torch.tensor([0.0, 0.5, 0.0])
    y = orl.cpq_target(r, d, q_next, qc_next, 0.99, torch.tensor(0.0))
    torch.testing.assert_close(y, torch.tensor([1.0 + 9.9, 1.0, 1.0]))


def test_ood_mask_selects_the_top_quarter_of_the_kl():
    kl = torch.arange(8.0).view(2, 4)  # 0..7; the 0.75 quantile is 5.25
    torch.testing.assert_close(orl.ood_mask(kl, 0.75), (kl >= 5.25).float())
    assert orl.ood_mask(kl, 0.75).sum() == 2


def test_cpq_penalty_raises_the_cost_value_of_ood_actions(seqs):
    qc = torch.zeros(1, 2, requires_grad=True)
    qc_ood = torch.zeros(1, 2, 2, requires_grad=True)  # (E, n, B)
    mask = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    loss, ood_value = orl.cpq_cost_critic_loss(qc, torch.ones(2), qc_ood, mask, torch.tensor(2.0), torch.tensor(0.0))
    loss.backward()
    # MSE: 1 -> d/dqc = -1 each; penalty -2 * mean_n,B(mask * qc_ood) -> d/dqc_ood = -2/4 on the OOD one.
    torch.testing.assert_close(qc.grad, torch.tensor([[-1.0, -1.0]]))
    torch.testing.assert_close(qc_ood.grad, torch.tensor([[[-0.5, 0.0], [0.0, 0.0]]]))
    assert loss.item() == pytest.approx(1.0) and ood_value.item() == 0.0

    # In the agent: one step with a large alpha leaves a higher Qc on the OOD actions.
    b = batch_of(seqs, n=32)

    def ood_value_after(log_alpha, penalty_gradient=True):
        torch.manual_seed(0)
        agent = AGENTS["cpq"](7, 2, "smoke", seqs)
        agent.cfg = replace(agent.cfg, penalty_gradient=penalty_gradient)
        agent.log_alpha.fill_(log_alpha)
        s, a, _, c, s2, d = agent.unpack(b)
        torch.manual_seed(1)
        s_rep, a_rep, m = agent.ood_actions(s)
        torch.manual_seed(1)
        agent.update_cost_critic(s, a, c, s2, d)
        with torch.no_grad():
            q = agent.cost_critic(s_rep, a_rep).mean(0).view(m.shape)
        return (q * m).sum() / m.sum(), agent.log_alpha.item()

    high, alpha_high = ood_value_after(5.0)
    low, alpha_low = ood_value_after(-5.0)
    assert high > low
    # kappa_c = 0 and Qc(OOD) > 0 here: the dual step lowers alpha.
    assert alpha_high < 5.0
    # OSRL's code evaluates the penalty with the target network under no_grad: inert.
    assert ood_value_after(5.0, False)[0] == ood_value_after(-5.0, False)[0]


# ---------------------------------------------------------------------------- COptiDICE


def test_f_divergences_and_their_conjugates_by_hand():
    e = torch.tensor([-0.5, 1.0])  # alpha = 0.5: e / alpha = [-1, 2]
    w = dice.optimal_w(e, 0.5, "softchi")
    torch.testing.assert_close(w, torch.tensor([math.exp(-1), 3.0]))
    f, _ = dice.f_divergence("softchi")
    torch.testing.assert_close(f(torch.tensor([1.0, 3.0, math.exp(-1)])),
                               torch.tensor([0.0, 2.0, math.exp(-1) * -2 + 1]), atol=1e-6, rtol=1e-6)
    # w* e - alpha f(w*) = alpha f*(e / alpha): f*(y) = e^y - 1 (y < 0), y^2 / 2 + y (y >= 0).
    term = dice.nu_objective(e, w, 0.5, "softchi")
    torch.testing.assert_close(term, 0.5 * torch.tensor([math.exp(-1) - 1, 2.0 + 2.0]))
    # chi^2: w* = max(0, y + 1), f(w) = (w - 1)^2 / 2; at y = -2, w* = 0 and the term is -alpha / 2.
    e2 = torch.tensor([-1.0, 0.5])  # y = [-2, 1]
    w2 = dice.optimal_w(e2, 0.5, "chi2")
    torch.testing.assert_close(w2, torch.tensor([0.0, 2.0]))
    torch.testing.assert_close(dice.nu_objective(e2, w2, 0.5, "chi2"), torch.tensor([-0.25, 1.0 - 0.25]))
    # KL: f(x) = x log x, (f')^-1(y) = e^(y - 1).
    torch.testing.assert_close(dice.optimal_w(torch.tensor([0.5]), 0.5, "kl"), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="f-divergence"):
        dice.f_divergence("hellinger")


def test_advantage_and_cost_upper_bound_by_hand():
    e = dice.advantage(torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]),
                       nu_s=torch.tensor([0.5, 0.5]), nu_next=torch.tensor([2.0, 2.0]), lam=torch.tensor(3.0),
                       gamma=0.9)
    torch.testing.assert_close(e, torch.tensor([1 - 3 + 1.8 - 0.5, 1 - 0 + 0 - 0.5]))
    ell = torch.tensor([0.0, math.log(3.0)])  # tau = 1: softmax [1/4, 3/4], times B = 2
    w, costs = torch.tensor([1.0, 2.0]), torch.tensor([1.0, 1.0])
    v, kl, bound = dice.cost_upper_bound(ell, torch.tensor(1.0), w, costs)
    torch.testing.assert_close(v, torch.tensor([0.5, 1.5]))
    expected_kl = ((0.5 * math.log(0.5) - 0.5 + 1) + (1.5 * math.log(1.5) - 1.5 + 1)) / 2
    assert kl.item() == pytest.approx(expected_kl)
    assert bound.item() == pytest.approx((0.5 * 1 + 1.5 * 2) / 2)  # above the plain mean(w c) = 1.5
    # A high temperature gives uniform weights: the plain estimate and KL 0.
    v, kl, bound = dice.cost_upper_bound(ell, torch.tensor(1e6), w, costs)
    assert kl.item() == pytest.approx(0.0, abs=1e-6) and bound.item() == pytest.approx(1.5, rel=1e-5)


def test_coptidice_lambda_follows_the_cost_estimate(seqs):
    b = batch_of(seqs)
    torch.manual_seed(0)
    agent = AGENTS["coptidice"](7, 2, "smoke", seqs)
    lam0 = agent.lam.item()
    agent.update({**b, "costs": torch.ones_like(b["costs"])})  # cost estimate > kappa = 0
    assert agent.lam.item() > lam0
    agent.qc_threshold.fill_(100.0)  # a generous limit: the estimate is below it
    lam1 = agent.lam.item()
    agent.update({**b, "costs": torch.zeros_like(b["costs"])})
    assert 0.0 <= agent.lam.item() < lam1


def test_coptidice_initial_states_are_the_episodes_first_states(seqs, tiny_data):
    agent = AGENTS["coptidice"](7, 2, "smoke", seqs)
    _, ds, _ = tiny_data
    first = seqs.states[ds.episode_starts]
    np.testing.assert_array_equal(agent.init_states.numpy(), first)
    assert "init_states" not in agent.state_dict()  # rebuilt from the data, not saved


def test_time_limit_ends_stop_the_bootstrap_of_coptidice_only(seqs, tiny_data):
    _, ds, _ = tiny_data
    last = ds.episode_starts + ds.episode_lengths - 1  # timeouts, no terminals in this data
    flags = orl.EpisodeEnds(seqs)(torch.from_numpy(seqs.next_states)).numpy()
    np.testing.assert_array_equal(np.flatnonzero(flags), last)
    rows = np.array([0, last[0], last[1], 5])
    b = {k: torch.from_numpy(v[rows]) for k, v in (("states", seqs.states), ("actions", seqs.actions),
         ("rewards", seqs.rewards), ("costs", seqs.costs), ("next_states", seqs.next_states),
         ("dones", seqs.terminals))}
    d_dice = AGENTS["coptidice"](7, 2, "smoke", seqs).unpack(b)[-1]
    torch.testing.assert_close(d_dice, torch.tensor([0.0, 1.0, 1.0, 0.0]))
    d_bcq = AGENTS["bcq-lag"](7, 2, "smoke", seqs).unpack(b)[-1]
    torch.testing.assert_close(d_bcq, torch.zeros(4))  # Q methods bootstrap over time limits


# ---------------------------------------------------------------------------- the interface


@pytest.mark.parametrize("name", NAMES)
def test_update_and_act(seqs, name):
    torch.manual_seed(0)
    agent = AGENTS[name](7, 2, "cpu", seqs)
    for seed in range(2):
        stats = agent.update(batch_of(seqs, seed))
    assert stats and all(isinstance(v, float) and math.isfinite(v) for v in stats.values())
    assert int(agent.updates) == 2
    states = torch.from_numpy(seqs.states[:9])
    a = agent.act(states)
    assert a.shape == (9, 2) and a.abs().max() <= 1.0 and not a.requires_grad
    torch.testing.assert_close(agent.act(states), a, rtol=0, atol=0)  # deterministic
    rebuilt = AGENTS[name](7, 2, "cpu", None)  # as the evaluator rebuilds it
    rebuilt.load_state_dict(agent.state_dict())
    torch.testing.assert_close(rebuilt.act(states), a, rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_optimizer_state_round_trip_continues_bitwise(seqs, name):
    torch.manual_seed(0)
    a = AGENTS[name](7, 2, "smoke", seqs)
    for seed in range(3):
        a.update(batch_of(seqs, seed))
    buf = io.BytesIO()
    torch.save({"model": a.state_dict(), "optimizer": a.optimizer_state()}, buf)
    buf.seek(0)
    ck = torch.load(buf, weights_only=True)  # only tensors and plain Python types
    b = AGENTS[name](7, 2, "smoke", seqs)
    b.load_state_dict(ck["model"])
    b.load_optimizer_state(ck["optimizer"])
    rng_state = torch.get_rng_state()
    stats_a = [a.update(batch_of(seqs, seed)) for seed in range(3, 6)]
    torch.set_rng_state(rng_state)
    stats_b = [b.update(batch_of(seqs, seed)) for seed in range(3, 6)]
    assert stats_a == stats_b
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=0, atol=0, msg=k)


def test_algos_are_registered_as_agents():
    for name in NAMES:
        assert ALGOS[name].kind == "agent" and ALGOS[name].tokens == () and name in AGENTS
    with pytest.raises(ValueError, match="scale"):
        AGENTS["cpq"](7, 2, "huge", None)


def _cfg(tmp_path, name, **kw):
    return TrainConfig(task="BallRun", algo=name, run_dir=str(tmp_path / name), batch_size=8, log_every=2,
                       checkpoint_every=3, threads=1, **kw)


@pytest.mark.parametrize("name", NAMES)
def test_train_resume_and_load(tmp_path, tiny_data, name):
    full = train(_cfg(tmp_path / "a", name, steps=6), data=tiny_data, progress=False)
    train(_cfg(tmp_path / "b", name, steps=3), data=tiny_data, progress=False)
    resumed = train(_cfg(tmp_path / "b", name, steps=6, resume=True), data=tiny_data, progress=False)
    ca, cb = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(resumed / "checkpoint.pt")
    assert ca["step"] == cb["step"] == 6
    for k in ca["model"]:
        torch.testing.assert_close(ca["model"][k], cb["model"][k], rtol=0, atol=0, msg=k)
    policy = load_policy(resumed)
    assert policy.algo.name == name and policy.context == 1
    obs = tiny_data[1].observations[:4]
    act = policy.learner.module.act(torch.from_numpy(policy.norm.states(obs)))
    assert act.shape == (4, 2) and act.abs().max() <= 1


def test_evaluator_rolls_an_agent_out(tmp_path, tiny_data):
    run = train(_cfg(tmp_path, "bcq-lag", steps=2), data=tiny_data, progress=False)
    res = evaluate(run, EvalConfig(episodes=1, seeds=(0,), workers=1), progress=False)
    (r,) = res["episodes"]
    assert res["algo"] == "bcq-lag" and r["length"] == 100 and math.isfinite(r["return"])
