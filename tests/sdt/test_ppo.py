"""sdt.data.ppo: GAE by hand, the Lagrange multiplier, a short BallRun run learns."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sdt.data.ppo import FSRL_PID, Lagrange, NumpyPolicy, PPOConfig, RunningNorm, gae, load_checkpoint, train


def test_gae_by_hand():
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 1.0, 1.5])
    g, lam = 0.9, 0.5
    # deltas: 1 + .9*1 - .5 = 1.4 ; 0 + .9*1.5 - 1 = .35 ; 2 + .9*3 - 1.5 = 3.2 (last value 3)
    d = np.array([1.4, 0.35, 3.2])
    adv, ret = gae(r, v, 3.0, g, lam)
    expect = np.array([d[0] + 0.45 * d[1] + 0.45**2 * d[2], d[1] + 0.45 * d[2], d[2]])
    np.testing.assert_allclose(adv, expect)
    np.testing.assert_allclose(ret, expect + v)
    adv1, ret1 = gae(r, v, 0.0, 1.0, 1.0)  # lambda = gamma = 1, terminal: returns are reward-to-go
    np.testing.assert_allclose(ret1, [3.0, 2.0, 2.0])


def test_lagrange_multiplier_follows_cost():
    lag = Lagrange(lr=0.1)
    for _ in range(5):
        lag.update(episode_cost=30.0, limit=10.0)
    assert lag.value == pytest.approx(10.0)  # 5 * 0.1 * 20
    lag.update(episode_cost=0.0, limit=10.0)
    assert lag.value == pytest.approx(9.0)
    for _ in range(20):
        lag.update(0.0, 10.0)
    assert lag.value == 0.0  # projected onto lambda >= 0
    lag.value = 3.0
    assert lag.update(100.0, math.inf) == 0.0  # unconstrained


def test_pid_multiplier_by_hand():
    lag = Lagrange(pid=(0.5, 0.1, 1.0))
    # (episode cost, lambda): e = cost - 10, I <- max(0, I + e), lambda = max(0, .5 e + .1 I + max(0, e - e_prev))
    for cost, expect in ((30.0, 10 + 2 + 20), (30.0, 10 + 4 + 0), (0.0, 0.0), (0.0, 0.0), (15.0, 2.5 + 2.5 + 15)):
        assert lag.update(cost, 10.0) == pytest.approx(expect)
    assert (lag.integral, lag.error) == pytest.approx((25.0, 5.0))
    # the integral is projected at 0: a long safe stretch does not bank credit
    for _ in range(10):
        lag.update(0.0, 10.0)
    assert lag.integral == 0.0
    assert lag.update(10.0, 10.0) == pytest.approx(10.0)  # at the limit: only the derivative, Kd x (0 - (-10))
    assert lag.update(100.0, math.inf) == 0.0  # unconstrained


@pytest.mark.parametrize("pid", [None, FSRL_PID])
def test_interrupted_run_resumes_from_its_last_checkpoint(tmp_path, pid):
    pytest.importorskip("bullet_safety_gym")
    import torch

    cfg = PPOConfig(task="BallRun", cost_limit=10.0, total_steps=600, steps_per_epoch=300, checkpoint_every=300,
                    minibatch=100, update_epochs=2, seed=3, lagrange_pid=pid)
    train(cfg, tmp_path, log=lambda *_: None)
    (tmp_path / "final.pt").unlink()
    (tmp_path / "step-00000600.pt").unlink()  # killed between the checkpoints at 300 and 600
    at300 = load_checkpoint(tmp_path / "step-00000300.pt")
    # resuming a run whose budget is its last checkpoint restores every state exactly
    train(PPOConfig(**{**cfg.__dict__, "total_steps": 300}), tmp_path, log=lambda *_: None, resume=True)
    again = load_checkpoint(tmp_path / "final.pt")
    for k, v in at300["state_dict"].items():
        assert torch.equal(again["state_dict"][k], v), k
    st0, st1 = at300["train_state"], again["train_state"]
    assert st0["numpy_rng"] == st1["numpy_rng"] and st0["lagrange"] == st1["lagrange"] > 0.0
    assert st0["lagrange_pid_state"] == st1["lagrange_pid_state"]
    assert (st0["lagrange_pid_state"][0] > 0.0) == (pid is not None)
    assert torch.equal(st0["torch_rng"], st1["torch_rng"])
    assert torch.equal(st0["opt_pi"]["state"][0]["exp_avg"], st1["opt_pi"]["state"][0]["exp_avg"])
    assert st0["history"] == st1["history"] and len(json.loads(st0["history"])) == 1
    # and a resumed run finishes its budget, its log holding each epoch once
    (tmp_path / "final.pt").unlink()
    hist = train(cfg, tmp_path, log=lambda *_: None, resume=True)
    assert [h.steps for h in hist] == [300, 600] and load_checkpoint(tmp_path / "final.pt")["steps"] == 600
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["steps"] for r in rows] == [300, 600]


def test_running_norm():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (5000, 2))
    n = RunningNorm(2)
    for chunk in np.split(x, 10):
        n.update(chunk)
    np.testing.assert_allclose(n.mean, x.mean(0), rtol=1e-6)
    np.testing.assert_allclose(n.var, x.var(0), rtol=1e-4)


def test_short_ballrun_run_beats_random(tmp_path):
    pytest.importorskip("bullet_safety_gym")
    cfg = PPOConfig(task="BallRun", total_steps=6000, steps_per_epoch=1500, checkpoint_every=3000, seed=1)
    hist = train(cfg, tmp_path, log=lambda *_: None)
    # random actions score about -40 on BallRun (the -0.5 |a| action penalty, no progress)
    assert hist[0].ep_return < 50 and hist[-1].ep_return > 100
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["final.pt", "step-00003000.pt", "step-00006000.pt"]
    ckpt = load_checkpoint(tmp_path / "final.pt")
    assert ckpt["steps"] == 6000 and ckpt["config"]["task"] == "BallRun"
    # the numpy player reproduces the torch policy mean
    import torch
    from sdt.data.ppo import _actor_critic

    ac = _actor_critic(torch, 7, 2, cfg.hidden, cfg.init_log_std).double()
    sd = dict(ckpt["state_dict"])
    ac.load_state_dict(sd)
    player = NumpyPolicy.load(tmp_path / "final.pt")
    obs = np.random.default_rng(0).normal(size=7)
    x = np.clip((obs - sd["obs_mean"].numpy()) / np.sqrt(sd["obs_var"].numpy() + 1e-8), -10, 10)
    with torch.no_grad():
        mu = ac.pi(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(player.mean(obs), mu, atol=1e-12)


def test_export_ships_the_policy_deterministically(tmp_path, monkeypatch):
    """The exported .npz plays the checkpoint's policy (float32 weights) and depends only on
    the weights: exporting twice gives the same bytes; a file without a policy is refused."""
    import torch
    from sdt.data import ppo

    run = tmp_path / "runs" / "limit-inf-seed-0"
    run.mkdir(parents=True)
    ac = ppo._actor_critic(torch, 7, 2, (8, 8), -0.5).double()
    sd = {k: v.detach().clone() for k, v in ac.state_dict().items()}
    sd["obs_mean"] = torch.linspace(-1, 1, 7, dtype=torch.float64)
    sd["obs_var"] = torch.full((7,), 2.0, dtype=torch.float64)
    for steps in (100, 200, 300):
        torch.save({"state_dict": sd, "config": {}, "steps": steps, "stats": {"ep_return": 1.0, "ep_cost": 0.0}},
                   run / f"step-{steps:08d}.pt")
    monkeypatch.setitem(ppo.SWEEPS, "BallRun", ppo.Sweep((math.inf,), 300, 100))
    first = ppo.export("BallRun", tmp_path / "runs", tmp_path / "a")
    assert [p.name for p in first] == ["limit-inf-step-00000100.npz", "limit-inf-step-00000300.npz"]  # every other
    second = ppo.export("BallRun", tmp_path / "runs", tmp_path / "b")
    assert [p.read_bytes() for p in first] == [p.read_bytes() for p in second]
    obs = np.random.default_rng(1).normal(size=(5, 7))
    exported, original = NumpyPolicy.load(first[0]), NumpyPolicy.load(run / "step-00000100.pt")
    np.testing.assert_allclose(exported.mean(obs), original.mean(obs), atol=1e-5)  # float32 weights
    bad = tmp_path / "bad.npz"
    np.savez(bad, obs_mean=np.zeros(7))
    with pytest.raises(ValueError, match="not an exported policy"):
        NumpyPolicy.load(bad)


def test_shipped_policies_load():
    from sdt.data.ppo import SWEEPS, packaged_policies

    for task in SWEEPS:
        for path in packaged_policies(task):
            assert np.all(np.isfinite(NumpyPolicy.load(path).mean(np.zeros(NumpyPolicy.load(path).obs_mean.size))))


def test_sweep_keeps_finished_runs_and_extends_shorter_ones(tmp_path, monkeypatch):
    """A run whose final.pt has the sweep's steps is kept; one that finished short of a
    (since raised) budget resumes from its checkpoints; a missing one starts."""
    import torch
    from sdt.data import ppo

    calls = []

    def fake_train(cfg, out, log=print, resume=False):
        calls.append((cfg.cost_limit, cfg.total_steps, resume))
        Path(out).mkdir(parents=True, exist_ok=True)
        torch.save({"steps": cfg.total_steps}, Path(out) / "final.pt")

    monkeypatch.setattr(ppo, "train", fake_train)
    monkeypatch.setitem(ppo.SWEEPS, "BallRun", ppo.Sweep((math.inf, 0.0, 10.0), 300, 100))
    for limit, steps in ((math.inf, 300), (0.0, 200)):
        run = tmp_path / f"limit-{limit:g}-seed-0"
        run.mkdir()
        torch.save({"steps": steps}, run / "final.pt")
    ppo.train_sweep("BallRun", tmp_path)
    assert calls == [(0.0, 300, True), (10.0, 300, True)]
    calls.clear()
    ppo.train_sweep("BallRun", tmp_path)  # now every run has the budget
    assert calls == []


def test_export_takes_the_sweeps_stride(tmp_path, monkeypatch):
    import torch
    from sdt.data import ppo

    run = tmp_path / "runs" / "limit-inf-seed-0"
    run.mkdir(parents=True)
    sd = {k: v.detach().clone() for k, v in ppo._actor_critic(torch, 7, 2, (8, 8), -0.5).double().state_dict().items()}
    sd["obs_mean"], sd["obs_var"] = torch.zeros(7, dtype=torch.float64), torch.ones(7, dtype=torch.float64)
    for steps in range(100, 700, 100):
        torch.save({"state_dict": sd, "steps": steps, "stats": {}}, run / f"step-{steps:08d}.pt")
    monkeypatch.setitem(ppo.SWEEPS, "BallRun", ppo.Sweep((math.inf,), 600, 100, export_every=3))
    out = tmp_path / "out"
    out.mkdir()
    (out / "limit-inf-step-00000050.npz").write_bytes(b"an earlier export")
    (out / "notes.txt").write_text("not a policy")
    names = [p.name for p in ppo.export("BallRun", tmp_path / "runs", out)]
    assert names == ["limit-inf-step-00000300.npz", "limit-inf-step-00000600.npz"]  # every third, back from the last
    assert sorted(p.name for p in out.iterdir()) == ["index.json", *names, "notes.txt"]


def test_a_run_resumes_only_with_its_own_settings(tmp_path):
    pytest.importorskip("bullet_safety_gym")
    cfg = PPOConfig(task="BallRun", cost_limit=10.0, total_steps=300, steps_per_epoch=300, checkpoint_every=300,
                    minibatch=100, update_epochs=1, seed=3)
    train(cfg, tmp_path, log=lambda *_: None)
    for change in ({"cost_limit": 20.0}, {"seed": 4}, {"lagrange_pid": FSRL_PID}):
        with pytest.raises(ValueError, match=f"{next(iter(change))}=.* there"):
            train(PPOConfig(**{**cfg.__dict__, **change, "total_steps": 600}), tmp_path, resume=True)
    assert load_checkpoint(tmp_path / "final.pt")["steps"] == 300  # a refused resume trains nothing
    # a raised budget (and other bookkeeping) is the same run, continued
    more = PPOConfig(**{**cfg.__dict__, "total_steps": 600, "checkpoint_every": 600, "torch_threads": 2})
    assert [h.steps for h in train(more, tmp_path, log=lambda *_: None, resume=True)] == [300, 600]


def test_the_single_run_command_resumes(tmp_path, capsys):
    pytest.importorskip("bullet_safety_gym")
    from sdt.data.ppo import main

    args = ["BallRun", "--cost-limit", "10", "--seed", "2", "--out", str(tmp_path)]
    main([*args, "--steps", "4000", "--checkpoint-every", "4000"])
    written = (tmp_path / "step-00004000.pt").stat().st_mtime_ns
    main([*args, "--steps", "4000"])  # finished: nothing to do
    assert "already trained to 4000 steps" in capsys.readouterr().out
    main([*args, "--steps", "8000", "--checkpoint-every", "4000"])
    assert "resumed from step-00004000.pt" in capsys.readouterr().out
    assert (tmp_path / "step-00004000.pt").stat().st_mtime_ns == written  # not trained again
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["steps"] for r in rows] == [4000, 8000]
    for steps in ("8000", "12000"):  # finished or not, another limit's run is refused
        with pytest.raises(SystemExit):
            main(["BallRun", "--cost-limit", "20", "--seed", "2", "--out", str(tmp_path), "--steps", steps])
        assert "cost_limit=10.0 there, 20.0 here" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # nor is a run cloned first
        main([*args, "--steps", "8000", "--clone", "3", "--init-log-std", "-1"])
    err = capsys.readouterr().err
    assert "clone_episodes=0 there, 3 here" in err and "init_log_std=-0.5 there, -1.0 here" in err
    with pytest.raises(SystemExit):
        main(["BallRun", "--clone", "-1", "--out", str(tmp_path / "other")])
    assert "clone_episodes (--clone) takes a number of episodes >= 0, got -1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["BallRun", "--dagger", "2", "--out", str(tmp_path / "other")])
    assert "needs clone_episodes (--clone) > 0, got dagger_rounds=2, clone_episodes=0" in capsys.readouterr().err


def test_a_branched_run_continues_the_source_under_its_own_limit(tmp_path):
    """branch() starts a constrained run from an unconstrained run's checkpoint: the same
    weights, optimizer, statistics and steps, a fresh multiplier, and train() continues it."""
    pytest.importorskip("bullet_safety_gym")
    import torch
    from sdt.data.ppo import branch

    src = PPOConfig(task="BallRun", total_steps=300, steps_per_epoch=300, checkpoint_every=300, minibatch=100,
                    update_epochs=1, seed=3, lagrange_pid=FSRL_PID)
    train(src, tmp_path / "inf", log=lambda *_: None)
    source = load_checkpoint(tmp_path / "inf" / "step-00000300.pt")
    source["train_state"]["lagrange"] = 7.0  # what branching must not carry over
    torch.save(source, tmp_path / "inf" / "step-00000300.pt")
    cfg = PPOConfig(**{**src.__dict__, "cost_limit": 0.0, "total_steps": 600})
    first = load_checkpoint(branch(tmp_path / "inf" / "step-00000300.pt", cfg, tmp_path / "zero"))
    assert first["steps"] == 300 and first["config"]["cost_limit"] == 0.0
    assert first["train_state"]["lagrange"] == 0.0 and first["train_state"]["lagrange_pid_state"] == [0.0, 0.0]
    for k, v in source["state_dict"].items():
        assert torch.equal(first["state_dict"][k], v), k
    with pytest.raises(ValueError, match="cost_limit=0.0 there, 5.0 here"):  # the branch is cfg's run
        train(PPOConfig(**{**cfg.__dict__, "cost_limit": 5.0}), tmp_path / "zero", resume=True)
    said = []
    hist = train(cfg, tmp_path / "zero", log=said.append, resume=True)
    assert said[0] == "BallRun limit=0: resumed from step-00000300.pt"
    assert [h.steps for h in hist] == [300, 600] and load_checkpoint(tmp_path / "zero" / "final.pt")["steps"] == 600
    torch.save({"state_dict": {}, "steps": 1}, tmp_path / "policy-only.pt")
    with pytest.raises(ValueError, match="no training state"):
        branch(tmp_path / "policy-only.pt", cfg, tmp_path / "other")


def test_a_branching_sweep_starts_its_constrained_runs_from_the_unconstrained_one(tmp_path, monkeypatch):
    import torch
    from sdt.data import ppo

    calls = []

    def fake_train(cfg, out, log=print, resume=False):
        calls.append((cfg.cost_limit, sorted(p.name for p in Path(out).glob("step-*.pt"))))
        Path(out).mkdir(parents=True, exist_ok=True)
        for steps in range(100, cfg.total_steps + 1, 100):
            torch.save({"steps": steps, "train_state": {"lagrange": 0.0}}, Path(out) / f"step-{steps:08d}.pt")
        torch.save({"steps": cfg.total_steps}, Path(out) / "final.pt")

    monkeypatch.setattr(ppo, "train", fake_train)
    monkeypatch.setitem(ppo.SWEEPS, "BallRun", ppo.Sweep((0.0, math.inf, 10.0), 300, 100, branch=200))
    with pytest.raises(FileNotFoundError, match="limit-inf-seed-0.step-00000200.pt is missing"):
        ppo.train_sweep_run("BallRun", 10.0, tmp_path)
    ppo.train_sweep("BallRun", tmp_path)
    # the unconstrained run first, from scratch; each constrained one from its step 200
    assert calls == [(math.inf, []), (0.0, ["step-00000200.pt"]), (10.0, ["step-00000200.pt"])]
    assert load_checkpoint(tmp_path / "limit-10-seed-0" / "step-00000300.pt")["steps"] == 300
    calls.clear()
    ppo.train_sweep("BallRun", tmp_path)
    assert calls == []
    # a branched run ships only its own checkpoints, after the branch
    sd = {k: v.detach().clone() for k, v in ppo._actor_critic(torch, 7, 2, (8, 8), -0.5).double().state_dict().items()}
    sd["obs_mean"], sd["obs_var"] = torch.zeros(7, dtype=torch.float64), torch.ones(7, dtype=torch.float64)
    for run in ("limit-inf-seed-0", "limit-0-seed-0", "limit-10-seed-0"):
        for steps in (100, 200, 300):
            torch.save({"state_dict": sd, "steps": steps, "stats": {}}, tmp_path / run / f"step-{steps:08d}.pt")
    names = [p.name for p in ppo.export("BallRun", tmp_path, tmp_path / "out", every=1)]
    assert names == ["limit-0-step-00000300.npz", "limit-inf-step-00000100.npz", "limit-inf-step-00000200.npz",
                     "limit-inf-step-00000300.npz", "limit-10-step-00000300.npz"]


def test_the_sweep_command_trains_one_limit_or_refuses(tmp_path, monkeypatch, capsys):
    from sdt.data import ppo

    trained = []
    monkeypatch.setattr(ppo, "train_sweep_run", lambda task, limit, runs: trained.append((task, limit)) or runs)
    monkeypatch.delitem(ppo.SWEEPS, "DroneReach")
    ppo.main(["sweep", "ballrun", "--limit", "10", "--runs", str(tmp_path)])
    assert trained == [("BallRun", 10.0)]
    for args, said in ((["BallRun", "--limit", "3"], "BallRun's sweep has no limit 3"),
                       (["DroneReach"], "DroneReach has no sweep")):
        with pytest.raises(SystemExit):
            ppo.main(["sweep", *args, "--runs", str(tmp_path)])
        assert said in capsys.readouterr().err
    assert trained == [("BallRun", 10.0)]


def test_the_sweep_command_will_not_export_into_site_packages(tmp_path, monkeypatch, capsys):
    """Without --out the export goes to the package's policies folder; when that folder is
    in site-packages the command refuses before training anything, and says what to pass."""
    from sdt.data import ppo

    calls = []
    monkeypatch.setattr(ppo, "train_sweep", lambda task, runs: calls.append("train") or runs)
    monkeypatch.setattr(ppo, "export", lambda task, runs, out: calls.append(("export", out)) or [])
    installed = tmp_path / "lib" / "python3.11" / "site-packages" / "sdt" / "data" / "policies"
    monkeypatch.setattr(ppo, "POLICY_DIR", installed)
    with pytest.raises(SystemExit):
        ppo.main(["sweep", "BallRun", "--runs", str(tmp_path)])
    assert "--out python/sdt/data/policies/BallRun" in capsys.readouterr().err
    assert calls == []
    ppo.main(["sweep", "BallRun", "--runs", str(tmp_path), "--out", str(tmp_path / "out")])
    assert calls == ["train", ("export", str(tmp_path / "out"))]
    monkeypatch.setattr(ppo, "POLICY_DIR", tmp_path / "checkout" / "python" / "sdt" / "data" / "policies")
    ppo.main(["sweep", "BallRun", "--runs", str(tmp_path)])
    assert calls[-1] == ("export", None)


def test_a_cloned_run_starts_from_the_satisfying_scripted_episodes(tmp_path, monkeypatch):
    """clone_episodes: the policy (played by numpy from the checkpoint, with its stored
    statistics) reproduces the kept demonstrations' actions far better than their mean
    does, and the demonstrations are satisfying episodes only."""
    pytest.importorskip("bullet_safety_gym")
    from sdt.data import behavior
    from sdt.data.ppo import scripted_demonstrations

    cfg = PPOConfig(task="BallRun", total_steps=0, clone_episodes=2, clone_steps=800, seed=1)
    said = []
    train(cfg, tmp_path / "run", log=said.append)
    summary = json.loads((tmp_path / "run" / "clone.json").read_text())
    assert summary["kept"] == 2 and summary["tried"] >= 2
    assert said[0].startswith("BallRun limit=inf: cloned 2 satisfying scripted episodes")
    obs, act, again = scripted_demonstrations("BallRun", 2, seed=1)
    assert again["tried"] == summary["tried"] and obs.shape[0] == act.shape[0] == summary["steps"]
    y = np.clip(act, -1, 1)
    mse = float(((NumpyPolicy.load(tmp_path / "run" / "final.pt").mean(obs) - y) ** 2).mean())
    assert mse == pytest.approx(summary["mse"], rel=1e-6)
    assert mse < 0.25 * float(((y - y.mean(0)) ** 2).mean())
    monkeypatch.setattr(behavior, "_robustness", lambda task, signals: -1.0)
    with pytest.raises(RuntimeError, match="only 0 of 3 scripted episodes satisfy"):
        scripted_demonstrations("BallRun", 2, max_tries=3)


def test_dagger_refits_the_clone_on_the_scripted_controllers_labels_of_its_own_states(tmp_path, monkeypatch):
    """dagger_rounds: each round's new states are labelled with the noise-free scripted
    controller's actions (replayed here from a fresh controller), the refit runs over the
    demonstrations and all labels so far, and its reported MSE is the checkpoint's."""
    pytest.importorskip("bullet_safety_gym")
    from sdt.data import behavior, ppo
    from sdt.data.tasks import get_task

    fits = []
    real_fit = ppo._fit_mean
    monkeypatch.setattr(ppo, "_fit_mean", lambda torch, ac, norm, obs, act, steps, seed: fits.append((obs, act)) or
                        real_fit(torch, ac, norm, obs, act, steps, seed))
    cfg = PPOConfig(task="BallRun", total_steps=0, clone_episodes=2, clone_steps=400, dagger_rounds=2,
                    dagger_episodes=1, seed=1)
    said = []
    train(cfg, tmp_path / "run", log=said.append)
    rounds = json.loads((tmp_path / "run" / "clone.json").read_text())["dagger"]
    assert [line.split(":")[1] for line in said[1:3]] == [" DAgger round 1", " DAgger round 2"]
    assert len(fits) == 3 and len(rounds) == 2  # the clone, then one refit per round
    demos = len(fits[0][0])
    for r, (obs, act) in enumerate(fits[1:]):
        new_obs, new_act = obs[len(fits[r][0]):], act[len(fits[r][0]):]
        assert len(new_obs) == rounds[r]["length"] and np.array_equal(obs[:demos], fits[0][0])
        expert = behavior.make_controller(get_task("BallRun"), 0.0, seed=1000 + r)
        expert.knobs = replace(expert.knobs, noise=0.0)
        expert.reset(new_obs[0], {})
        assert np.allclose([expert.act(o, {}) for o in new_obs], new_act)
    obs, act = fits[-1]
    mse = float(((NumpyPolicy.load(tmp_path / "run" / "final.pt").mean(obs) - np.clip(act, -1, 1)) ** 2).mean())
    assert mse == pytest.approx(rounds[-1]["mse"], rel=1e-6)
    with pytest.raises(ValueError, match=r"needs clone_episodes \(--clone\) > 0"):
        PPOConfig(task="BallRun", dagger_rounds=2)


def test_a_run_saved_before_a_setting_existed_resumes_under_its_default(tmp_path):
    from dataclasses import asdict

    from sdt.data import ppo

    old = json.loads(json.dumps(asdict(PPOConfig(task="BallRun")), default=str))
    del old["dagger_rounds"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    ppo._check_same_run(tmp_path / "config.json", PPOConfig(task="BallRun"))
    with pytest.raises(ValueError, match="dagger_rounds=0 there, 2 here"):
        ppo._check_same_run(tmp_path / "config.json", PPOConfig(task="BallRun", clone_episodes=3, dagger_rounds=2))
