"""The team-size-agnostic policies (``algos/set_networks.py``): one parameter set acts for every
N, permuting the robots permutes the actions, absent robots are never read, a decentralized
actor cannot read a teammate, PPO trains them, and a policy file saved at N = 2 acts at N = 3, 6."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from algos import ppo
from algos.rollout import make_rollout
from algos.ppo_config import make_networks_from_config
from algos.policy_file import PolicyFileError, load_policy, save_policy
from algos.set_networks import MASK_KEY, OBS_KEYS, ROBOT_INPUTS
from tests.toy_env import ToyTeamEnv, fast_jit, tiny_config

ARCHS = [("set", "attention"), ("set", "pool"), ("decentralized", "attention")]


def team_obs(n, batch=2, seed=0):
    # numpy data: eager jax.random would compile a PRNG kernel per shape.
    rng = np.random.default_rng(seed)
    shapes = {"payload": (6,), "robots": (n, 58), "robot_anchor": (n, 3), "height_scan": (n, 24, 12)}
    return {k: rng.normal(size=(batch, *s)).astype(np.float32) for k, s in shapes.items()}


@pytest.fixture(scope="module", params=ARCHS, ids=["-".join(a) for a in ARCHS])
def model(request):
    arch, mixing = request.param
    nets = make_networks_from_config(tiny_config(policy_arch=arch, set_mixing=mixing), 16 * 2)
    params = fast_jit(nets.init)(jax.random.PRNGKey(0), team_obs(2))  # initialized at N = 2
    both = fast_jit(lambda p, o: (nets.actor(p, o)[0], nets.critic(p, o)))
    return dict(arch=arch, nets=nets, params=params, apply=lambda o: jax.device_get(both(params, o)))


def _padded(teams: dict, slots: int, fill: float) -> dict:
    """Each team of ``teams`` (``{n: obs}``, batch 2) in ``slots`` robot slots, stacked along
    the batch; the padding holds ``fill`` and is masked out."""
    out = {k: np.full((2 * len(teams), slots, *v.shape[2:]), fill, np.float32) for k, v in team_obs(slots).items()}
    out["payload"] = np.concatenate([t["payload"] for t in teams.values()])
    out[MASK_KEY] = np.zeros((2 * len(teams), slots), bool)
    for j, (n, team) in enumerate(teams.items()):
        for k in ROBOT_INPUTS:
            out[k][2 * j : 2 * j + 2, :n] = team[k]
        out[MASK_KEY][2 * j : 2 * j + 2, :n] = True
    return out


def test_every_team_size_and_padding_with_one_parameter_set(model):
    nets, params = model["nets"], model["params"]
    for n in range(2, 7):  # shapes only: eval_shape traces without compiling
        mean, log_std = jax.eval_shape(nets.actor, params, team_obs(n))
        assert mean.shape == (2, 16 * n) and log_std.shape == (16 * n,)
        assert jax.eval_shape(nets.critic, params, team_obs(n)).shape == (2,)
    # Teams of 2..5 in 6 slots: whatever the padding holds (NaN too), the present robots act
    # and the team is valued as without it; absent robots act 0.
    teams = {n: team_obs(n, seed=n) for n in range(2, 6)}
    mean_nan, value_nan = model["apply"](_padded(teams, 6, np.nan))
    mean_big, value_big = model["apply"](_padded(teams, 6, 1e3))
    np.testing.assert_array_equal(mean_nan, mean_big)
    np.testing.assert_array_equal(value_nan, value_big)
    for j, n in enumerate(teams):
        np.testing.assert_array_equal(mean_nan[2 * j : 2 * j + 2, 16 * n :], 0.0)
    mean3, value3 = model["apply"](teams[3])
    np.testing.assert_allclose(mean_nan[2:4, :48], mean3, atol=1e-6)
    np.testing.assert_allclose(value_nan[2:4], value3, rtol=1e-5, atol=1e-6)


def test_permuting_the_robots_permutes_the_actions_and_keeps_the_value(model):
    obs = team_obs(3, seed=1)
    perm = np.array([2, 0, 1])
    permuted = dict(obs, **{k: obs[k][:, perm] for k in ROBOT_INPUTS})
    mean, value = model["apply"](obs)
    mean_p, value_p = model["apply"](permuted)
    np.testing.assert_allclose(mean_p.reshape(2, 3, 16), mean.reshape(2, 3, 16)[:, perm], atol=1e-6)
    np.testing.assert_allclose(value_p, value, rtol=1e-5, atol=1e-6)


def test_a_decentralized_actor_cannot_read_a_teammate(model):
    # d action_i / d input_j, exactly: zero for every teammate j != i in the decentralized actor,
    # non-zero in the set actor (robots do read each other there).
    n, nets, params = 3, model["nets"], model["params"]
    obs = team_obs(n, batch=1, seed=2)

    def actions(robot_inputs):
        return nets.actor(params, dict(obs, **robot_inputs))[0].reshape(n, 16)

    jac = fast_jit(jax.jacrev(actions))({k: obs[k] for k in ROBOT_INPUTS})
    for key in ROBOT_INPUTS:
        # [robot i, joint, batch, robot j, features...] -> |d action_i / d input_j| summed
        dep = np.abs(np.asarray(jac[key])).reshape(n, 16, n, -1).sum(axis=(1, 3))
        teammates = dep[~np.eye(n, dtype=bool)]
        assert (np.diag(dep) > 0).all(), key
        if model["arch"] == "decentralized":
            assert (teammates == 0.0).all(), key
        elif key == "robots":
            assert (teammates > 0).all()


@pytest.fixture(scope="module", params=["set", "decentralized"])
def trained(request):
    # decentralized with pooling: every mixing kind runs through one PPO update (one block: compile time)
    config = tiny_config(num_envs=8, num_steps=4, update_epochs=1, policy_arch=request.param, set_layers=1,
                         set_mixing="pool" if request.param == "decentralized" else "attention")
    env = ToyTeamEnv(num_envs=8, num_robots=2, episode_length=3)
    nets = make_networks_from_config(config, env.action_dim)
    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    ts, env_state, obs, batch, _ = fast_jit(make_rollout(env, config, nets))(ts, env_state, obs)
    new_ts, metrics = fast_jit(ppo.make_update(config, nets))(ts, batch)
    return dict(config=config, env=env, nets=nets, ts=ts, new_ts=new_ts, batch=batch, metrics=metrics)


def test_one_ppo_update_with_each_arch(trained):
    batch, ts, new_ts = trained["batch"], trained["ts"], trained["new_ts"]
    assert set(batch.obs) == set(OBS_KEYS) and batch.action.shape == (4, 8, 32)
    # one statistic per payload value and per robot value, for every team size
    assert {k: s.mean.shape for k, s in new_ts.normalizer.items()} == {"payload": (6,), "robots": (58,)}
    assert float(new_ts.normalizer["robots"].count) == 4 * 8 * 2
    assert all(np.isfinite(float(v)) for v in trained["metrics"].values())
    assert int(new_ts.iteration) == 1
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(new_ts.params))]
    assert all(changed)


@pytest.mark.parametrize("trained", ["set"], indirect=True)
def test_a_set_policy_file_saved_for_two_robots_acts_for_three_and_six(trained, tmp_path):
    config, nets, ts = trained["config"], trained["nets"], trained["new_ts"]
    shapes = {k: v.shape[1:] for k, v in team_obs(2).items()}
    path = save_policy(str(tmp_path / "set"), ts, config, {"num_robots": 2, "action_dim": 32}, shapes)
    policy = load_policy(path)
    act = policy.actor()
    for n in (3, 6):
        obs = team_obs(n, batch=4, seed=n)
        policy.check_observations(obs)
        got = np.asarray(act(obs))
        assert got.shape == (4, 16 * n) and np.isfinite(got).all()
    want = fast_jit(ppo.make_policy(config, nets))(ts.params, ts.normalizer, obs)
    np.testing.assert_allclose(got, np.asarray(want), atol=2e-3)  # the N = 6 actions, float16 parameters
    seven_robots = r"N = 2..6 robots expects height_scan of shape \('N', 24, 12\); this env gives \(7, 24, 12\)"
    with pytest.raises(PolicyFileError, match=seven_robots):
        policy.check_observations(team_obs(7))
    with pytest.raises(PolicyFileError, match="expects robot_anchor of shape"):
        policy.check_observations(dict(team_obs(3), robot_anchor=np.zeros((2, 3, 2))))


@pytest.mark.parametrize("arch", ["set", "decentralized"])
def test_a_set_critic_on_the_actors_scan_latents_has_no_cnn_and_leaves_the_actor_as_it_is(arch):
    """``critic_scan="actor"`` for the set archs: the actor is unchanged, the critic has no CNN,
    reads the actor's latents (its value moves when they do) under the same masking and
    permutation rules, and sends no value gradient into the actor."""
    import jax.numpy as jnp

    own, on_actor = (make_networks_from_config(tiny_config(policy_arch=arch, critic_scan=c), 32)
                     for c in ("own", "actor"))
    p, q = (fast_jit(nets.init)(jax.random.PRNGKey(0), team_obs(2)) for nets in (own, on_actor))
    assert "ScanEncoders_0" in p["critic"] and "ScanEncoders_0" not in q["critic"]
    assert jax.tree.structure(p["actor"]) == jax.tree.structure(q["actor"])
    obs = team_obs(3, seed=5)
    np.testing.assert_array_equal(on_actor.actor(q, obs)[0], own.actor(q, obs)[0])
    critic = fast_jit(on_actor.critic)
    value = np.asarray(critic(q, obs))
    nudged = {**q, "actor": {**q["actor"], "ScanEncoders_0": jax.tree.map(lambda x: 1.5 * x, q["actor"]["ScanEncoders_0"])}}
    assert not np.allclose(critic(nudged, obs), value)
    perm = np.array([2, 0, 1])
    np.testing.assert_allclose(critic(q, dict(obs, **{k: obs[k][:, perm] for k in ROBOT_INPUTS})), value,
                               rtol=1e-5, atol=1e-6)
    padded = np.asarray(critic(q, _padded({3: obs}, 5, np.nan)))  # NaN scans in the padding stay out
    np.testing.assert_allclose(padded, value, rtol=1e-5, atol=1e-6)
    grads = fast_jit(jax.grad(lambda q: on_actor.critic(q, obs).sum()))(q)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["actor"]))
    assert any(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(grads["critic"]))
    # "shared": the same critic, whose value gradient reaches the actor's CNN and nothing else of it
    shared = make_networks_from_config(tiny_config(policy_arch=arch, critic_scan="shared"), 32)
    np.testing.assert_array_equal(fast_jit(shared.critic)(q, obs), value)
    grads = dict(fast_jit(jax.grad(lambda q: shared.critic(q, obs).sum()))(q)["actor"])
    assert all(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(grads.pop("ScanEncoders_0")))
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))


def test_a_set_actor_and_critic_in_one_pass_is_the_two_calls_and_keeps_the_padding_out():
    """``actor_and_critic`` of a set policy with a shared encoder: the two calls' outputs and
    gradient, also on teams padded with NaN scans (no NaN reaches a gradient). ``"actor"`` is the
    same code with the critic's latents under ``stop_gradient`` (``tests/test_networks.py``)."""
    # float32: bf16 roundings of the two paths' sums differ
    nets = make_networks_from_config(tiny_config(policy_arch="set", critic_scan="shared", matmul_dtype="float32",
                                                 cnn_dtype="float32"), 32)
    params = fast_jit(nets.init)(jax.random.PRNGKey(0), team_obs(2))
    for obs in (team_obs(3, seed=7), _padded({2: team_obs(2, seed=8), 3: team_obs(3, seed=9)}, 4, np.nan)):
        def objective(heads):
            def of(p):
                mean, _, value = heads(p)
                return (mean ** 2).sum() + value.sum()
            return of

        def separate(p, obs=obs):
            return (*nets.actor(p, obs), nets.critic(p, obs))

        joint = fast_jit(lambda p, obs=obs: nets.actor_and_critic(p, obs))(params)
        for a, b in zip(joint, fast_jit(separate)(params)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        g_joint = fast_jit(jax.grad(objective(lambda p, obs=obs: nets.actor_and_critic(p, obs))))(params)
        g_separate = fast_jit(jax.grad(objective(separate)))(params)
        for a, b in zip(jax.tree.leaves(g_joint), jax.tree.leaves(g_separate)):
            assert np.isfinite(a).all()
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
