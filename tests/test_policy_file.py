"""Compact policy files: a round trip keeps the actor, every bad folder is one clear error, and a
run can start from a policy (fresh optimizer) only when the networks fit."""

from __future__ import annotations

import csv
import json
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos import ppo
from algos.ppo_config import make_networks_from_config
from algos.policy_file import PolicyFileError, init_from, load_policy, save_policy
from tests.toy_env import ToyCarryEnv, tiny_config

CONFIG = tiny_config(num_envs=4)


def _train_state(num_robots=2, seed=0, config=CONFIG):
    env = ToyCarryEnv(num_envs=4, num_robots=num_robots)
    _, obs = env.reset(jax.random.PRNGKey(0))
    networks = make_networks_from_config(config, env.action_dim)
    ts = ppo.init_train_state(jax.random.PRNGKey(seed), config, networks, obs)
    # give the normalizer some statistics so that the round trip has something to keep
    from algos.normalizer import update_normalizer

    ts = ts.replace(normalizer=update_normalizer(ts.normalizer, jax.tree.map(lambda x: x * 3.0 + 1.0, obs)))
    shapes = {k: obs[k].shape[1:] for k in ("proprio", "height_scan")}
    return env, obs, ts, shapes


def _save(tmp_path, num_robots=2, name="p"):
    env, obs, ts, shapes = _train_state(num_robots)
    info = {"num_robots": env.num_robots, "action_dim": env.action_dim}
    path = save_policy(str(tmp_path / name), ts, CONFIG, info, shapes, scenario={"robots": num_robots},
                       progress={"samples_total": 123})
    return path, obs, ts


def test_round_trip_reproduces_the_actor_within_fp16(tmp_path):
    path, obs, ts = _save(tmp_path)
    policy = load_policy(path)
    assert policy.num_robots == 2 and policy.scenario == {"robots": 2}
    assert policy.meta["progress"]["samples_total"] == 123
    want = ppo.make_policy(CONFIG, policy.networks)(ts.params, ts.normalizer, obs)
    got = policy.actor()(obs)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-3)
    for key in ts.normalizer:  # statistics stay float32, exactly
        np.testing.assert_array_equal(policy.normalizer[key].mean, ts.normalizer[key].mean)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(policy.params))
    assert oct(os.stat(os.path.join(path, "policy.msgpack")).st_mode & 0o777) == "0o644"


def test_bad_folders_are_one_clear_error(tmp_path):
    with pytest.raises(PolicyFileError, match="no policy folder"):
        load_policy(str(tmp_path / "missing"))
    path, _, _ = _save(tmp_path)
    os.remove(os.path.join(path, "policy.msgpack"))
    with pytest.raises(PolicyFileError, match="policy.msgpack is missing"):
        load_policy(path)
    path, _, _ = _save(tmp_path, name="corrupt")
    with open(os.path.join(path, "policy.msgpack"), "wb") as f:
        f.write(b"\x00not msgpack")
    with pytest.raises(PolicyFileError, match="does not hold this policy's parameters"):
        load_policy(path)
    path, _, _ = _save(tmp_path, name="badjson")
    with open(os.path.join(path, "policy.json"), "w") as f:
        f.write("{")
    with pytest.raises(PolicyFileError, match="not a readable policy description"):
        load_policy(path)


def test_a_policy_for_another_team_size_is_refused(tmp_path):
    path, _, _ = _save(tmp_path, num_robots=2)
    policy = load_policy(path)
    _, obs3, ts3, _ = _train_state(num_robots=3)
    with pytest.raises(PolicyFileError, match=r"N = 2 robots expects .* this env gives \(3, 24, 12\)"):
        policy.check_observations(obs3)
    with pytest.raises(PolicyFileError, match="does not fit this training run's networks"):
        init_from(ts3, policy, CONFIG)
    # another network width is refused too, with the same message
    other = tiny_config(num_envs=4, hidden_sizes=(8,))
    _, _, ts_other, _ = _train_state(num_robots=2, config=other)
    with pytest.raises(PolicyFileError, match="does not fit"):
        init_from(ts_other, policy, other)


def test_init_from_takes_parameters_and_normalizer_with_a_fresh_optimizer(tmp_path):
    path, _, saved_ts = _save(tmp_path)
    policy = load_policy(path)
    _, _, fresh, _ = _train_state(seed=7)
    started = init_from(fresh, policy, CONFIG)
    for a, b in zip(jax.tree.leaves(started.params), jax.tree.leaves(policy.params)):
        np.testing.assert_array_equal(a, b)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(fresh.params), jax.tree.leaves(policy.params)))
    np.testing.assert_array_equal(started.normalizer["proprio"].mean, saved_ts.normalizer["proprio"].mean)
    adam = started.opt_state[1].inner_state[0]
    assert all(float(jnp.abs(m).max()) == 0.0 for m in jax.tree.leaves(adam.mu))  # fresh moments
    assert int(started.iteration) == int(fresh.iteration)


