"""Team-size-agnostic actor-critics: one token per robot, one parameter set for every N (Flax linen).

``PPOConfig.policy_arch`` selects one of them (the paper's network, ``algos.networks``, is
``"per_robot"``):

- ``"set"``: the robots' tokens exchange information through ``set_layers`` mixing blocks
  (self-attention or mean/max pooling); permuting the robots permutes the actions and leaves
  the value unchanged.
- ``"decentralized"``: the actor has no mixing block, so robot i's action is a function of its
  own inputs and the 6 shared values only; the critic is the set critic (centralized training,
  decentralized execution). A set critic rather than the paper's keeps the whole policy free of
  N: one policy file and one normalizer serve every team size.

Observation contract (batch dims ``[...]``; N, any team size, is read from the inputs):

- ``obs["payload"]``      ``[..., 6]``: command x scale (3) and payload-frame gravity (3), shared;
- ``obs["robots"]``       ``[..., N, 58]``: each robot's proprioception block (``newtoncarry/env.py``);
- ``obs["robot_anchor"]`` ``[..., N, 3]``: its hinge anchor in the payload frame [m];
- ``obs["height_scan"]``  ``[..., N, 24, 12]``;
- ``obs["robot_mask"]``   ``[..., N]`` bool, optional: False marks an absent (padding) robot, whose
  inputs may hold anything; without it every robot is present.

Actions ``[..., 16 N]``: robot i's 16 joint targets at ``16 i : 16 (i + 1)``, zero for absent robots.

Architecture (actor and critic have separate weights; d = ``hidden_sizes[-1]``):
    token_i = MLP ``hidden_sizes``, ELU, of concat(robots_i 58, latent_i, anchor_i 3, payload 6),
              latent_i from ``networks.HeightScanEncoder`` (one CNN shared by every robot)
    mixing  = ``set_layers`` pre-LayerNorm residual blocks:
              ``x += MultiHeadAttention(LN x)`` (``set_heads`` heads; absent robots masked as keys)
              or, ``set_mixing="pool"``, ``x += Dense d (concat(LN x_i, masked mean_j, max_j LN x_j))``;
              then ``x += Dense d (ELU (Dense 2d (LN x)))``; a final LN
    actor   = per token ``Dense 16`` (orthogonal 0.01 init), learned ``log_std[16]`` shared by robots
    critic  = ``Dense 1 (ELU (Dense d (concat(masked mean, masked max) over the tokens)))``
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from algos.layers import dense
from algos.networks import (CRITIC_SCANS, SCAN_LATENTS, Networks, Obs, ScanEncoders, actor_critic_functions,
                            check_choice, check_dtypes, critic_on_actor_latents)
from newtoncarry.joints import NUM_JOINTS

SET_ARCHS = ("set", "decentralized")
SET_MIXINGS = ("attention", "pool")
ROBOT_ACTIONS = NUM_JOINTS
"""Joint targets per robot (12 legs + 4 arm)."""
OBS_KEYS = ("payload", "robots", "robot_anchor", "height_scan")
MASK_KEY = "robot_mask"
ROBOT_INPUTS = ("robots", "robot_anchor", "height_scan")
PER_ROBOT_KEYS = ROBOT_INPUTS + (MASK_KEY,)
PROPRIO_VIEWS = ("payload", "robots")
"""The keys that hold ``proprio``'s values for these networks (``PPOConfig.normalize_keys``)."""


def masked_mean_max(x: jax.Array, mask: jax.Array) -> jax.Array:
    """``[B, N, d]``, mask ``[B, N]`` -> ``[B, 2d]``: mean and max over the present robots."""
    m = mask[..., None]
    mean = jnp.sum(jnp.where(m, x, 0.0), axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1)
    # The max as the value at the argmax, not jnp.max: its gradient divides by the count of entries
    # equal to the max, 0 when XLA computes x twice with other rounding (NaN gradients at -O0, CPU).
    masked = jnp.where(m, x, jnp.finfo(x.dtype).min)
    top = jnp.sum(masked * jax.nn.one_hot(jnp.argmax(masked, axis=1), x.shape[1], axis=1), axis=1)
    return jnp.concatenate([mean, jnp.where(jnp.any(m, axis=1), top, 0.0)], axis=-1)


