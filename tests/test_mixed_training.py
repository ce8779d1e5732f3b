"""Mixed-size training (issue 16): one set policy, one rollout per team size, one update over all
of them. On the toy teams: the per-size batches, one update, the pooled loss. On the real
environment, through the CLI: per-size metrics, the policy file of a {2, 3} run, played at N = 4."""

from __future__ import annotations

import csv
import functools
import json
import os

import jax
import numpy as np
import pytest

from algos import ppo, runner
from algos.ppo_config import make_networks_from_config
from algos.rollout_group import MixedSizeGroup
from tests.toy_env import FAST_COMPILE, ToyMixedEnv, fast_jit, tiny_config

T, W = 4, 4  # toy rollout length, worlds per team size
SET_NET = dict(policy_arch="decentralized", set_mixing="pool", set_layers=1)  # the cheapest set arch to compile


@pytest.fixture(scope="module")
def toy():
    env = ToyMixedEnv(sizes=(2, 3), num_envs=W, episode_length=3)
    config = tiny_config(num_envs=2 * W, num_steps=T, update_epochs=1, **SET_NET)
    nets = make_networks_from_config(config, 32)
    group = MixedSizeGroup(env, config, nets, fast_jit)
    env_states, obs = group.reset(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs[0])
    ts_after_rollout, _, _, batch, rollout_metrics = group.rollout(ts, env_states, obs)
    new_ts, metrics = fast_jit(ppo.make_update(config, nets))(ts_after_rollout, batch)
    return dict(env=env, config=config, nets=nets, ts=ts, batch=batch, rollout_metrics=rollout_metrics,
                new_ts=new_ts, metrics=jax.device_get(metrics))


def test_a_mixed_rollout_gives_one_batch_per_team_size(toy):
    batch = toy["batch"]
    assert set(batch) == {2, 3}
    for n, b in batch.items():  # no padding: each size its own robots
        assert b.action.shape == (T, W, 16 * n) and b.reward.shape == (T, W)
        assert b.obs["robots"].shape == (T, W, n, 58) and b.obs["height_scan"].shape == (T, W, n, 24, 12)
        assert b.obs["payload"].shape == (T, W, 6)
    assert not np.allclose(batch[2].action[..., :32].mean(), batch[3].action[..., :32].mean())  # own noise
    m = toy["rollout_metrics"]
    assert np.isclose(m["rollout/reward_mean"], (m["n2/rollout/reward_mean"] + m["n3/rollout/reward_mean"]) / 2)


def test_one_update_over_both_sizes(toy):
    ts, new_ts, metrics = toy["ts"], toy["new_ts"], toy["metrics"]
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(new_ts.params))]
    assert all(changed) and int(new_ts.iteration) == 1
    for name in ("train/loss", "train/policy_loss", "train/value_loss", "train/kl", "train/explained_variance"):
        for prefix in ("", "n2/", "n3/"):
            assert np.isfinite(metrics[prefix + name]), prefix + name
    # pooled KL (equal sample counts: the mean of the sizes') drives the LR; the sizes differ
    np.testing.assert_allclose(metrics["train/kl"], (metrics["n2/train/kl"] + metrics["n3/train/kl"]) / 2, rtol=1e-5)
    assert metrics["n2/train/value_loss"] != metrics["n3/train/value_loss"]
    # one normalizer for every size: each robot of each team is a sample of the per-robot statistics
    assert float(new_ts.normalizer["robots"].count) == T * W * (2 + 3)
    assert float(new_ts.normalizer["payload"].count) == T * W * 2
    robots = np.concatenate([toy["batch"][n].obs["robots"].reshape(-1, 58) for n in (2, 3)])
    np.testing.assert_allclose(new_ts.normalizer["robots"].mean, robots.mean(axis=0), rtol=1e-4, atol=1e-5)


def test_the_pooled_loss_is_the_loss_over_the_concatenated_samples(toy):
    # One size's rollout split 12 : 4 into two "sizes": the sample-weighted loss must equal the loss
    # over all 16 samples (an unweighted mean of the two would not).
    config, nets, ts = toy["config"], toy["nets"], toy["ts"]
    samples = ppo.gae_samples(config, toy["batch"][2])
    flat = jax.tree.map(lambda x: x.reshape(T * W, *x.shape[2:]), samples)
    parts = {0: jax.tree.map(lambda x: x[:12], flat), 1: jax.tree.map(lambda x: x[12:], flat)}
    pooled = fast_jit(ppo.make_pooled_loss(config, nets))
    single = fast_jit(ppo.make_loss(config, nets))
    loss, (aux, by_size) = pooled(ts.params, ts.normalizer, parts, {n: p.advantage for n, p in parts.items()})
    want, want_aux = single(ts.params, ts.normalizer, flat, flat.advantage)
    np.testing.assert_allclose(loss, want, rtol=1e-5)
    for k in ("policy_loss", "value_loss", "kl", "entropy"):
        np.testing.assert_allclose(aux[k], want_aux[k], rtol=1e-5, atol=1e-7)
    unweighted = (by_size[0]["value_loss"] + by_size[1]["value_loss"]) / 2
    assert not np.isclose(unweighted, want_aux["value_loss"], rtol=1e-3)