def test_init_from_actor_only_takes_the_actor_and_normalizer_and_keeps_the_fresh_critic(tmp_path):
    path, _, saved_ts = _save(tmp_path)
    policy = load_policy(path)
    _, _, fresh, _ = _train_state(seed=7)
    started = init_from(fresh, policy, CONFIG, actor_only=True)
    for a, b in zip(jax.tree.leaves(started.params["actor"]), jax.tree.leaves(policy.params["actor"])):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(started.params["critic"]), jax.tree.leaves(fresh.params["critic"])):
        np.testing.assert_array_equal(a, b)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(started.params["critic"]),
                                                    jax.tree.leaves(policy.params["critic"])))
    np.testing.assert_array_equal(started.normalizer["proprio"].mean, saved_ts.normalizer["proprio"].mean)


def test_init_from_with_another_critic_scan_keeps_the_actor_and_starts_the_critic_fresh(tmp_path):
    """A run that moves the critic onto the actor's scan latents continues the policy's actor
    (a policy trained with its own critic CNNs, as every committed one is) and says so."""
    own = tiny_config(num_envs=4, critic_scan="own")
    env, _, ts, shapes = _train_state(config=own)
    path = save_policy(str(tmp_path / "own"), ts, own, {"num_robots": 2, "action_dim": env.action_dim}, shapes)
    policy = load_policy(path)
    on_actor = tiny_config(num_envs=4, critic_scan="actor")
    _, _, fresh, _ = _train_state(seed=7, config=on_actor)
    with pytest.warns(UserWarning, match="the critic starts fresh"):
        started = init_from(fresh, policy, on_actor)
    for a, b in zip(jax.tree.leaves(started.params["actor"]), jax.tree.leaves(policy.params["actor"])):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(started.params["critic"]), jax.tree.leaves(fresh.params["critic"])):
        np.testing.assert_array_equal(a, b)
    assert "ScanEncoders_0" not in started.params["critic"]["Trunk_0"]
    # "actor" -> "shared": the critic has the same parameters, so it is continued, not restarted
    env, _, trained, shapes = _train_state(seed=3, config=on_actor)
    saved = save_policy(str(tmp_path / "on_actor"), trained, on_actor, {"num_robots": 2, "action_dim": env.action_dim},
                        shapes)
    shared = tiny_config(num_envs=4, critic_scan="shared")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        continued = init_from(_train_state(seed=9, config=shared)[2], load_policy(saved), shared)
    for a, b in zip(jax.tree.leaves(continued.params), jax.tree.leaves(load_policy(saved).params)):
        np.testing.assert_array_equal(a, b)


def test_init_from_runs_start_at_the_policys_last_learning_rate(tmp_path):
    import scenarios.train as train
    from tests.conftest import write_tiny_policy

    path = write_tiny_policy(tmp_path / "p", learning_rate=5e-5)
    assert load_policy(path).learning_rate == pytest.approx(5e-5)
    args = ["--init-from", path, "--iterations", "1", "--envs", "2", "--checkpoint-every", "1"]
    train.main(args + ["--out", str(tmp_path / "continued")])
    assert json.load(open(tmp_path / "continued" / "config.json"))["config"]["learning_rate"] == pytest.approx(5e-5)
    continued = load_policy(tmp_path / "continued" / "policy")
    assert 0.99e-5 <= continued.learning_rate <= 5e-5 * 1.5 ** 20  # adapted from there (float32), and recorded
    train.main(args + ["--out", str(tmp_path / "chosen"), "--ppo-set", "learning_rate=3e-4"])  # the user's wins
    assert json.load(open(tmp_path / "chosen" / "config.json"))["config"]["learning_rate"] == pytest.approx(3e-4)