def team_inputs(obs: Obs) -> tuple[tuple[int, ...], dict, jax.Array]:
    """``(batch_shape, inputs, mask)``: every input with its batch dims flattened to one
    (``[B, ...]``), the absent robots' inputs zeroed, and the mask ``[B, N]`` bool."""
    batch_shape = obs["payload"].shape[:-1]
    latents = (SCAN_LATENTS,) if SCAN_LATENTS in obs else ()  # the actor's, for a critic_scan="actor" critic
    flat = {k: obs[k].reshape(-1, *obs[k].shape[len(batch_shape):]) for k in OBS_KEYS + latents}
    b, n = flat["robots"].shape[:2]
    mask = obs[MASK_KEY].reshape(b, n).astype(bool) if MASK_KEY in obs else jnp.ones((b, n), bool)
    for k in ROBOT_INPUTS + latents:
        # Whatever a padding slot holds (even NaN) must not reach a present robot.
        x = flat[k]
        flat[k] = jnp.where(mask.reshape(b, n, *(1,) * (x.ndim - 2)), x, 0.0)
    return batch_shape, flat, mask


class MixingBlock(nn.Module):
    """Pre-LayerNorm residual block over the robots' tokens ``[B, N, d]``: the only place where
    one robot's token reads another's. Permutation-equivariant; absent robots are never read."""

    mixing: str = "attention"
    num_heads: int = 4

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        d = x.shape[-1]
        h = nn.LayerNorm()(x)
        if self.mixing == "attention":
            # Mask keys only: an absent robot's own row is computed but never read.
            attention = nn.MultiHeadDotProductAttention(self.num_heads, qkv_features=d, out_features=d)
            x = x + attention(h, h, mask=mask[:, None, None, :])
        elif self.mixing == "pool":
            team = jnp.broadcast_to(masked_mean_max(h, mask)[:, None, :], (*h.shape[:2], 2 * d))
            x = x + nn.Dense(d)(jnp.concatenate([h, team], axis=-1))
        else:
            raise ValueError(f"set_mixing must be one of {SET_MIXINGS}, got {self.mixing!r}")
        return x + nn.Dense(d)(nn.elu(nn.Dense(2 * d)(nn.LayerNorm()(x))))


class _TeamHead(nn.Module):
    """Token and mixing settings shared by the actor and the critic (separate weights)."""

    conv_channels: tuple[int, int] = (16, 32)
    latent_dim: int = 64
    hidden_sizes: tuple[int, ...] = (512, 256, 128)
    conv_impl: str = "im2col"
    mixing: str = "attention"
    mixing_layers: int = 2
    num_heads: int = 4
    encode_scans: bool = True
    """False: no CNN of its own; the scan latents come in as ``obs[SCAN_LATENTS]`` (``critic_scan="actor"``)."""
    matmul_dtype: str = "float32"
    """The CNN's and the token MLP's matmul operands (``layers.matmul``): they are nearly all of the
    flops and bytes; the mixing blocks, LayerNorms and heads stay float32."""
    cnn_dtype: str = "float32"
    """The CNN's activations (``networks.HeightScanEncoder``); its latents are float32."""

    def tokens(self, obs: Obs) -> tuple[tuple[int, ...], jax.Array, jax.Array]:
        """``(batch_shape, tokens [B, N, d], mask [B, N])``: one encoder for every robot, then mixing."""
        batch_shape, inputs, mask = team_inputs(obs)
        robots, payload = inputs["robots"], inputs["payload"]
        if self.encode_scans:
            latents = scan_encoders(self.conv_channels, self.latent_dim, self.conv_impl,
                                    self.matmul_dtype, self.cnn_dtype)(inputs["height_scan"])
        else:
            latents = inputs[SCAN_LATENTS]
        shared = jnp.broadcast_to(payload[:, None, :], (*robots.shape[:2], payload.shape[-1]))
        x = jnp.concatenate([robots, latents, inputs["robot_anchor"], shared], axis=-1)
        for size in self.hidden_sizes:
            x = nn.elu(dense(size, self.matmul_dtype)(x))
        for _ in range(self.mixing_layers):
            x = MixingBlock(self.mixing, self.num_heads)(x, mask)
        return batch_shape, nn.LayerNorm()(x), mask


def present_scans(obs: Obs) -> jax.Array:
    """``obs["height_scan"]`` with an absent robot's zeroed, as ``team_inputs`` gives the encoder:
    whatever a padding slot holds (even NaN) stays out of the latents' gradient."""
    if MASK_KEY not in obs:
        return obs["height_scan"]
    return jnp.where(obs[MASK_KEY].astype(bool)[..., None, None], obs["height_scan"], 0.0)


