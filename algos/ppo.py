"""Centralized PPO (rsl_rl semantics, PureJaxRL structure): the train state, the policy, the loss
and the update.

One iteration = ``rollout.make_rollout`` (``lax.scan`` over ``num_steps`` env steps, all envs
batched) followed by ``make_update`` (``update_epochs`` x ``num_minibatches`` Adam steps,
``lax.scan`` over both). Both are pure functions of explicit state, ``jax.jit``-ed once.

Observation normalization timing: the rollout normalizes with the statistics in
``train_state.normalizer``; the update computes its losses with the *same* statistics (so the
stored log-probs / values belong to the policy being evaluated) and only at its end folds the
rollout's raw observations into the statistics for the next iteration.

Data-parallel mode: ``make_update(..., axis_name="data")`` under ``sharding.shard_update``
(the batch sharded along the env axis, all-gathered so that every device takes its 1/G slice of
the same global minibatches; gradients and statistics averaged across devices).

Mixed-size training (set and decentralized archs only, ``check_team_sizes``): ``update`` also
takes ``{N: Transition [T, W_N, ...]}``, one rollout per team size with no padding. Each size is
split into ``num_minibatches`` minibatches of its own; minibatch step k combines minibatch k of
every size weighted by its sample count (``make_pooled_loss``: the loss over the pooled samples),
takes one optimizer step and adapts the LR from the pooled KL; advantages are normalized per
size; the normalizer folds in every size (its per-robot statistics fit any N). See
``docs/design.md``, "Mixed-size training".
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Optional

import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax import lax

from algos import losses
from algos import set_networks
from algos.networks import Networks
from algos.ppo_config import PPOConfig, check_minibatch_split, check_team_sizes
from algos.normalizer import NormalizerState, init_normalizer, normalize, update_normalizer
import newtoncarry.mdp.metrics as metric_names
from newtoncarry.joints import NUM_JOINTS

@flax.struct.dataclass
class TrainState:
    """Everything the learner carries between iterations (replicated across devices)."""

    params: Any  # {"actor": ..., "critic": ...}
    opt_state: Any  # optax state of make_optimizer(config)
    normalizer: NormalizerState
    lr: jax.Array  # [] float32, current (adaptive) learning rate
    key: jax.Array  # [2] uint32 PRNG key (raw, so it serializes as a plain array)
    iteration: jax.Array  # [] int32, completed updates


@flax.struct.dataclass
class Transition:
    """One rollout, every field ``[T, W, ...]``."""

    obs: dict  # raw (unnormalized) networks.obs_keys: {"proprio": [T, W, P], "height_scan": [T, W, N, 24, 12]}
    action: jax.Array  # [T, W, A]
    log_prob: jax.Array  # [T, W]
    value: jax.Array  # [T, W]
    reward: jax.Array  # [T, W]
    terminated: jax.Array  # [T, W] bool
    truncated: jax.Array  # [T, W] bool
    next_value: jax.Array  # [T, W] V(normalized final_obs): bootstrap of the reached state
    action_mean: jax.Array  # [T, W, A] behaviour policy mean (for the KL)
    action_log_std: jax.Array  # [T, W, A] behaviour policy log std


@flax.struct.dataclass
class Samples:
    """Per-sample training data, every field ``[T, W, ...]`` (a Transition plus GAE outputs)."""

    obs: dict
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    action_mean: jax.Array
    action_log_std: jax.Array
    advantage: jax.Array
    ret: jax.Array


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Clip-by-global-norm then Adam with an injectable LR (changed every minibatch)."""
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.inject_hyperparams(optax.adam)(learning_rate=config.learning_rate),
    )


def _set_learning_rate(opt_state, lr: jax.Array):
    """Write ``lr`` into the inject_hyperparams state of ``make_optimizer``'s chain."""
    clip_state, adam_state = opt_state
    hp = dict(adam_state.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, hp["learning_rate"].dtype)
    return (clip_state, adam_state._replace(hyperparams=hp))


