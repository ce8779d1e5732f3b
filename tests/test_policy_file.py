"""Compact policy files: a round trip keeps the actor, every bad folder is one clear error, and a
run can start from a policy (fresh optimizer) only when the networks fit."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos import ppo
from algos.policy_file import PolicyFileError, init_from, load_policy, save_policy
from tests.toy_env import ToyCarryEnv, tiny_config

CONFIG = tiny_config(num_envs=4)


def _train_state(num_robots=2, seed=0, config=CONFIG):
    env = ToyCarryEnv(num_envs=4, num_robots=num_robots)
    _, obs = env.reset(jax.random.PRNGKey(0))
    networks = ppo.make_networks_from_config(config, env.action_dim)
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


def test_train_cli_refuses_a_policy_for_another_team_size(tmp_path):
    from scenarios import train

    path, _, _ = _save(tmp_path, num_robots=2)
    with pytest.raises(SystemExit, match="policy for N = 2 robots, this run has --robots 3"):
        train.main(["--robots", "3", "--init-from", path, "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="no policy folder"):
        train.main(["--init-from", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")])
    meta = json.load(open(os.path.join(path, "policy.json")))
    assert meta["env"]["obs_shapes"]["height_scan"] == [2, 24, 12]


def test_progress_adds_up_over_resumed_calls_and_init_from_chains(tmp_path):
    from scenarios.train import PROGRESS_FILE, earlier_progress

    out = tmp_path / "run"
    out.mkdir()
    assert earlier_progress(str(out), True, None) == {"samples_total": 0, "wall_s_total": 0.0}
    # a run that continued a 1000-sample policy, saved after 300 of its own samples and 50 s
    (out / PROGRESS_FILE).write_text(json.dumps({"samples": 300, "samples_total": 1300, "wall_s_total": 50.0}))
    assert earlier_progress(str(out), True, None) == {"samples_total": 1000, "wall_s_total": 50.0}
    # without --resume only the --init-from policy's chain counts
    path, _, _ = _save(tmp_path)
    assert earlier_progress(str(out), False, load_policy(path))["samples_total"] == 123
