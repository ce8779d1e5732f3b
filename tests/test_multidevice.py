"""Two forced host devices stand in for two GPUs (``--xla_force_host_platform_device_count``
must be set before JAX initializes its backend, so both checks run in one fresh subprocess that
reports JSON back):

1. The data-parallel update over 2 devices equals the 1-device update (toy env).
2. Issue 6 on the real environment: one simulator per device, rollouts on their own device,
   the batch joined as one array sharded over the mesh, and exact resume of the G-device run.
   Every ``runner.train`` call compiles its rollout anew (programs with host callbacks are not
   cached), so the resumed run starts from the straight run's own iteration-1 checkpoint
   instead of training a first half.
"""

import textwrap

import pytest

from tests.host_devices import run_on_two_host_devices

UPDATE_SCRIPT = textwrap.dedent(
    """
    import json, sys, tempfile
    results = {}
    import jax, jax.numpy as jnp, numpy as np
    from algos import ppo, runner
    from algos.rollout import make_rollout
    from algos.sharding import make_mesh, shard_update
    from algos.ppo_config import make_networks_from_config
    from tests.toy_env import FAST_COMPILE, ToyCarryEnv, fast_jit, tiny_config

    # The runner calls below reuse the programs compiled here through the test run's
    # persistent compilation cache (tests/conftest.py; the environment carries it here).
    out = {"device_count": jax.device_count()}
    W = 8
    env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
    # 2 minibatches of 16 samples -> 8 per device; 2 epochs -> 4 Adam steps with adaptive LR.
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    nets = make_networks_from_config(config, env.action_dim)

    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    rollout = fast_jit(make_rollout(env, config, nets))
    one = fast_jit(ppo.make_update(config, nets))
    mesh = make_mesh()
    two = shard_update(ppo.make_update(config, nets, axis_name="data"), mesh, FAST_COMPILE)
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
    results["update"] = out
    """
)

ENV_SCRIPT = textwrap.dedent(
    """
    import logging, os, shutil
    from algos.checkpoint import checkpoint_path
    from algos.rollout_group import RolloutGroup
    from newtoncarry.env import make_device_envs
    from newtoncarry.scenario import scenario
    from tests.toy_env import FAST_COMPILE, tiny_config

    W = 4
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    mesh = make_mesh()
    out = {"device_count": jax.device_count()}

    # One simulator per device, built once: the group check, the straight run and the resumed
    # run all step them, so the resumed run must take its state from the checkpoint.
    e = make_device_envs(scenario(robots=2, envs=W), ["cpu", "cpu"])

    # The group on its own: each env keeps its carry on its device; the batch spans both.
    out["sims_distinct"] = e[0].sim is not e[1].sim and e[0].num_envs == e[1].num_envs == W // 2
    nets = make_networks_from_config(config, e[0].action_dim)
    jit = lambda f: jax.jit(f, compiler_options=FAST_COMPILE)
    group = RolloutGroup(e, config, nets, jit, mesh)
    states, obs = group.place(*group.reset(jax.random.PRNGKey(0)))
    ts = jax.device_put(jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs[0]),
                        jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    ts2, states, obs, batch, metrics = group.rollout(ts, states, obs)
    out["obs_devices"] = [sorted(d.id for d in o["proprio"].devices()) for o in obs]
    out["batch_shape"] = list(batch.reward.shape)
    out["batch_shard_devices"] = sorted(s.device.id for s in batch.reward.addressable_shards)
    out["batch_shard_shape"] = list(batch.reward.addressable_shards[0].data.shape)
    # each device draws its own action noise (the same key would give the same noise)
    noise = np.asarray(batch.action) - np.asarray(batch.action_mean)
    out["noise_differs"] = bool(np.abs(noise[:, :2] - noise[:, 2:]).max() > 1e-3)
    out["reward_finite"] = bool(np.isfinite(metrics["rollout/reward_mean"]))

    # Runner: straight K iterations == K/2 + resume + K/2 on the two-device run. Each device's
    # rollout compiles once (a train state typed by the mesh used to compile it again).
    kw = dict(seed=2, checkpoint_every=1, progress=False, compiler_options=FAST_COMPILE, mesh=mesh)
    straight_dir = tempfile.mkdtemp()
    compiles = []
    handler = logging.Handler()
    handler.emit = lambda record: compiles.append(record.getMessage().split(" with ")[0])
    logging.getLogger("jax").addHandler(handler)
    with jax.log_compiles(True):
        straight, hs = runner.train(e, config, straight_dir, 2, **kw)
    logging.getLogger("jax").removeHandler(handler)
    out["rollout_compiles"] = compiles.count("Compiling jit(rollout)")
    # the split run's first half is the straight run's (same seed): resume from its iteration 1
    split = tempfile.mkdtemp() + "/split"
    shutil.copytree(straight_dir, split)
    os.remove(checkpoint_path(split + "/checkpoints", 2))
    resumed, hr = runner.train(e, config, split, 1, resume=True, **kw)
    err = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
              for a, b in zip(jax.tree.leaves(straight.params), jax.tree.leaves(resumed.params)))
    out["resume_params_err"] = err
    out["iterations"] = [h["iteration"] for h in hs] + [h["iteration"] for h in hr]
    out["replicated_on"] = len(jax.tree.leaves(straight.params)[0].sharding.device_set)
    out["samples_per_iter"] = hs[-1]["perf/total_samples"] / hs[-1]["iteration"]
    with open(split + "/config.json") as f:
        out["saved_devices"] = json.load(f)["env"]["num_devices"]
    results["envs"] = out
    print("RESULT" + json.dumps(results))
    """
)


@pytest.fixture(scope="module")
def two_devices():
    return run_on_two_host_devices(UPDATE_SCRIPT + ENV_SCRIPT)


def test_two_device_update_equals_one_device(two_devices):
    r = two_devices["update"]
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


def test_one_simulator_per_device_trains_and_resumes_exactly(two_devices):
    r = two_devices["envs"]
    assert r["device_count"] == 2 and r["sims_distinct"]
    assert r["obs_devices"] == [[0], [1]]  # each env's carry stays on its own device
    assert r["batch_shape"] == [4, 4] and r["batch_shard_shape"] == [4, 2] and r["batch_shard_devices"] == [0, 1]
    assert r["noise_differs"] and r["reward_finite"]
    assert r["iterations"] == [1, 2, 2] and r["replicated_on"] == 2 and r["saved_devices"] == 2
    assert r["samples_per_iter"] == 4 * 4  # T x W over both devices
    assert r["resume_params_err"] < 1e-5, r
    assert r["rollout_compiles"] == 2, r  # once per device over both iterations