def init_train_state(
    key: jax.Array, config: PPOConfig, networks: Networks, example_obs: Mapping[str, jax.Array]
) -> TrainState:
    """Fresh parameters / optimizer / empty normalizer. ``example_obs`` leaves are ``[B, ...]``."""
    key, init_key = jax.random.split(key)
    params = networks.init(init_key, jax.tree.map(lambda x: x[:1], dict(example_obs)))
    return TrainState(
        params=params,
        opt_state=make_optimizer(config).init(params),
        normalizer=init_obs_normalizer(config, networks, example_obs),
        lr=jnp.asarray(config.learning_rate, jnp.float32),
        key=key,
        iteration=jnp.zeros((), jnp.int32),
    )


def init_obs_normalizer(config: PPOConfig, networks: Networks, example_obs) -> NormalizerState:
    """Empty statistics of ``config.normalize_keys`` for ``networks``: where they do not read
    ``proprio``, it stands for its views ``payload`` and ``robots``; inputs whose robot count may
    vary get one statistic for every robot, so the state fits any team size."""
    keys = config.normalize_keys
    if "proprio" not in networks.obs_keys:
        keys = tuple(dict.fromkeys(v for k in keys for v in (set_networks.PROPRIO_VIEWS if k == "proprio" else (k,))))
    pooled = tuple(k for k in keys if k in networks.per_robot_keys)
    return init_normalizer(example_obs, keys=keys, pooled_over_robots=pooled)


def adapt_learning_rate(
    lr: jax.Array,
    kl: jax.Array,
    desired_kl: Optional[float],
    factor: float = 1.5,
    lr_min: float = 1e-5,
    lr_max: float = 1e-2,
) -> jax.Array:
    """rsl_rl adaptive schedule: kl > 2 d -> lr / f; 0 < kl < d / 2 -> lr * f; clip to bounds."""
    if desired_kl is None:
        return lr
    lr = jnp.where(
        kl > 2.0 * desired_kl,
        lr / factor,
        jnp.where((kl < 0.5 * desired_kl) & (kl > 0.0), lr * factor, lr),
    )
    return jnp.clip(lr, lr_min, lr_max)


def network_inputs(config: PPOConfig, networks: Networks, normalizer: NormalizerState, obs) -> dict:
    """The observations as actor and critic read them: the networks' keys, normalized."""
    obs = networks.select_obs(obs)
    return normalize(normalizer, obs, config.obs_clip) if config.normalize_obs else obs


def make_policy(
    config: PPOConfig, networks: Networks, deterministic: bool = True
) -> Callable[..., jax.Array]:
    """``policy(params, normalizer, obs, key=None) -> action [..., A]``.

    Deterministic = the Gaussian mean (evaluation); otherwise a sample (needs ``key``).
    """

    def policy(params, normalizer, obs, key=None):
        mean, log_std = networks.actor(params, network_inputs(config, networks, normalizer, obs))
        if deterministic:
            return mean
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)

    return policy


def _rollout_value_stats(advantages, returns, values, axis_name) -> dict:
    """Advantage moments and explained variance 1 - Var[R - V] / Var[R] over the (global) batch."""

    def mean(x):
        m = jnp.mean(x)
        return m if axis_name is None else lax.pmean(m, axis_name)

    def var(x):
        return mean((x - mean(x)) ** 2)

    return {
        "train/advantage_mean": mean(advantages),
        "train/advantage_std": jnp.sqrt(var(advantages)),
        "train/explained_variance": 1.0 - var(returns - values) / (var(returns) + 1e-8),
    }