def test_train_cli_refuses_a_policy_for_another_team_size(tmp_path):
    import scenarios.train as train

    path, _, _ = _save(tmp_path, num_robots=2)
    with pytest.raises(SystemExit, match="policy for N = 2 robots, this run has --robots 3"):
        train.main(["--robots", "3", "--init-from", path, "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="no policy folder"):
        train.main(["--init-from", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")])
    meta = json.load(open(os.path.join(path, "policy.json")))
    assert meta["env"]["obs_shapes"]["height_scan"] == [2, 24, 12]


def test_progress_adds_up_over_resumed_calls_and_init_from_chains(tmp_path):
    from algos.run import PROGRESS_FILE, earlier_progress

    out = tmp_path / "run"
    out.mkdir()
    assert earlier_progress(str(out), True, None) == {"samples_total": 0, "wall_s_total": 0.0, "calls": [],
                                                      "first_iteration": 1, "resumed": False}
    # a run that continued a 1000-sample policy, saved after 300 of its own samples and 50 s
    (out / PROGRESS_FILE).write_text(json.dumps({"samples": 300, "samples_total": 1300, "wall_s_total": 50.0,
                                                 "iteration": 30}))
    assert earlier_progress(str(out), True, None) == {"samples_total": 1000, "wall_s_total": 50.0, "calls": [],
                                                      "first_iteration": 31, "resumed": True}
    # without --resume only the --init-from policy's chain counts
    path, _, _ = _save(tmp_path)
    assert earlier_progress(str(out), False, load_policy(path))["samples_total"] == 123


def test_a_policy_records_every_call_of_its_chain(tmp_path):
    """--init-from appends a call to the policy's list, --resume appends another to the run's."""
    from types import SimpleNamespace

    from algos.run import PROGRESS_FILE, earlier_progress, training_progress

    config = SimpleNamespace(num_steps=4, num_envs=2)
    init = SimpleNamespace(directory="policies/a", meta={"progress": {
        "samples_total": 80, "wall_s_total": 10.0, "calls": [{"iterations": [1, 10], "samples": 80}]}})
    out = tmp_path / "run"
    out.mkdir()
    before = earlier_progress(str(out), False, init)
    first = training_progress(SimpleNamespace(iteration=5), config, 0.0, before, init, ["--init-from", "policies/a"],
                              "cpu", 1.5)
    assert first["samples"] == 40 and first["samples_total"] == 120 and len(first["calls"]) == 2
    assert first["calls"][0] == {"iterations": [1, 10], "samples": 80}
    call = first["calls"][1]
    assert call["iterations"] == [1, 5] and call["init_from"] == "policies/a" and call["device"] == "cpu"
    assert call["samples"] == 40 and call["train_loop_s"] == 1.5 and "--init-from" in call["command"]
    (out / PROGRESS_FILE).write_text(json.dumps(first))
    before = earlier_progress(str(out), True, None)
    second = training_progress(SimpleNamespace(iteration=8), config, 0.0, before, None, ["--resume"], "cpu", 0.5)
    assert [c.get("iterations") for c in second["calls"]] == [[1, 10], [1, 5], [6, 8]]
    assert second["calls"][2]["resumed"] and second["samples"] == 64 and second["samples_total"] == 144
    assert second["calls"][2]["samples"] == 24  # the call's own three iterations, not the run's eight


def test_chained_metrics_number_steps_on_from_the_earlier_runs(tmp_path):
    import gzip

    from newtoncarry.logging import chain_csv, policy_metrics

    earlier, run, out = (str(tmp_path / n) for n in ("earlier.csv", "run.csv", "out.csv"))
    (tmp_path / "earlier.csv").write_text("step,a\n1,0.5\n2,0.6\n3,0.7\n")
    (tmp_path / "run.csv").write_text("step,a,b\n1,0.8,1\n2,0.9,2\n")
    assert chain_csv(earlier, run, out) == 5
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["1", "2", "3", "4", "5"]
    assert [r["a"] for r in rows] == ["0.5", "0.6", "0.7", "0.8", "0.9"] and [r["b"] for r in rows] == ["", "", "", "1", "2"]
    assert chain_csv(None, run, out) == 2  # no earlier runs: the run's own rows
    from algos.run import loop_seconds

    (tmp_path / "times.csv").write_text("step,perf/rollout_time_s,perf/update_time_s\n1,1.0,0.5\n2,2.0,1.0\n3,4.0,\n")
    assert loop_seconds(str(tmp_path / "times.csv"), 2) == 7.0  # a resumed call's rows only, blanks as 0
    with open(out) as f:
        assert f.read() == (tmp_path / "run.csv").read_text()
    kept = tmp_path / "kept"  # a policy kept in the tree holds its log gzipped
    kept.mkdir()
    assert policy_metrics(str(kept)) is None
    with gzip.open(kept / "metrics.csv.gz", "wt") as f:
        f.write((tmp_path / "earlier.csv").read_text())
    assert policy_metrics(str(kept)) == str(kept / "metrics.csv.gz")
    chain_csv(earlier, run, out)
    assert chain_csv(policy_metrics(str(kept)), run, str(tmp_path / "from_kept.csv")) == 5
    assert (tmp_path / "from_kept.csv").read_text() == open(out).read()
