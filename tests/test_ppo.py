import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos import normalizer as nz
from algos import ppo
from algos.rollout import make_rollout
from algos.ppo_config import validate_ppo_config, make_networks_from_config
from tests.toy_env import ToyCarryEnv, fast_jit, tiny_config

W, T = 16, 8


@pytest.fixture(scope="module")
def setup():
    # Small arena and short episodes so one rollout sees terminations and truncations.
    env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
    config = tiny_config(num_envs=W, num_steps=T)
    nets = make_networks_from_config(config, env.action_dim)
    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    rollout = fast_jit(make_rollout(env, config, nets))
    update = fast_jit(ppo.make_update(config, nets))
    # Give the normalizer real statistics so the rollout exercises normalization.
    ts = ts.replace(normalizer=fast_jit(nz.update_normalizer)(ts.normalizer, obs))
    ts_after, env_state, obs, batch, metrics = rollout(ts, env_state, obs)
    return dict(env=env, config=config, nets=nets, ts=ts, ts_after=ts_after, batch=batch,
                metrics=metrics, update=update)


@pytest.mark.parametrize(
    "lr, kl, expected",
    [
        (1e-3, 0.03, 1e-3 / 1.5),  # kl > 2 * desired -> decrease
        (1e-3, 0.004, 1e-3 * 1.5),  # 0 < kl < desired / 2 -> increase
        (1e-3, 0.0, 1e-3),  # kl == 0 -> unchanged (rsl_rl requires kl > 0)
        (1e-3, 0.01, 1e-3),  # inside the band -> unchanged
        (1e-3, 0.02, 1e-3),  # exactly 2 * desired is not "greater than"
        (1.2e-5, 0.5, 1e-5),  # clipped at the lower bound
        (9e-3, 1e-4, 1e-2),  # clipped at the upper bound
    ],
)
def test_adaptive_lr_rule(lr, kl, expected):
    got = fast_jit(ppo.adapt_learning_rate, static_argnums=(2, 3, 4, 5))(
        jnp.float32(lr), jnp.float32(kl), 0.01, 1.5, 1e-5, 1e-2
    )
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_adaptive_lr_disabled():
    assert float(ppo.adapt_learning_rate(jnp.float32(1e-3), jnp.float32(1.0), None)) == pytest.approx(1e-3)


def test_rollout_batch_and_bootstrap(setup):
    b, env = setup["batch"], setup["env"]
    A = env.action_dim
    assert b.action.shape == (T, W, A) and b.action_mean.shape == (T, W, A)
    assert b.obs["proprio"].shape == (T, W, 6 + 58 * 2) and b.obs["height_scan"].shape == (T, W, 2, 24, 12)
    assert set(b.obs) == {"proprio", "height_scan"}  # other obs keys are not stored
    for x in (b.log_prob, b.value, b.reward, b.next_value, b.terminated, b.truncated):
        assert x.shape == (T, W)
    term, trunc = np.asarray(b.terminated), np.asarray(b.truncated)
    assert term.any() and trunc.any()
    done = term | trunc
    # Where the episode continues, final_obs = next obs, so V(final_obs_t) = V(obs_{t+1}).
    nv, v = np.asarray(b.next_value[:-1]), np.asarray(b.value[1:])
    np.testing.assert_allclose(nv[~done[:-1]], v[~done[:-1]], rtol=1e-5, atol=1e-5)
    # Where it ended, the bootstrap comes from the pre-reset state, not the new episode.
    assert not np.allclose(nv[done[:-1]], v[done[:-1]], atol=1e-4)
    # log-prob recorded is that of the sampled action under the behaviour Gaussian.
    from algos.losses import gaussian_log_prob
    np.testing.assert_allclose(
        b.log_prob, gaussian_log_prob(b.action, b.action_mean, b.action_log_std), rtol=1e-5, atol=1e-4
    )
    # The rollout consumes the key and nothing else.
    assert not np.array_equal(setup["ts_after"].key, setup["ts"].key)
    m = setup["metrics"]
    assert {"rollout/reward_mean", "reward/tracking", "curriculum/level", "episode/length@done",
            "rollout/episode_length_est"} <= set(m)
    assert "per_robot_thing" not in m and "final_obs" not in m
    assert 1.0 <= float(m["episode/length@done"]) <= 5.0