def make_loss(config: PPOConfig, networks: Networks) -> Callable:
    """Build ``loss(params, normalizer, minibatch: Samples, advantage) -> (loss, aux)``: the
    PPO objective of one minibatch (``advantage`` as the update feeds it, normalized or not)."""

    def loss_fn(params, normalizer, mb: Samples, advantage):
        net_obs = network_inputs(config, networks, normalizer, mb.obs)
        mean, log_std, value = networks.actor_and_critic(params, net_obs)
        log_std = jnp.broadcast_to(log_std, mean.shape)
        if config.ratio_per_robot:
            per_robot = lambda x: x.reshape(*x.shape[:-1], -1, NUM_JOINTS)  # [B, 16N] -> [B, N, 16]
            action = per_robot(mb.action)
            log_prob = losses.gaussian_log_prob(action, per_robot(mean), per_robot(log_std))
            old_log_prob = losses.gaussian_log_prob(
                action, per_robot(mb.action_mean), per_robot(mb.action_log_std)
            )
        else:
            log_prob = losses.gaussian_log_prob(mb.action, mean, log_std)
            old_log_prob = mb.log_prob
        policy_loss, clip_frac = losses.clipped_policy_loss(
            log_prob, old_log_prob, advantage, config.clip_eps
        )
        if config.clip_value_loss:
            value_loss = losses.clipped_value_loss(value, mb.value, mb.ret, config.value_clip_eps)
        else:
            value_loss = jnp.mean((value - mb.ret) ** 2)
        entropy = jnp.mean(losses.gaussian_entropy(log_std))
        # KL(behaviour || current) from the same forward pass, as rsl_rl; drives the LR only.
        kl = jnp.mean(
            losses.gaussian_kl(
                mb.action_mean,
                mb.action_log_std,
                lax.stop_gradient(mean),
                lax.stop_gradient(log_std),
            )
        )
        # L = L_clip + c_v L_V - c_e H
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
        aux = dict(
            loss=loss,
            policy_loss=policy_loss,
            value_loss=value_loss,
            entropy=entropy,
            kl=kl,
            clip_frac=clip_frac,
        )
        return loss, aux

    return loss_fn


def make_pooled_loss(config: PPOConfig, networks: Networks) -> Callable:
    """Build ``loss(params, normalizer, minibatches, advantages) -> (loss, (aux, aux_by_size))``
    for ``{N: Samples [B_N, ...]}`` and ``{N: [B_N]}``: ``make_loss`` per team size, combined as

        L = Σ_N (B_N / B) L_N,  B = Σ_N B_N,

    the loss over the pooled samples (every term of ``make_loss`` is a mean over samples); ``aux``
    is combined the same way (KL included), ``aux_by_size`` holds each size's own. One size is
    ``make_loss`` itself (``aux_by_size`` empty)."""
    loss_fn = make_loss(config, networks)

    def pooled_loss(params, normalizer, minibatches: dict, advantages: dict):
        parts = {n: loss_fn(params, normalizer, mb, advantages[n]) for n, mb in minibatches.items()}
        if len(parts) == 1:
            ((loss, aux),) = parts.values()
            return loss, (aux, {})
        weights = [advantages[n].shape[0] for n in parts]
        weights = [b / sum(weights) for b in weights]
        aux = jax.tree.map(lambda *xs: sum(w * x for w, x in zip(weights, xs)), *[a for _, a in parts.values()])
        return aux["loss"], (aux, {n: a for n, (_, a) in parts.items()})

    return pooled_loss


def gae_samples(config: PPOConfig, batch: Transition) -> Samples:
    """The rollout with its GAE advantages and returns, every field ``[T, W, ...]``."""
    advantages, returns = losses.compute_gae(
        batch.reward,
        batch.value,
        batch.next_value,
        batch.terminated,
        batch.truncated,
        config.gamma,
        config.gae_lambda,
    )
    return Samples(
        obs=batch.obs,
        action=batch.action,
        log_prob=batch.log_prob,
        value=batch.value,
        action_mean=batch.action_mean,
        action_log_std=batch.action_log_std,
        advantage=advantages,
        ret=returns,
    )


