import os

import jax
import numpy as np
import pytest

from algos import checkpoint as ckpt
from algos import ppo
from algos.ppo_config import PPOConfig, make_networks_from_config
from tests.toy_env import ToyCarryEnv, tiny_config


def _random_like(tree, seed=0):
    """Fill a pytree of shapes with random bits of the right dtypes (no XLA compile needed)."""
    rng = np.random.default_rng(seed)

    def fill(s):
        if np.issubdtype(s.dtype, np.floating):
            return rng.normal(size=s.shape).astype(s.dtype)
        if s.dtype == np.bool_:
            return rng.random(s.shape) < 0.5
        return rng.integers(0, np.iinfo(s.dtype).max, size=s.shape, dtype=s.dtype)

    return jax.tree.map(fill, tree)


@pytest.fixture(scope="module")
def train_state():
    # Real TrainState / env-state structures (optax states, normalizer, raw key) with random
    # contents, so every leaf carries non-trivial bits.
    env = ToyCarryEnv(num_envs=8, num_robots=3)
    config = tiny_config(num_envs=8)
    nets = make_networks_from_config(config, env.action_dim)
    env_state, obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    ts = jax.eval_shape(lambda o: ppo.init_train_state(jax.random.PRNGKey(0), config, nets, o), obs)
    return _random_like(ts), env.save_state(_random_like(env_state, seed=1))


def test_round_trip_bit_exact(train_state, tmp_path):
    ts, env_saved = train_state
    tree = {"train_state": ts, "env_state": env_saved}
    meta = {"iteration": 1, "config": PPOConfig().to_dict()}
    path = ckpt.save_checkpoint(tmp_path, 1, tree, meta)
    assert os.path.basename(path) == "ckpt_000000001.msgpack"
    restored, meta2 = ckpt.restore_checkpoint(path, target=tree)
    assert ckpt.tree_equal(restored, tree)
    assert meta2["iteration"] == 1
    assert PPOConfig.from_dict(meta2["config"]) == PPOConfig()  # JSON lists -> tuples
    assert isinstance(restored["train_state"], ppo.TrainState)
    assert restored["train_state"].key.dtype == np.uint32
    # A perturbed tree is detected as different (tree_equal is not vacuous).
    bumped = jax.tree.map(lambda x: x, tree)
    bumped["train_state"] = ts.replace(lr=ts.lr * 1.0000001 + 1e-9)
    assert not ckpt.tree_equal(bumped, tree)


def test_latest_and_keep(train_state, tmp_path):
    ts, _ = train_state
    assert ckpt.latest_checkpoint(tmp_path) is None
    for it in (5, 20, 10):
        ckpt.save_checkpoint(tmp_path, it, {"lr": ts.lr}, {"iteration": it})
    (tmp_path / ".tmp_junk.msgpack").write_bytes(b"partial")  # never a candidate
    assert ckpt.latest_checkpoint(tmp_path).endswith("ckpt_000000020.msgpack")
    ckpt.save_checkpoint(tmp_path, 30, {"lr": ts.lr}, {"iteration": 30}, keep=2)
    assert [os.path.basename(p) for p in ckpt.list_checkpoints(tmp_path)] == [
        "ckpt_000000020.msgpack",
        "ckpt_000000030.msgpack",
    ]


def test_failed_write_leaves_no_partial_file(train_state, tmp_path, monkeypatch):
    ts, _ = train_state
    good = ckpt.save_checkpoint(tmp_path, 1, {"train_state": ts}, {"iteration": 1})
    before = sorted(os.listdir(tmp_path))

    def crash(fd):  # the data is written but the process "dies" before it is durable
        raise OSError("simulated crash during fsync")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError, match="simulated"):
        ckpt.save_checkpoint(tmp_path, 2, {"train_state": ts}, {"iteration": 2})
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == before  # no temp file, no half-written ckpt_2
    assert ckpt.latest_checkpoint(tmp_path) == good
    restored, meta = ckpt.restore_checkpoint(good, target={"train_state": ts})
    assert meta["iteration"] == 1 and ckpt.tree_equal(restored, {"train_state": ts})