def test_a_per_robot_policy_refuses_several_team_sizes(toy, tmp_path):
    import scenarios.train as train

    per_robot = tiny_config(num_envs=2 * W)
    with pytest.raises(ValueError, match="needs a team-size-agnostic policy_arch"):
        MixedSizeGroup(toy["env"], per_robot, make_networks_from_config(per_robot, 32), fast_jit)
    with pytest.raises(SystemExit, match=r"^scenarios.train: --robots: mixed-size training \(team sizes \[2, 3\]\) needs a team-size"):
        train.main(["--robots", "2", "3", "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="does not split evenly over the 2 team sizes"):
        train.main(["--policy-arch", "set", "--robots", "2", "3", "--envs", "3", "--out", str(tmp_path / "run")])


TINY_PPO = ["num_steps=4", "num_minibatches=2", "update_epochs=1", "hidden_sizes=32,32", "latent_dim=8",
            "conv_channels=4,4", "set_layers=1", "set_mixing=pool"]


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    """Two iterations of the training CLI on teams of 2 and 3 (one world each), payload 5-45 kg."""
    import scenarios.train as train

    out = str(tmp_path_factory.mktemp("mixed") / "run")
    argv = ["--policy-arch", "decentralized", "--robots", "3", "2", "--envs", "2", "--iterations", "2", "--out", out,
            "--checkpoint-every", "1", "--set", "randomization.payload_mass_range=5,45",
            "--policy-out", out + "_policy_copy"]
    argv += [a for v in TINY_PPO for a in ("--ppo-set", v)]
    with pytest.MonkeyPatch.context() as mp:  # -O0 compiles: compile time dominates this test
        mp.setattr(runner, "train", functools.partial(runner.train, compiler_options=FAST_COMPILE, progress=False))
        _, history = train.main(argv)
    return dict(out=out, history=history)


def test_the_training_cli_logs_every_size_and_records_them(mixed_run):
    from newtoncarry.scenario import load_scenario

    out, history = mixed_run["out"], mixed_run["history"]
    assert [h["iteration"] for h in history] == [1, 2]
    last = history[-1]
    for name in ("rollout/reward_mean", "train/policy_loss", "train/kl", "train/explained_variance"):
        assert np.isfinite(last["n2/" + name]) and np.isfinite(last["n3/" + name]) and np.isfinite(last[name])
    pooled = (last["n2/rollout/reward_mean"] + last["n3/rollout/reward_mean"]) / 2  # one world each
    assert np.isclose(last["rollout/reward_mean"], pooled)
    with open(os.path.join(out, "metrics.csv")) as f:
        columns = next(csv.reader(f))
    for name in ("walk/xy_vel_rmse", "n2/walk/xy_vel_rmse", "n3/walk/xy_vel_rmse", "n3/train/kl", "train/kl"):
        assert name in columns, name
    meta = json.load(open(os.path.join(out, "policy", "policy.json")))
    assert meta["env"]["team_sizes"] == [2, 3] and meta["scenario"]["robots"] == 2
    # --policy-out writes a copy; the run folder keeps its own
    assert json.load(open(os.path.join(out + "_policy_copy", "policy.json"))) == meta
    assert meta["ppo"]["num_envs"] == 2 and meta["progress"]["samples"] == 2 * 4 * 2
    # the policy folder carries its metrics and its one call (no --init-from chain before it)
    [call] = meta["progress"]["calls"]
    assert call["iterations"] == [1, 2] and call["device"] == "cpu" and call["train_loop_s"] > 0
    for policy_dir in (os.path.join(out, "policy"), out + "_policy_copy"):
        with open(os.path.join(policy_dir, "metrics.csv")) as f:
            assert [r["step"] for r in csv.DictReader(f)] == ["1", "2"]
    run = json.load(open(os.path.join(out, "config.json")))["env"]
    assert run["team_sizes"] == [2, 3] and run["envs_per_size"] == [1, 1]
    kwargs, cfg = load_scenario(out)
    assert kwargs["robots"] == [2, 3] and cfg.randomization.payload_mass_range == (5.0, 45.0)


def test_a_policy_from_a_mixed_run_acts_for_a_team_size_it_was_not_trained_on(mixed_run, tmp_path,
                                                                              tiny_policy_dir, monkeypatch):
    from algos.policy_file import load_policy
    from newtoncarry.mdp.observations import observation_shapes
    import scenarios.play as play
    from eval.rollout import policy_env
    import scenarios.train as train
    from algos.run import check_init_policy
    from eval.rollout import policy_env  # what scenarios.play builds its team with

    policy = load_policy(os.path.join(mixed_run["out"], "policy"))
    assert policy.team_sizes == [2, 3]
    rng = np.random.default_rng(0)
    obs = {k: rng.normal(size=(2, *s)).astype(np.float32) for k, s in observation_shapes(4).items()}
    policy.check_observations(obs)
    action = np.asarray(policy.actor()(obs))
    assert action.shape == (2, 64) and np.isfinite(action).all() and np.abs(action).max() > 0
    # scenarios.play --robots 4 builds the policy's scenario (its 5-45 kg payloads) for 4 robots
    # (the simulator itself is stubbed here: building and compiling it costs ~20 s on this CPU)
    monkeypatch.setattr("newtoncarry.env.TeamCarryEnv", lambda cfg: cfg)
    cfg = policy_env(policy, 1, "cpu", robots=4)
    assert cfg.model.team.num_robots == 4 and cfg.randomization.payload_mass_range == (5.0, 45.0)
    check_init_policy(policy, {4: 1, 6: 1})  # --init-from at other sizes: accepted
    # a per_robot policy (N = 2) refuses another N with one line, before any simulator is built
    with pytest.raises(SystemExit, match=r"^play: .*policy for N = 2 robots expects \w+ of shape"):
        play.main(["--policy", tiny_policy_dir, "--robots", "3", "--csv", str(tmp_path / "x.csv")])
    with pytest.raises(SystemExit, match="is a policy for N = 2 robots, this run has --robots 3"):
        train.main(["--robots", "2", "3", "--policy-arch", "set", "--init-from", tiny_policy_dir,
                    "--out", str(tmp_path / "run")])