def _minibatch_indices(key: jax.Array, num_samples: int, num_mb: int, num_devices: int, device) -> jax.Array:
    """``[num_mb, mb / G]``: one epoch's permutation of the sample indices, device ``device``'s share.

    Same key on every device -> same global permutation; device g takes slice g of each
    minibatch: perm[k*mb + g*mb/G : k*mb + (g+1)*mb/G]."""
    perm = jax.random.permutation(key, num_samples)
    perm = perm.reshape(num_mb, num_devices, num_samples // num_mb // num_devices)
    return lax.dynamic_index_in_dim(perm, device, axis=1, keepdims=False)


def _value_stats(samples: dict, batches: dict, axis_name) -> dict:
    """``_rollout_value_stats`` over the pooled samples of every team size, and per size under
    ``metrics.team_size_prefix(N)`` when there are several."""
    if len(samples) == 1:
        ((s, b),) = zip(samples.values(), batches.values())
        return _rollout_value_stats(s.advantage, s.ret, b.value, axis_name)
    pooled = lambda f: jnp.concatenate([f(n).ravel() for n in samples])  # noqa: E731
    out = _rollout_value_stats(pooled(lambda n: samples[n].advantage), pooled(lambda n: samples[n].ret),
                               pooled(lambda n: batches[n].value), axis_name)
    for n, s in samples.items():
        size_stats = _rollout_value_stats(s.advantage, s.ret, batches[n].value, axis_name)
        out.update({metric_names.team_size_prefix(n) + k: v for k, v in size_stats.items()})
    return out


def make_minibatch_grad(config: PPOConfig, networks: Networks) -> Callable:
    """``grad(params, normalizer, minibatches, advantages) -> ((loss, (aux, aux_by_size)), grads)``:
    ``make_pooled_loss``'s value and gradient on one minibatch (``{N: Samples}`` and its
    normalized advantages), the one ``make_update`` steps with (and ``eval.perf.profile_iteration``
    times). ``config.gradient_chunks`` K > 1 takes it as the mean over K equal chunks in a
    ``lax.scan``: every loss and aux term is a mean over samples (each size chunked alike, so the
    pooled weights B_N / B stay), so the mean over chunks is the minibatch's, with one chunk's
    activations alive at a time. K = 1 is the plain gradient, no scan."""
    num_chunks = config.gradient_chunks
    grad_fn = jax.value_and_grad(make_pooled_loss(config, networks), has_aux=True)

    def minibatch_grad(params, normalizer, minibatches: dict, advantages: dict):
        if num_chunks == 1:
            return grad_fn(params, normalizer, minibatches, advantages)
        chunks = jax.tree.map(lambda x: x.reshape(num_chunks, x.shape[0] // num_chunks, *x.shape[1:]),
                              (minibatches, advantages))

        def add_chunk(total, chunk):
            return jax.tree.map(jnp.add, total, grad_fn(params, normalizer, *chunk)), None

        shapes = jax.eval_shape(grad_fn, params, normalizer, *jax.tree.map(lambda x: x[0], chunks))
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        total, _ = lax.scan(add_chunk, zeros, chunks)
        return jax.tree.map(lambda x: x / num_chunks, total)

    return minibatch_grad


def make_update(config: PPOConfig, networks: Networks, axis_name: Optional[str] = None) -> Callable:
    """Build ``update(train_state, batch) -> (train_state, metrics)`` for a ``Transition [T, W, ...]``
    or, for mixed-size training, ``{N: Transition [T, W_N, ...]}`` (one rollout per team size).

    Several sizes: every size is split into ``num_minibatches`` minibatches of its own (T W_N /
    ``num_minibatches`` samples each, its own permutation per epoch); minibatch step k takes
    minibatch k of every size, normalizes each size's advantages with that size's moments,
    and takes one optimizer step on ``make_pooled_loss`` (the loss over the pooled samples),
    with the LR adapted from the pooled KL. The normalizer folds in every size's observations.
    Metrics are pooled, plus each size's under ``metrics.team_size_prefix(N)``.

    With ``axis_name`` the function must run under ``shard_map`` with ``batch`` sharded along W
    (see ``sharding.shard_update``); ``W`` is then the per-device env count.

    ``config.gradient_chunks`` K > 1 takes each minibatch's gradient (a device's share of it) in
    K chunks, after its advantages are normalized (``make_minibatch_grad``).
    """
    tx = make_optimizer(config)
    minibatch_step = make_minibatch_step(config, networks, tx, axis_name)

    def update(ts: TrainState, batch):
        batches = batch if isinstance(batch, dict) else {None: batch}
        check_team_sizes(config, batches)
        samples = {n: gae_samples(config, b) for n, b in batches.items()}
        value_stats = _value_stats(samples, batches, axis_name)
        samples, num_devices, device = _all_devices_samples(samples, axis_name)
        num_samples = _checked_sample_counts(config, samples, num_devices)
        warming_up = ts.iteration < config.critic_warmup_iterations
        opt_state = _opt_state_after_warmup(config, tx, ts)
        step = functools.partial(minibatch_step, samples, ts.normalizer, warming_up)

        def epoch(carry, epoch_key):
            return lax.scan(step, carry, _epoch_indices(config, epoch_key, num_samples, num_devices, device))

        key, perm_key = jax.random.split(ts.key)
        (params, opt_state, lr), (aux, aux_by_size) = lax.scan(
            epoch, (ts.params, opt_state, ts.lr), jax.random.split(perm_key, config.update_epochs)
        )
        metrics = _update_metrics(config, aux, aux_by_size, lr, warming_up)
        metrics.update(value_stats)
        new_ts = ts.replace(
            params=params,
            opt_state=opt_state,
            normalizer=_fold_in_observations(ts.normalizer, batches, axis_name),
            lr=lr,
            key=key,
            iteration=ts.iteration + 1,
        )
        return new_ts, metrics

    return update


def make_minibatch_step(config: PPOConfig, networks: Networks, tx: optax.GradientTransformation,
                        axis_name: Optional[str] = None) -> Callable:
    """``step(samples, normalizer, warming_up, (params, opt_state, lr), idx) -> (carry, (aux,
    aux_by_size))``: one optimizer step of ``make_update`` on minibatch ``idx`` (``{N: [B_N / G]}``
    sample indices into ``samples``), the scan body of an epoch once its first three arguments
    are bound."""
    minibatch_grad = make_minibatch_grad(config, networks)

    def step(samples: dict, normalizer: NormalizerState, warming_up: jax.Array, carry, idx: dict):
        params, opt_state, lr = carry
        minibatches, advantages = _minibatches(config, samples, idx, axis_name)
        (_, (aux, aux_by_size)), grads = minibatch_grad(params, normalizer, minibatches, advantages)
        if axis_name is not None:
            # Equal shard sizes: mean of per-device mean-loss gradients = full-minibatch gradient.
            grads = lax.pmean(grads, axis_name)
            aux, aux_by_size = lax.pmean((aux, aux_by_size), axis_name)
        # warm-up: the critic alone (Adam, from zero moments, does not move a zero gradient)
        if config.critic_warmup_iterations:
            grads = {**grads, "actor": jax.tree.map(lambda g: jnp.where(warming_up, jnp.zeros_like(g), g),
                                                    grads["actor"])}
        aux["grad_norm"] = optax.tree.norm(grads)
        params, opt_state, lr = _optimizer_step(config, tx, params, opt_state, lr, grads, aux["kl"], warming_up)
        return (params, opt_state, lr), (aux, aux_by_size)

    return step


def _optimizer_step(config: PPOConfig, tx, params, opt_state, lr, grads, kl, warming_up):
    """rsl_rl order: adapt the LR from this minibatch's KL (held during a critic warm-up), then
    step with the new LR. Returns ``(params, opt_state, lr)``."""
    adapted = adapt_learning_rate(lr, kl, config.desired_kl, config.lr_factor, config.lr_min, config.lr_max)
    lr = jnp.where(warming_up, lr, adapted) if config.critic_warmup_iterations else adapted
    opt_state = _set_learning_rate(opt_state, lr)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, lr


def _minibatches(config: PPOConfig, samples: dict, idx: dict, axis_name) -> tuple[dict, dict]:
    """``({N: Samples [B_N / G]}, {N: advantages})``: minibatch ``idx`` of every size and its
    advantages as the loss takes them."""
    minibatches, advantages = {}, {}
    for n, s in samples.items():
        # Sample i is (t, w) = (i % T, i // T); gather in place, no flattened copy.
        num_steps = s.ret.shape[0]
        minibatches[n] = jax.tree.map(lambda x: x[idx[n] % num_steps, idx[n] // num_steps], s)
        adv = minibatches[n].advantage
        # Per size: team returns differ in scale between team sizes, pooled moments would
        # shift gradient weight to the size with the wider spread beyond its sample share.
        advantages[n] = losses.normalize_advantages(adv, axis_name) if config.normalize_advantage else adv
    return minibatches, advantages


def _all_devices_samples(samples: dict, axis_name) -> tuple[dict, Any, Any]:
    """``(samples, num_devices, device)``: with ``axis_name``, every device's ``[T, W/G, ...]``
    samples all-gathered to ``[T, W, ...]`` in global env order on every device, so that all
    devices index the same global permutation."""
    if axis_name is None:
        return samples, 1, 0
    num_devices, device = lax.axis_size(axis_name), lax.axis_index(axis_name)
    return jax.tree.map(lambda x: lax.all_gather(x, axis_name, axis=1, tiled=True), samples), num_devices, device


def _checked_sample_counts(config: PPOConfig, samples: dict, num_devices) -> dict:
    """``{N: T W_N}``, each checked to split into the minibatches, devices and gradient chunks."""
    num_samples = {n: s.ret.size for n, s in samples.items()}
    for n, count in num_samples.items():
        check_minibatch_split(count, config.num_minibatches, num_devices,
                              f"T*W={count}{'' if n is None else f' (team size {n})'}", config.gradient_chunks)
    return num_samples


def _epoch_indices(config: PPOConfig, epoch_key: jax.Array, num_samples: dict, num_devices, device) -> dict:
    """``{N: [num_minibatches, B_N / G]}``: this device's share of one epoch's minibatches, every
    size from its own split of ``epoch_key``."""
    keys = jax.random.split(epoch_key, len(num_samples)) if len(num_samples) > 1 else [epoch_key]
    return {n: _minibatch_indices(k, num_samples[n], config.num_minibatches, num_devices, device)
            for n, k in zip(num_samples, keys)}


def _opt_state_after_warmup(config: PPOConfig, tx, ts: TrainState):
    """The optimizer state to step from: a fresh Adam at the update that ends a critic warm-up
    (the actor's moments are zero there while the step count is not, so bias correction would
    make its first steps several times too large), else the train state's."""
    if not config.critic_warmup_iterations:
        return ts.opt_state
    restart = ts.iteration == config.critic_warmup_iterations
    return jax.tree.map(lambda fresh, kept: jnp.where(restart, fresh, kept), tx.init(ts.params), ts.opt_state)


def _update_metrics(config: PPOConfig, aux: dict, aux_by_size: dict, lr: jax.Array, warming_up) -> dict:
    """The update's scalars: every loss term's mean over the minibatch steps (pooled, and each
    size's under its prefix), the final LR and whether the critic warmed up alone."""
    metrics = {f"train/{k}": jnp.mean(v) for k, v in aux.items()}
    for n, size_aux in aux_by_size.items():
        metrics.update({f"{metric_names.team_size_prefix(n)}train/{k}": jnp.mean(v) for k, v in size_aux.items()})
    metrics["train/learning_rate"] = lr
    if config.critic_warmup_iterations:
        metrics["train/critic_warmup"] = warming_up.astype(jnp.float32)
    return metrics


def _fold_in_observations(normalizer: NormalizerState, batches: dict, axis_name) -> NormalizerState:
    """The statistics for the next rollout: this rollout's raw observations folded in, every
    size into the same statistics (the set archs' are per robot, so they fit every N)."""
    for b in batches.values():
        normalizer = update_normalizer(normalizer, b.obs, axis_name)
    return normalizer