def test_update(setup):
    ts0, batch, config = setup["ts_after"], setup["batch"], setup["config"]
    ts1, metrics = setup["update"](ts0, batch)
    assert int(ts1.iteration) == int(ts0.iteration) + 1
    assert all(np.isfinite(float(v)) for v in metrics.values())
    changed = jax.tree.map(lambda a, b: not np.allclose(a, b), ts0.params, ts1.params)
    assert all(jax.tree.leaves(changed))  # every parameter (incl. log_std, all robots' CNNs) moved
    # The LR in TrainState is the one the optimizer used.
    assert float(ts1.opt_state[1].hyperparams["learning_rate"]) == float(ts1.lr) == float(
        metrics["train/learning_rate"]
    )
    # The normalizer absorbed exactly this rollout's observations.
    prev = ts0.normalizer["proprio"]
    new = ts1.normalizer["proprio"]
    assert float(new.count) == float(prev.count) + T * W
    x = np.asarray(batch.obs["proprio"]).reshape(T * W, -1)
    n0 = float(prev.count)
    np.testing.assert_allclose(new.mean, (n0 * np.asarray(prev.mean) + x.sum(0)) / (n0 + T * W), atol=1e-5)
    assert set(ts1.normalizer) == {"proprio"}  # the env scales the height scan itself (normalize_keys)


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(2.0, 3.0, size=(5, 7, 4)).astype(np.float32)
    b = rng.normal(-1.0, 0.5, size=(11, 4)).astype(np.float32)
    state = nz.init_normalizer({"proprio": a[0], "height_scan": a[0]}, keys=("proprio",))
    state = nz.update_normalizer(state, {"proprio": a})
    state = nz.update_normalizer(state, {"proprio": b})
    allx = np.concatenate([a.reshape(-1, 4), b])
    np.testing.assert_allclose(state["proprio"].count, len(allx))
    np.testing.assert_allclose(state["proprio"].mean, allx.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(nz.variance(state["proprio"]), allx.var(0), rtol=1e-4)
    out = nz.normalize(state, {"proprio": allx, "other": allx}, clip=1.0)
    z = (allx - allx.mean(0)) / np.sqrt(allx.var(0) + 1e-8)
    np.testing.assert_allclose(out["proprio"], np.clip(z, -1, 1), atol=1e-4)
    assert out["other"] is allx  # untouched
    # No data yet: identity (then clip).
    empty = nz.init_normalizer({"proprio": a[0]}, keys=("proprio",))
    np.testing.assert_allclose(nz.normalize(empty, {"proprio": b}, clip=100.0)["proprio"], b)


def test_deterministic_policy_is_mean(setup):
    ts, nets, config = setup["ts_after"], setup["nets"], setup["config"]
    obs = jax.tree.map(lambda x: x[0], setup["batch"].obs)
    det = fast_jit(ppo.make_policy(config, nets, deterministic=True))(ts.params, ts.normalizer, obs)
    mean, _ = fast_jit(lambda p, n, o: nets.actor(p, nz.normalize(n, o, config.obs_clip)))(
        ts.params, ts.normalizer, obs
    )
    np.testing.assert_allclose(det, mean, rtol=1e-6)
    # Same as the behaviour mean recorded in the rollout for those observations.
    np.testing.assert_allclose(det, setup["batch"].action_mean[0], rtol=1e-5, atol=1e-6)
    sto = fast_jit(ppo.make_policy(config, nets, deterministic=False))(
        ts.params, ts.normalizer, obs, jax.random.PRNGKey(3)
    )
    assert not np.allclose(sto, det)


def test_ratio_per_robot_clips_each_robots_joints(setup):
    """``ratio_per_robot``: one ratio per robot's 16 actions. Old means moved on robot 0's joints
    only clip robot 0's ratio (clip fraction 1/N); at the behaviour policy its gradient is the
    team ratio's divided by N (the mean of N ratios, each d rho_k = d log pi_k)."""
    import dataclasses
    from algos import losses
    from newtoncarry.joints import NUM_JOINTS
    config, nets, ts = setup["config"], setup["nets"], setup["ts_after"]
    per_robot = dataclasses.replace(config, ratio_per_robot=True)
    n = setup["env"].num_robots
    samples = ppo.gae_samples(config, setup["batch"])
    mean, log_std = nets.actor(ts.params, ppo.network_inputs(config, nets, ts.normalizer, samples.obs))
    log_std = jnp.broadcast_to(log_std, mean.shape)
    at_policy = samples.replace(action=mean, action_mean=mean, action_log_std=log_std,
                                log_prob=losses.gaussian_log_prob(mean, mean, log_std))
    shifted = at_policy.replace(action_mean=at_policy.action_mean.at[..., :NUM_JOINTS].add(
        3.0 * jnp.exp(log_std[..., :NUM_JOINTS])))  # robot 0's joints only
    adv = losses.normalize_advantages(samples.advantage, None)

    def loss_and_aux(cfg, mb):
        return ppo.make_loss(cfg, nets)(ts.params, ts.normalizer, mb, adv)

    _, aux = loss_and_aux(per_robot, shifted)
    np.testing.assert_allclose(aux["clip_frac"], 1.0 / n, rtol=1e-6)
    _, aux_team = loss_and_aux(config, shifted.replace(log_prob=losses.gaussian_log_prob(
        shifted.action, shifted.action_mean, shifted.action_log_std)))
    np.testing.assert_allclose(aux_team["clip_frac"], 1.0, rtol=1e-6)  # the team's ratio leaves with it

    def policy_grad(cfg):
        g = jax.grad(lambda p: ppo.make_loss(cfg, nets)(p, ts.normalizer, at_policy, adv)[1]["policy_loss"])(ts.params)
        return jnp.concatenate([x.ravel() for x in jax.tree.leaves(g)])

    g_team, g_robot = policy_grad(config), policy_grad(per_robot)
    assert float(jnp.linalg.norm(g_team)) > 0
    np.testing.assert_allclose(g_robot, g_team / n, rtol=1e-4, atol=1e-6 * float(jnp.max(jnp.abs(g_team))))


def test_a_critic_warmup_trains_the_critic_alone_and_then_updates_as_without_it(setup):
    """``critic_warmup_iterations=1``: the first update moves the critic only and holds the
    learning rate; the next is the plain update's from a fresh Adam (the actor's moments are zero
    after the warm-up, its step count is not)."""
    import dataclasses

    config = dataclasses.replace(setup["config"], critic_warmup_iterations=1)
    update = fast_jit(ppo.make_update(config, setup["nets"]))
    ts0, batch = setup["ts_after"], setup["batch"]
    assert int(ts0.iteration) == 0
    ts1, metrics = update(ts0, batch)
    for a, b in zip(jax.tree.leaves(ts1.params["actor"]), jax.tree.leaves(ts0.params["actor"])):
        np.testing.assert_array_equal(a, b)
    assert all(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(ts1.params["critic"]),
                                                     jax.tree.leaves(ts0.params["critic"])))
    assert float(ts1.lr) == float(ts0.lr) and float(metrics["train/critic_warmup"]) == 1.0
    assert float(metrics["train/kl"]) < 1e-6  # the actor the rollout sampled from
    warmed, after = update(ts1, batch)
    plain, _ = setup["update"](ts1.replace(opt_state=ppo.make_optimizer(config).init(ts1.params)), batch)
    assert float(after["train/critic_warmup"]) == 0.0
    for a, b, before in zip(jax.tree.leaves(warmed.params), jax.tree.leaves(plain.params), jax.tree.leaves(ts1.params)):
        assert not np.allclose(a, before)
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="critic_warmup_iterations"):
        validate_ppo_config(dataclasses.replace(config, critic_warmup_iterations=-1))


def test_a_shared_critic_encoder_updates_as_the_two_separate_calls_would():
    """``critic_scan="shared"``: one PPO update through the loss's ``actor_and_critic`` (one
    backward pass through the CNNs) moves every parameter as the actor's and the critic's separate
    calls do, the actor's CNNs by both losses (in float32: bf16 roundings of the two paths' sums differ)."""
    import dataclasses

    env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
    config = tiny_config(num_envs=W, num_steps=T, critic_scan="shared", matmul_dtype="float32", cnn_dtype="float32")
    nets = make_networks_from_config(config, env.action_dim)
    assert nets.joint is not None
    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    ts, _, _, batch, _ = fast_jit(make_rollout(env, config, nets))(ts, env_state, obs)
    one_pass, _ = fast_jit(ppo.make_update(config, nets))(ts, batch)
    two_calls, _ = fast_jit(ppo.make_update(config, dataclasses.replace(nets, joint=None)))(ts, batch)
    for a, b, before in zip(jax.tree.leaves(one_pass.params), jax.tree.leaves(two_calls.params),
                            jax.tree.leaves(ts.params)):
        assert not np.allclose(a, before)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
