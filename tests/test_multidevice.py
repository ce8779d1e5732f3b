"""Data-parallel update over 2 (forced host) devices equals the 1-device update.

``--xla_force_host_platform_device_count`` must be set before JAX initializes its backend, so
the check runs in a fresh subprocess that reports JSON back.
"""

import textwrap

from tests.host_devices import run_on_two_host_devices

SCRIPT = textwrap.dedent(
    """
    import json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from algos import ppo, runner
    from tests.toy_env import FAST_COMPILE, ToyCarryEnv, fast_jit, tiny_config

    # The runner calls below reuse the programs compiled here through the test run's
    # persistent compilation cache (tests/conftest.py; the environment carries it here).
    out = {"device_count": jax.device_count()}
    W = 8
    env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
    # 2 minibatches of 16 samples -> 8 per device; 2 epochs -> 4 Adam steps with adaptive LR.
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    nets = ppo.make_networks_from_config(config, env.action_dim)

    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    rollout = fast_jit(ppo.make_rollout(env, config, nets))
    one = fast_jit(ppo.make_update(config, nets))
    mesh = ppo.make_mesh()
    two = ppo.shard_update(ppo.make_update(config, nets, axis_name="data"), mesh, FAST_COMPILE)
    ts, env_state, obs, batch, _ = rollout(ts, env_state, obs)
    ts, _ = one(ts, batch)  # non-trivial normalizer / Adam state / LR before the comparison
    ts, env_state, obs, batch, _ = rollout(ts, env_state, obs)
    ts1, m1 = one(ts, batch)
    ts2, m2 = two(ts, batch)

    def max_err(a, b):
        return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                   for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    out["param_change"] = max_err(ts1.params, ts.params)
    out["params_err"] = max_err(ts1.params, ts2.params)
    out["opt_state_err"] = max_err(ts1.opt_state, ts2.opt_state)
    out["normalizer_err"] = max_err(ts1.normalizer, ts2.normalizer)
    out["normalizer_count"] = [float(ts1.normalizer["proprio"].count), float(ts2.normalizer["proprio"].count)]
    out["lr"] = [float(ts1.lr), float(ts2.lr)]
    out["key_equal"] = bool(np.array_equal(ts1.key, ts2.key))
    out["metrics_err"] = {k: abs(float(m1[k]) - float(m2[k])) for k in m1}
    out["replicated_on"] = len(jax.tree.leaves(ts2.params)[0].sharding.device_set)

    # The runner's mesh path (sharded update, rollout kept on one device) matches the plain one.
    kw = dict(seed=1, checkpoint_every=10, progress=False, compiler_options=FAST_COMPILE)
    r1, h1 = runner.train(env, config, tempfile.mkdtemp(), 2, **kw)
    r2, h2 = runner.train(env, config, tempfile.mkdtemp(), 2, mesh=mesh, **kw)
    out["runner_params_err"] = max_err(r1.params, r2.params)
    out["runner_reward"] = [h1[-1]["rollout/reward_mean"], h2[-1]["rollout/reward_mean"]]
    print("RESULT" + json.dumps(out))
    """
)


def test_two_device_update_equals_one_device():
    r = run_on_two_host_devices(SCRIPT)
    assert r["device_count"] == 2 and r["replicated_on"] == 2
    assert r["param_change"] > 1e-4  # the update did something worth comparing
    assert r["params_err"] < 1e-5, r
    assert r["opt_state_err"] < 1e-5, r
    assert r["normalizer_err"] < 1e-5, r  # psum-combined statistics
    assert r["normalizer_count"][0] == r["normalizer_count"][1] == 2 * 4 * 8
    assert abs(r["lr"][0] - r["lr"][1]) < 1e-9 and r["key_equal"]
    # Includes grad_norm: Adam + norm clipping would hide a gradient that is G x too large
    # (summed instead of averaged), the metric does not.
    assert max(r["metrics_err"].values()) < 1e-4, r["metrics_err"]
    assert r["runner_params_err"] < 1e-4, r
    assert abs(r["runner_reward"][0] - r["runner_reward"][1]) < 1e-4
