"""Shared fixtures: a tiny untrained policy file and its one-world environment on Warp's CPU.

MuJoCo picks its OpenGL backend when it is first imported (``newtoncarry.sim.simulator`` imports it
through MuJoCo Warp, before any test runs), so the headless one is chosen here."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# One on-disk XLA compilation cache for the whole run, both xdist workers and the subprocess
# tests (they inherit the environment): compile time, not run time, dominates these tests,
# and many of them build the same programs (the same tiny team, the same PPO update). Keyed by
# the program and the JAX version, so a stale entry is never used.
_JAX_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "jax-compile")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _JAX_CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# LLVM -O0 for every XLA program of the run (tests.toy_env.FAST_COMPILE does it per jit where a
# test passes it): 17 % less CPU time over the CLI and evaluation tests, which jit with defaults.
# XLA's older (non-MLIR) CPU fusion emitters compile the N = 2 team's step in 2 s instead of 5
# at the same run time: 4 CPU-minutes less over the run. Toy PPO loops that run for many
# iterations opt back in (tests.toy_env.MANY_ITERATIONS): their programs run 3x slower without.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false").strip()

import pytest  # noqa: E402

TINY_NETWORKS = dict(hidden_sizes=(32, 32), latent_dim=8, conv_channels=(4, 4))


def write_tiny_policy(directory, robots: int = 2, action_gain: float = 100.0, seed: int = 0,
                      learning_rate: float = 1e-3, **config) -> str:
    """An untrained policy file with small networks (``config``: other PPOConfig fields). The
    normalizer has seen random data (so the normalization is not the identity) and the mean
    head is scaled by ``action_gain`` so that the team visibly moves; ``learning_rate`` is the
    adaptive rate it records as its training's last."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from algos import ppo
    from algos.ppo_config import PPOConfig, make_networks_from_config
    from algos.normalizer import init_normalizer, update_normalizer
    from algos.policy_file import save_policy
    from newtoncarry.mdp.observations import observation_shapes
    from tests.toy_env import FAST_COMPILE

    config = PPOConfig.from_flat(num_envs=1, **(TINY_NETWORKS | config))
    networks = make_networks_from_config(config, 16 * robots)
    shapes = {k: observation_shapes(robots)[k] for k in networks.obs_keys}
    rng = np.random.default_rng(seed)  # numpy: eager jax.random takes seconds to compile here
    obs = {k: jnp.asarray(2.0 * rng.normal(size=(64, *s)) + 0.5, jnp.float32) for k, s in shapes.items()}
    key = jax.random.PRNGKey(seed)
    # jitted: eager Flax init takes ~10 s on this CPU
    params = jax.jit(networks.init, compiler_options=FAST_COMPILE)(key, {k: v[:1] for k, v in obs.items()})
    head = params["actor"]["Dense_0"]
    params["actor"]["Dense_0"] = dict(head, kernel=head["kernel"] * action_gain)
    normalizer = update_normalizer(init_normalizer(obs, keys=config.normalize_keys), obs)
    state = ppo.TrainState(params=params, opt_state=None, normalizer=normalizer, lr=jnp.float32(learning_rate),
                           key=key, iteration=jnp.zeros((), jnp.int32))
    return save_policy(str(directory), state, config, {"num_robots": robots, "action_dim": 16 * robots}, shapes,
                       scenario={"robots": robots, "terrain": "flat"})


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory):
    return write_tiny_policy(tmp_path_factory.mktemp("policy") / "tiny")


@pytest.fixture(scope="session")
def tiny_policy(tiny_policy_dir):
    from algos.policy_file import load_policy

    return load_policy(tiny_policy_dir)


@pytest.fixture(scope="session")
def tiny_env(tiny_policy):
    """The tiny policy's environment with one world, as the replay tools build it."""
    from eval.export.replay import replay_env

    return replay_env(tiny_policy, "cpu")


# The files that take longest from empty caches (2 cores), longest first after the two that
# compile most of the Warp kernels, so that no long file starts last while the other worker
# idles (pyproject's --no-loadscope-reorder keeps this order; xdist would order by test count).
SLOW_FILES_FIRST = ("test_model.py", "test_terrain_collider.py", "test_multidevice.py", "test_set_policy.py",
                    "test_runner.py", "test_env.py", "test_mixed_training.py", "test_suite.py", "test_bench.py",
                    "test_graph_capture.py", "test_shipped_policies.py", "test_train_real_env.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept
