"""The bf16 matmul path (``PPOConfig.matmul_dtype="bfloat16"``): bf16 operands, float32
parameters, accumulation and outputs, forward and backward; checked against float32 on the
same parameters and batch."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algos import losses, ppo
from algos.rollout import make_rollout
from algos.ppo_config import PPOConfig, make_networks_from_config
from tests.toy_env import ToyCarryEnv, fast_jit, tiny_config

W, T = 16, 8
RTOL = 2e-2  # of the output's scale: bf16 keeps 8 mantissa bits (relative rounding 2^-9)


def toy_rollout(config, networks):
    """``(train_state, batch)``: ``config``'s fresh train state and one rollout of a toy N = 2 team."""
    env = ToyCarryEnv(num_envs=config.num_envs, num_robots=2, episode_length=5, arena=0.6)
    env_state, obs = fast_jit(env.reset)(jax.random.PRNGKey(0))
    ts = fast_jit(lambda k, o: ppo.init_train_state(k, config, networks, o))(jax.random.PRNGKey(1), obs)
    ts, _, _, batch, _ = fast_jit(make_rollout(env, config, networks))(ts, env_state, obs)
    return ts, batch


@pytest.fixture(scope="module")
def setup():
    # float32 CNN activations and im2col convs: every matmul of the network is one matmul_dtype decides
    configs = {d: tiny_config(num_envs=W, num_steps=T, matmul_dtype=d, cnn_dtype="float32", conv_impl="im2col")
               for d in ("float32", "bfloat16")}
    nets = {d: make_networks_from_config(c, 16 * 2) for d, c in configs.items()}
    ts, batch = toy_rollout(configs["float32"], nets["float32"])
    return dict(configs=configs, nets=nets, ts=ts, batch=batch)


def full_batch_loss(config, networks, params, ts, batch):
    """The PPO loss over the whole rollout (one minibatch of every sample), in float32."""
    samples = ppo.gae_samples(config, batch)
    return ppo.make_loss(config, networks)(params, ts.normalizer, samples,
                                           losses.normalize_advantages(samples.advantage, None))[0]


def scaled_close(got, want, rtol=RTOL):
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * float(np.max(np.abs(want))))


def test_bf16_actor_critic_and_gradients_match_float32_on_the_same_params(setup):
    ts, batch, nets = setup["ts"], setup["batch"], setup["nets"]
    config = setup["configs"]["float32"]
    net_obs = ppo.network_inputs(config, nets["float32"], ts.normalizer, batch.obs)
    out = {d: fast_jit(lambda p, o, n=n: (*n.actor(p, o), n.critic(p, o)))(ts.params, net_obs) for d, n in nets.items()}
    (mean32, log_std32, value32), (mean16, log_std16, value16) = out["float32"], out["bfloat16"]
    assert mean16.dtype == value16.dtype == jnp.float32
    scaled_close(mean16, mean32)
    scaled_close(value16, value32)
    np.testing.assert_array_equal(log_std16, log_std32)  # a parameter, no matmul
    assert not np.array_equal(mean16, mean32)  # the bf16 path is taken
    # The loss gradient: float32 leaves, the same direction.
    grads = {d: fast_jit(jax.grad(lambda p, n=n: full_batch_loss(config, n, p, ts, batch)))(ts.params)
             for d, n in nets.items()}
    g32, g16 = (jnp.concatenate([x.ravel() for x in jax.tree.leaves(grads[d])]) for d in ("float32", "bfloat16"))
    assert g16.dtype == jnp.float32
    cosine = float(g32 @ g16 / (jnp.linalg.norm(g32) * jnp.linalg.norm(g16)))
    assert cosine > 0.999, cosine


def test_bf16_matmuls_take_bf16_operands_and_give_float32_forward_and_backward(setup):
    ts, batch = setup["ts"], setup["batch"]

    def dots(matmul_dtype):
        config, nets = setup["configs"][matmul_dtype], setup["nets"][matmul_dtype]
        grad = jax.jit(jax.grad(lambda p: full_batch_loss(config, nets, p, ts, batch)))
        hlo = grad.lower(ts.params).as_text()
        return re.findall(r"stablehlo\.dot_general .*: \((tensor<[^>]*>), (tensor<[^>]*>)\) -> (tensor<[^>]*>)", hlo)

    low, plain = dots("bfloat16"), dots("float32")
    assert len(low) == len(plain) > 20  # forward and backward: convs, latents, MLPs, heads
    assert all(a.endswith("xbf16>") and b.endswith("xbf16>") and out.endswith("xf32>") for a, b, out in low), low
    assert all("bf16" not in "".join(d) for d in plain)


