"""PPO math: GAE, clipped surrogate, clipped value loss, diagonal-Gaussian helpers.

All functions are pure and jittable. Shapes: ``T`` = rollout steps, ``B`` = envs (or samples),
``A`` = action dim. Losses are *means* over samples, which is what makes the data-parallel
update exact: the mean of equal-sized per-device means is the global mean.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

_LOG_2PI = math.log(2.0 * math.pi)


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with exact time-out bootstrapping.

    Args (all ``[T, B]``):
        rewards: r_t.
        values: V(s_t) of the observation the action was taken in.
        next_values: V(s'_t) of the *pre-reset* next observation (``info["final_obs"]``), so a
            truncated step still bootstraps from the state it actually reached.
        terminated: true terminal (no bootstrap).
        truncated: time-out / external reset (bootstrap, but do not propagate A_{t+1}).
    Returns:
        advantages ``[T, B]`` and returns ``[T, B]`` (= advantages + values, the value target).
    """
    not_term = 1.0 - terminated.astype(rewards.dtype)
    not_done = 1.0 - jnp.logical_or(terminated, truncated).astype(rewards.dtype)
    # δ_t = r_t + γ (1 - term_t) V(s'_t) - V(s_t)
    deltas = rewards + gamma * not_term * next_values - values

    def backward(adv_next, xs):
        delta, nd = xs
        # A_t = δ_t + γ λ (1 - done_t) A_{t+1}: episodes do not leak across resets.
        adv = delta + gamma * lam * nd * adv_next
        return adv, adv

    _, advantages = lax.scan(
        backward, jnp.zeros_like(rewards[0]), (deltas, not_done), reverse=True
    )
    return advantages, advantages + values


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis: ``[..., A] -> [...]``."""
    z = (x - mean) * jnp.exp(-log_std)
    # log p = -1/2 Σ_i [ z_i² + 2 log σ_i + log 2π ]
    return -0.5 * jnp.sum(z**2 + 2.0 * log_std + _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian: ``[..., A] -> [...]``; H = Σ_i (1/2 + 1/2 log 2π + log σ_i)."""
    return jnp.sum(0.5 + 0.5 * _LOG_2PI + log_std, axis=-1)


def gaussian_kl(
    mean_old: jax.Array, log_std_old: jax.Array, mean_new: jax.Array, log_std_new: jax.Array
) -> jax.Array:
    """Analytic KL(old || new) of diagonal Gaussians, summed over the last axis (as rsl_rl).

    KL = Σ_i [ log(σ_new/σ_old) + (σ_old² + (μ_old - μ_new)²) / (2 σ_new²) - 1/2 ].
    Uses log-std differences directly (rsl_rl adds 1e-5 inside the log of the ratio).
    """
    var_new = jnp.exp(2.0 * log_std_new)
    var_old = jnp.exp(2.0 * log_std_old)
    kl = log_std_new - log_std_old + (var_old + (mean_old - mean_new) ** 2) / (2.0 * var_new) - 0.5
    return jnp.sum(kl, axis=-1)


def normalize_advantages(
    advantages: jax.Array, axis_name: str | None = None, eps: float = 1e-8
) -> jax.Array:
    """(A - mean) / (std + eps) over all samples; with ``axis_name``, mean/std are global.

    Population std (not Bessel-corrected). In data-parallel mode every device holds an
    equal-size shard, so the pmean of local means is the global mean, and the pmean of local
    mean squared deviations from the global mean is the global variance - exactly.
    """
    mean = jnp.mean(advantages)
    if axis_name is not None:
        mean = lax.pmean(mean, axis_name)
    var = jnp.mean((advantages - mean) ** 2)
    if axis_name is not None:
        var = lax.pmean(var, axis_name)
    return (advantages - mean) / (jnp.sqrt(var) + eps)


def clipped_policy_loss(
    log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, clip_eps: float
) -> tuple[jax.Array, jax.Array]:
    """PPO clipped surrogate (to minimize) and clip fraction; ``advantages`` ``[B]``, log-probs
    ``[B]`` or ``[B, K]``: one ratio per factor of the action (a robot's joints), each clipped.

    ρ = exp(log π - log π_old);  L = mean( max( -A ρ, -A clip(ρ, 1-ε, 1+ε) ) ).
    """
    ratio = jnp.exp(log_prob - old_log_prob)
    advantages = advantages.reshape(advantages.shape + (1,) * (ratio.ndim - advantages.ndim))
    surrogate = -advantages * ratio
    surrogate_clipped = -advantages * jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    loss = jnp.mean(jnp.maximum(surrogate, surrogate_clipped))
    clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
    return loss, clip_frac


def clipped_value_loss(
    values: jax.Array, old_values: jax.Array, returns: jax.Array, clip_eps: float
) -> jax.Array:
    """rsl_rl clipped value loss, inputs ``[B]``.

    V_clip = V_old + clip(V - V_old, -ε, ε);  L = mean( max( (V - R)², (V_clip - R)² ) ).
    (No 1/2 factor, as in rsl_rl; scale with ``vf_coef``.)
    """
    values_clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
    return jnp.mean(jnp.maximum((values - returns) ** 2, (values_clipped - returns) ** 2))
