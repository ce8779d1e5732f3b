"""One process of the tests' distributed runs (``tests/test_distributed.py`` starts P of them on
localhost, each with its own forced host devices), on the toy env, which compiles in seconds.

    python tests/distributed_worker.py MODE OUT PORT P I [ITERATIONS] [--resume]

MODE ``update``: one PPO update over the global mesh of a batch every process computes whole (the
same seed), each giving the mesh its own shards; process 0 writes the result to OUT/update.npz.
With P = 1 the update is the plain single-device one. MODE ``train``: ``runner.train`` of the toy
env, one per local device, data-parallel over all processes' devices, a checkpoint every
iteration. MODE ``write``: one process writes checkpoints, policy files and a progress file
over and over (until killed), with the functions training uses.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

W = 8


def join(port: int, processes: int, index: int) -> None:
    from algos import distributed

    if processes > 1:
        distributed.initialize(f"127.0.0.1:{port}", processes, index, timeout_s=60, peer_timeout_s=5)


def setup():
    import jax

    from algos import ppo
    from algos.ppo_config import make_networks_from_config
    from tests.toy_env import ToyCarryEnv, fast_jit, tiny_config

    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    env = ToyCarryEnv(num_envs=W, num_robots=2, episode_length=5, arena=0.6)
    nets = make_networks_from_config(config, env.action_dim)
    state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, nets, o))(jax.random.PRNGKey(1), obs)
    return config, env, nets, state, obs, ts


def update(out: str) -> None:
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P

    from algos import ppo
    from algos.rollout import make_rollout
    from algos.sharding import make_mesh, shard_update
    from tests.toy_env import FAST_COMPILE, fast_jit

    config, env, nets, state, obs, ts = setup()
    rollout, one = fast_jit(make_rollout(env, config, nets)), fast_jit(ppo.make_update(config, nets))
    ts, state, obs, batch, _ = rollout(ts, state, obs)
    ts, _ = one(ts, batch)  # a non-trivial normalizer, Adam state and LR first
    ts, state, obs, batch, _ = rollout(ts, state, obs)
    if jax.process_count() == 1:
        result, metrics = one(ts, batch)
    else:
        mesh = make_mesh()
        sharding = NamedSharding(mesh, P(None, "data"))
        mine = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
        share = W // mesh.devices.size

        def global_array(x):  # this process's shards of the whole batch
            x = np.asarray(x)
            parts = [jax.device_put(x[:, (list(mesh.devices.flat).index(d)) * share:][:, :share], d) for d in mine]
            return jax.make_array_from_single_device_arrays(x.shape, sharding, parts)

        sharded = shard_update(ppo.make_update(config, nets, "data"), mesh, FAST_COMPILE)
        result, metrics = sharded(ts, jax.tree.map(global_array, batch))
    if jax.process_index() == 0:
        leaves = jax.tree.leaves((result.params, result.normalizer, result.opt_state, result.lr))
        np.savez(os.path.join(out, "update.npz"), *[np.asarray(x) for x in leaves],
                 kl=np.asarray(metrics["train/kl"]))


def train(out: str, iterations: int, resume: bool) -> None:
    import jax

    from algos import runner
    from algos.sharding import make_mesh
    from tests.toy_env import FAST_COMPILE, ToyCarryEnv, tiny_config

    devices = jax.devices()
    local = jax.local_devices()
    config = tiny_config(num_envs=W, num_steps=4, num_minibatches=2, update_epochs=2)
    envs = [ToyCarryEnv(num_envs=W // len(devices), num_robots=2, episode_length=5, arena=0.6) for _ in local]
    mesh = make_mesh(devices)
    ts, history = runner.train(envs, config, out, iterations, seed=3, resume=resume, checkpoint_every=1,
                               progress=False, mesh=mesh, compiler_options=FAST_COMPILE)
    print("RESULT" + json.dumps({"iterations": [h["iteration"] for h in history]}), flush=True)


def write(out: str) -> None:
    """Checkpoints, policy files and progress.json, rewritten until the process is killed."""
    import numpy as np

    from algos import checkpoint, policy_file, runner

    config, env, nets, state, obs, ts = setup()
    shapes = {k: tuple(v.shape[1:]) for k, v in obs.items()}
    padding = np.random.default_rng(0).standard_normal(4_000_000).astype(np.float32)  # a write that takes a while
    print("READY", flush=True)
    for i in range(1, 1_000_000):
        checkpoint.save_checkpoint(os.path.join(out, "checkpoints"), i, {"train_state": ts, "padding": padding + i},
                                   {"iteration": i}, keep=2)
        policy_file.save_policy(os.path.join(out, "policy"), ts, config, runner.env_info(env), shapes,
                                progress={"iteration": i})
        checkpoint.atomic_write(os.path.join(out, "progress.json"), json.dumps({"iteration": i}).encode())


if __name__ == "__main__":
    mode, out, port, processes, index = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    join(port, processes, index)
    if mode == "update":
        update(out)
    elif mode == "train":
        train(out, int(sys.argv[6]), "--resume" in sys.argv)
    else:
        write(out)
