"""The PPO rollout: ``num_steps`` env steps of every env in one ``lax.scan``, sampling from the
current policy, storing a ``ppo.Transition`` per step and reducing the env's ``info`` to scalars.

The rollout normalizes observations with the statistics in ``train_state.normalizer``; the
update folds the rollout's raw observations into them only after its losses (``algos.ppo``).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
from jax import lax

from algos import losses
from algos.networks import Networks
from algos.ppo import TrainState, Transition, network_inputs
from algos.ppo_config import PPOConfig
import newtoncarry.mdp.metrics as metric_names


def sample_action(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(action, log_prob)`` of one draw from the diagonal Gaussian; ``log_std`` as ``mean``'s shape."""
    # a = μ + σ ε, ε ~ N(0, I); the env is responsible for clipping/scaling actions.
    action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return action, losses.gaussian_log_prob(action, mean, log_std)


def _info_step_metrics(info: Mapping[str, Any], done: jax.Array, num_envs: int) -> dict:
    """Per-step reductions of ``info`` (all scalars):

    - ``mean``: mean over envs of every ``[W]`` float entry (``final_obs`` excluded; entries of
      other shapes are ignored), plus every ``info["log"]`` scalar as given;
    - ``done_sum``: for ``episode/*`` ``[W]`` entries (per-episode values valid only where
      done) the sum over the envs that are done at this step.
    """
    done_f = done.astype(jnp.float32)
    means, done_sums = {}, {}
    for k, v in info.items():
        if k in (metric_names.FINAL_OBS, metric_names.LOG) or not isinstance(v, jax.Array):
            continue
        if v.shape == (num_envs,) and jnp.issubdtype(v.dtype, jnp.floating):
            means[k] = jnp.mean(v)
            if k.startswith(metric_names.EPISODE):
                done_sums[k] = jnp.sum(v * done_f)
    for k, v in info.get(metric_names.LOG, {}).items():
        means[k] = jnp.asarray(v, jnp.float32)
    return {"mean": means, "done_sum": done_sums}


def _reduce_rollout_metrics(m: dict, done_count: jax.Array) -> dict:
    """``m`` leaves are ``[T]`` per-step values; ``done_count`` ``[T]`` done envs per step.

    Means are averaged over T; done sums become the mean over all episodes that finished in the
    rollout, logged as ``<key>@done`` (NaN if none finished)."""
    n_done = jnp.sum(done_count)
    out = {k: jnp.mean(v) for k, v in m["mean"].items()}
    for k, v in m["done_sum"].items():
        out[k + metric_names.DONE] = jnp.where(n_done > 0, jnp.sum(v) / jnp.maximum(n_done, 1.0), jnp.nan)
    return out


def make_rollout(env, config: PPOConfig, networks: Networks) -> Callable:
    """Build ``rollout(train_state, env_state, obs) -> (train_state, env_state, obs, batch, metrics)``.

    ``batch`` is a ``Transition`` ``[T, W, ...]``; ``metrics`` a dict of scalars. Only
    ``train_state.key`` changes. ``env.step`` is called inside a single ``lax.scan`` (no vmap).
    """
    num_envs, num_steps = env.num_envs, config.num_steps

    def rollout(ts: TrainState, env_state, obs):
        def step(carry, _):
            key, env_state, obs = carry
            key, action_key = jax.random.split(key)
            net_obs = network_inputs(config, networks, ts.normalizer, obs)
            mean, log_std = networks.actor(ts.params, net_obs)
            value = networks.critic(ts.params, net_obs)
            log_std = jnp.broadcast_to(log_std, mean.shape)
            action, log_prob = sample_action(action_key, mean, log_std)
            env_state, next_obs, reward, terminated, truncated, info = env.step(env_state, action)
            # V of the pre-reset observation: exact bootstrap on time-outs (GAE uses it).
            next_value = networks.critic(
                ts.params, network_inputs(config, networks, ts.normalizer, info[metric_names.FINAL_OBS])
            )
            transition = Transition(
                obs=networks.select_obs(obs),
                action=action,
                log_prob=log_prob,
                value=value,
                reward=reward.astype(jnp.float32),
                terminated=terminated,
                truncated=truncated,
                next_value=next_value,
                action_mean=mean,
                action_log_std=log_std,
            )
            done = jnp.logical_or(terminated, truncated)
            step_metrics = _info_step_metrics(info, done, num_envs)
            step_metrics["mean"].update(
                {
                    "rollout/reward_mean": jnp.mean(reward),
                    "rollout/terminated_frac": jnp.mean(terminated.astype(jnp.float32)),
                    "rollout/truncated_frac": jnp.mean(truncated.astype(jnp.float32)),
                }
            )
            done_count = jnp.sum(done.astype(jnp.float32))
            return (key, env_state, next_obs), (transition, step_metrics, done_count)

        (key, env_state, obs), (batch, step_metrics, done_count) = lax.scan(
            step, (ts.key, env_state, obs), None, length=num_steps
        )
        metrics = _reduce_rollout_metrics(step_metrics, done_count)
        # Renewal estimate of the mean episode length: env-steps per finished episode.
        n_done = jnp.sum(done_count)
        metrics["rollout/episode_length_est"] = jnp.where(
            n_done > 0, num_steps * num_envs / jnp.maximum(n_done, 1.0), jnp.nan
        )
        return ts.replace(key=key), env_state, obs, batch, metrics

    return rollout