def scan_encoders(conv_channels, latent_dim: int, conv_impl: str, matmul_dtype: str = "float32",
                  cnn_dtype: str = "float32") -> ScanEncoders:
    """The one CNN every robot's scan goes through (the actor's, and the critic's unless it reads the actor's)."""
    return ScanEncoders("shared", tuple(conv_channels), latent_dim, conv_impl, matmul_dtype, cnn_dtype)


#: where linen puts the actor's CNN in its parameters (``critic_scan="actor"`` reads it there)
ACTOR_ENCODER_PATH = ("ScanEncoders_0",)


class SetActor(_TeamHead):
    """Gaussian policy: obs -> (mean ``[..., 16 N]``, log_std ``[16 N]``)."""

    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: Obs) -> tuple[jax.Array, jax.Array]:
        batch_shape, x, mask = self.tokens(obs)
        n = x.shape[1]
        # Small output init so the initial policy mean is ~0 and exploration is set by log_std.
        mean = nn.Dense(ROBOT_ACTIONS, kernel_init=nn.initializers.orthogonal(0.01))(x)
        mean = jnp.where(mask[..., None], mean, 0.0)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (ROBOT_ACTIONS,))
        return mean.reshape(*batch_shape, n * ROBOT_ACTIONS), jnp.tile(log_std, n)


class SetCritic(_TeamHead):
    """Team value: obs -> value ``[...]``, invariant to the robots' order."""

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        batch_shape, x, mask = self.tokens(obs)
        team = nn.elu(nn.Dense(x.shape[-1])(masked_mean_max(x, mask)))
        return nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(team)[..., 0].reshape(batch_shape)


def make_set_networks(
    action_dim: int,
    policy_arch: str = "set",
    set_mixing: str = "attention",
    set_layers: int = 2,
    set_heads: int = 4,
    init_log_std: float = 0.0,
    critic_scan: str = "own",
    **sizes,
) -> Networks:
    """Build a set or decentralized actor-critic. ``action_dim`` (``16 N`` of the training team)
    is recorded only: the same parameters act for any N. ``critic_scan``: as for
    ``networks.make_networks`` (``"actor"``: the critic reads the actor's scan latents, held out
    of the value loss's gradient; ``"shared"``: trained by it too). ``sizes``: ``hidden_sizes``,
    ``latent_dim``, ``conv_channels``, ``conv_impl``, ``matmul_dtype``, ``cnn_dtype`` as for
    ``networks.make_networks`` (bf16 operands in the CNN and the token MLP only, ``_TeamHead.matmul_dtype``)."""
    check_choice("policy_arch", policy_arch, SET_ARCHS)
    check_choice("set_mixing", set_mixing, SET_MIXINGS)
    check_choice("critic_scan", critic_scan, CRITIC_SCANS)
    if action_dim % ROBOT_ACTIONS:
        raise ValueError(f"action_dim must be {ROBOT_ACTIONS} per robot, got {action_dim}")
    check_dtypes(sizes.get("matmul_dtype", "float32"), sizes.get("cnn_dtype", "float32"))
    sizes = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in sizes.items()}
    head_kw = dict(sizes, mixing=set_mixing, mixing_layers=set_layers, num_heads=set_heads)
    # Decentralized: no mixing block in the actor, so no path from a teammate's inputs to an action.
    actor_layers = set_layers if policy_arch == "set" else 0
    actor = SetActor(init_log_std=init_log_std, **dict(head_kw, mixing_layers=actor_layers))
    critic = SetCritic(**dict(head_kw, encode_scans=critic_scan == "own"))
    init, actor_fn, critic_fn = actor_critic_functions(actor, critic, OBS_KEYS)
    joint = None
    if critic_scan != "own":
        encoders = scan_encoders(actor.conv_channels, actor.latent_dim, actor.conv_impl, actor.matmul_dtype,
                                 actor.cnn_dtype)
        init, actor_fn, critic_fn, joint = critic_on_actor_latents(init, actor_fn, critic_fn, actor, encoders,
                                                                   ACTOR_ENCODER_PATH, critic_scan == "shared", present_scans)
    return Networks(init, actor_fn, critic_fn, action_dim, "shared", obs_keys=OBS_KEYS, optional_obs_keys=(MASK_KEY,),
                    per_robot_keys=PER_ROBOT_KEYS, joint=joint)
