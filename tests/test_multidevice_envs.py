"""Issue 6 on the real environment: one simulator per device, rollouts on their own
device, the batch joined as one array sharded over the mesh, and exact resume of the
G-device run (two forced host devices stand in for two GPUs). Every ``runner.train`` call
compiles its rollout anew (programs with host callbacks are not cached), so the resumed run
starts from the straight run's own iteration-1 checkpoint instead of training a first half."""

import textwrap

from tests.host_devices import run_on_two_host_devices

SCRIPT = textwrap.dedent(
    """
    import json, logging, os, shutil, tempfile
    import jax, numpy as np
    from algos import ppo, runner
    from algos.checkpoint import checkpoint_path
    from algos.rollout_group import RolloutGroup
    from newtoncarry.env import make_device_envs
    from scenarios.teams import scenario
    from tests.toy_env import FAST_COMPILE, tiny_config

    W = 4
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    mesh = ppo.make_mesh()
    out = {"device_count": jax.device_count()}

    def envs():
        return make_device_envs(scenario(robots=2, envs=W), ["cpu", "cpu"])

    # The group on its own: each env keeps its carry on its device; the batch spans both.
    e = envs()
    out["sims_distinct"] = e[0].sim is not e[1].sim and e[0].num_envs == e[1].num_envs == W // 2
    nets = ppo.make_networks_from_config(config, e[0].action_dim)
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
        straight, hs = runner.train(envs(), config, straight_dir, 2, **kw)
    logging.getLogger("jax").removeHandler(handler)
    out["rollout_compiles"] = compiles.count("Compiling jit(rollout)")
    # the split run's first half is the straight run's (same seed): resume from its iteration 1
    split = tempfile.mkdtemp() + "/split"
    shutil.copytree(straight_dir, split)
    os.remove(checkpoint_path(split + "/checkpoints", 2))
    resumed, hr = runner.train(envs(), config, split, 1, resume=True, **kw)
    err = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
              for a, b in zip(jax.tree.leaves(straight.params), jax.tree.leaves(resumed.params)))
    out["resume_params_err"] = err
    out["iterations"] = [h["iteration"] for h in hs] + [h["iteration"] for h in hr]
    out["replicated_on"] = len(jax.tree.leaves(straight.params)[0].sharding.device_set)
    out["samples_per_iter"] = hs[-1]["perf/total_samples"] / hs[-1]["iteration"]
    with open(split + "/config.json") as f:
        out["saved_devices"] = json.load(f)["env"]["num_devices"]
    print("RESULT" + json.dumps(out))
    """
)


def test_one_simulator_per_device_trains_and_resumes_exactly():
    r = run_on_two_host_devices(SCRIPT)
    assert r["device_count"] == 2 and r["sims_distinct"]
    assert r["obs_devices"] == [[0], [1]]  # each env's carry stays on its own device
    assert r["batch_shape"] == [4, 4] and r["batch_shard_shape"] == [4, 2] and r["batch_shard_devices"] == [0, 1]
    assert r["noise_differs"] and r["reward_finite"]
    assert r["iterations"] == [1, 2, 2] and r["replicated_on"] == 2 and r["saved_devices"] == 2
    assert r["samples_per_iter"] == 4 * 4  # T x W over both devices
    assert r["resume_params_err"] < 1e-5, r
    assert r["rollout_compiles"] == 2, r  # once per device over both iterations