def test_one_bf16_update_reaches_the_float32_update_loss(setup):
    ts, batch = setup["ts"], setup["batch"]
    config32, nets32 = setup["configs"]["float32"], setup["nets"]["float32"]
    after = {d: fast_jit(ppo.make_update(setup["configs"][d], setup["nets"][d]))(ts, batch) for d in setup["configs"]}
    loss = fast_jit(lambda p: full_batch_loss(config32, nets32, p, ts, batch))
    before, loss32, loss16 = loss(ts.params), loss(after["float32"][0].params), loss(after["bfloat16"][0].params)
    assert loss32 < before and loss16 < before  # both updates improve the objective
    assert abs(float(loss16 - loss32)) < 0.01 * abs(float(before - loss32)), (before, loss32, loss16)
    m32, m16 = after["float32"][1], after["bfloat16"][1]
    np.testing.assert_allclose(m16["train/loss"], m32["train/loss"], rtol=RTOL)
    assert float(m16["train/learning_rate"]) == float(m32["train/learning_rate"])
    leaves = [jax.tree.leaves(t.params) for t in (ts, after["float32"][0], after["bfloat16"][0])]
    assert all(x.dtype == jnp.float32 for x in leaves[2])  # parameters and optimizer stay float32
    step32, step16 = (jnp.concatenate([(a - b).ravel() for a, b in zip(new, leaves[0])]) for new in leaves[1:])
    assert float(step32 @ step16 / (jnp.linalg.norm(step32) * jnp.linalg.norm(step16))) > 0.99


def test_training_cli_ppo_set_reaches_the_networks():
    from algos.ppo_config import resolve_ppo_config as ppo_config
    from newtoncarry.overrides import parse_overrides
    from scenarios.train import parse_args

    args = parse_args(["--ppo-set", "matmul_dtype=bfloat16"])
    config = ppo_config(args.envs, args.encoder, parse_overrides(args.ppo_overrides))
    assert config.network.matmul_dtype == "bfloat16" and PPOConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="matmul_dtype"):
        make_networks_from_config(PPOConfig.from_flat(matmul_dtype="float16"), 32)


@pytest.mark.parametrize("arch", ["set", "decentralized"])
def test_set_archs_take_bf16_in_the_cnn_and_token_mlp_on_the_float32_parameters(arch):
    """The set and decentralized networks: the same parameter tree in both dtypes (a policy can
    switch), outputs and gradients close to float32's, bf16 operands in some matmuls only (the
    CNN and the token MLP; attention and heads stay float32)."""
    from tests.test_set_policy import team_obs

    nets = {d: make_networks_from_config(tiny_config(policy_arch=arch, matmul_dtype=d), 32)
            for d in ("float32", "bfloat16")}
    obs = team_obs(3, batch=4, seed=2)
    params = fast_jit(nets["float32"].init)(jax.random.PRNGKey(0), team_obs(2))
    assert jax.tree.structure(fast_jit(nets["bfloat16"].init)(jax.random.PRNGKey(0), team_obs(2))) == \
        jax.tree.structure(params)

    def objective(n):
        return lambda p, o: jnp.sum(n.actor(p, o)[0] ** 2) + jnp.sum(n.critic(p, o))

    out = {d: fast_jit(lambda p, o, n=n: (n.actor(p, o)[0], n.critic(p, o)))(params, obs) for d, n in nets.items()}
    for got, want in zip(out["bfloat16"], out["float32"]):
        assert got.dtype == jnp.float32 and not np.array_equal(got, want)
        scaled_close(got, want)
    grads = [jnp.concatenate([g.ravel() for g in jax.tree.leaves(fast_jit(jax.grad(objective(nets[d])))(params, obs))])
             for d in ("float32", "bfloat16")]
    assert float(grads[0] @ grads[1] / (jnp.linalg.norm(grads[0]) * jnp.linalg.norm(grads[1]))) > 0.999
    hlo = jax.jit(jax.grad(objective(nets["bfloat16"]))).lower(params, obs).as_text()
    operands = re.findall(r"stablehlo\.dot_general .*: \((tensor<[^>]*>), (tensor<[^>]*>)\)", hlo)
    low = [ops for ops in operands if all(t.endswith("xbf16>") for t in ops)]
    assert 0 < len(low) < len(operands), (len(low), len(operands))
