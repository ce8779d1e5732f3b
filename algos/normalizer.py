"""Running mean / variance observation normalizer (parallel Welford, Chan et al. 1979).

State is a pytree ``{key: RunningStats}`` for ``OBS_KEYS`` (``proprio``, ``height_scan``), with
per-element statistics of shape ``obs[key].shape[batch_ndim:]`` (e.g. ``[6+58N]`` and
``[N, 24, 12]``). Per-robot keys of the team-size-agnostic networks can be pooled over the robot
axis instead (``[58]`` for ``robots [N, 58]``). Other observation keys pass through untouched.

Chan's pairwise combination of (n_a, μ_a, M2_a) and (n_b, μ_b, M2_b), δ = μ_b - μ_a, n = n_a + n_b:
    μ  = μ_a + δ n_b / n
    M2 = M2_a + M2_b + δ² n_a n_b / n
and var = M2 / n. With ``axis_name`` the batch statistics are first reduced exactly across
devices: n = Σ_g n_g, μ = Σ_g n_g μ_g / n, M2 = Σ_g [M2_g + n_g (μ_g - μ)²], so G devices
give the same statistics as one device on the concatenated batch.

The count is float32 (not int32, which would overflow after ~4e4 iterations of 2048x24
samples). Counts that are multiples of the per-iteration batch (49152 = 3*2^14) stay exactly
representable up to ~2^38 samples; beyond that only the weight of new batches is slightly off.
"""

from __future__ import annotations

from typing import Mapping

import flax.struct
import jax
import jax.numpy as jnp
from jax import lax

from algos.networks import OBS_KEYS


@flax.struct.dataclass
class RunningStats:
    """Sufficient statistics of one observation entry."""

    count: jax.Array  # [] float32, number of samples seen
    mean: jax.Array  # [*feature_shape]
    m2: jax.Array  # [*feature_shape], Σ (x - mean)²


NormalizerState = dict  # {key: RunningStats}


def init_normalizer(
    example_obs: Mapping[str, jax.Array], keys=OBS_KEYS, pooled_over_robots=()
) -> NormalizerState:
    """Empty statistics; ``example_obs[key]`` is ``[B, *feature_shape]`` (one batch dim).

    Keys in ``pooled_over_robots`` are ``[B, N, *feature]``: one statistic of shape ``feature``
    serves every robot (the robot axis counts as samples), so the state fits any team size.
    """

    def feature_shape(k):
        return example_obs[k].shape[2:] if k in pooled_over_robots else example_obs[k].shape[1:]

    return {
        k: RunningStats(
            count=jnp.zeros((), jnp.float32),
            mean=jnp.zeros(feature_shape(k), jnp.float32),
            m2=jnp.zeros(feature_shape(k), jnp.float32),
        )
        for k in keys
    }


def _batch_stats(x: jax.Array, feature_shape, axis_name: str | None) -> RunningStats:
    """Statistics of a batch ``[..., *feature_shape]``, reduced across ``axis_name`` if given."""
    x = x.reshape(-1, *feature_shape).astype(jnp.float32)
    n = jnp.asarray(x.shape[0], jnp.float32)
    mean = jnp.mean(x, axis=0)
    m2 = jnp.sum((x - mean) ** 2, axis=0)
    if axis_name is None:
        return RunningStats(n, mean, m2)
    n_total = lax.psum(n, axis_name)
    mean_total = lax.psum(n * mean, axis_name) / n_total
    # Shift each device's M2 to the global mean before summing (exact parallel variance).
    m2_total = lax.psum(m2 + n * (mean - mean_total) ** 2, axis_name)
    return RunningStats(n_total, mean_total, m2_total)


def _combine(a: RunningStats, b: RunningStats) -> RunningStats:
    n = a.count + b.count
    delta = b.mean - a.mean
    # μ = μ_a + δ n_b / n ;  M2 = M2_a + M2_b + δ² n_a n_b / n
    mean = a.mean + delta * (b.count / n)
    m2 = a.m2 + b.m2 + delta**2 * (a.count * b.count / n)
    return RunningStats(n, mean, m2)


def update_normalizer(
    state: NormalizerState, obs: Mapping[str, jax.Array], axis_name: str | None = None
) -> NormalizerState:
    """Fold a batch of observations (any leading batch dims, e.g. ``[T, W, ...]``) into the stats."""
    return {
        k: _combine(s, _batch_stats(obs[k], s.mean.shape, axis_name)) for k, s in state.items()
    }


def normalize(
    state: NormalizerState,
    obs: Mapping[str, jax.Array],
    clip: float = 5.0,
    eps: float = 1e-8,
) -> dict:
    """``clip((x - μ) / sqrt(var + eps), ±clip)`` for the normalized keys; others unchanged.

    Before any data (count == 0) the transform is the identity up to clipping.
    """
    out = dict(obs)
    for k, s in state.items():
        has_data = s.count > 0
        mean = jnp.where(has_data, s.mean, 0.0)
        var = jnp.where(has_data, s.m2 / jnp.maximum(s.count, 1.0), 1.0)
        out[k] = jnp.clip((obs[k] - mean) / jnp.sqrt(var + eps), -clip, clip)
    return out


def variance(stats: RunningStats) -> jax.Array:
    """Population variance M2 / n (0 where no data)."""
    return stats.m2 / jnp.maximum(stats.count, 1.0)
