"""Rollouts of one or several environments, one per device, as one PPO batch.

With G devices each holds its own simulator of W/G worlds (built on that GPU, see
``newtoncarry.env.make_device_envs``) and a replica of the policy. ``RolloutGroup.rollout``
dispatches the G jitted rollouts without waiting (JAX runs them concurrently, one per
device) and joins their batches into global arrays sharded along the env axis of the mesh,
without a copy: exactly the layout ``sharding.shard_update`` consumes, so gradients and
normalizer statistics are averaged by JAX collectives inside the update.

G = 1 is the plain single-device case (the rollout uses the train state's key as it is,
so single-device runs are unchanged). With G > 1 the iteration's key is split once more,
so that the devices sample different action noise.

``MixedSizeGroup`` is the same machinery over the team sizes of a ``MixedTeamEnv`` on one
device: one jitted rollout per N (its own simulator and shapes, no padding), each with its own
split of the key; the batch is ``{N: Transition [T, W_N, ...]}`` (what ``ppo.make_update``
consumes for mixed-size training) and the metrics are each size's under ``n<N>/`` plus their
sample-weighted means.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from algos import ppo
from algos.rollout import make_rollout
from algos.ppo_config import PPOConfig, check_team_sizes
from newtoncarry.mdp.metrics import team_size_prefix


def _mean_of_defined(values, weights=None) -> float:
    """Mean over devices (equal env counts) or weighted by ``weights``, skipping NaN: a
    device's "@done" means are NaN when none of its episodes ended in the rollout."""
    weights = [1.0] * len(values) if weights is None else weights
    defined = [(float(v), w) for v, w in zip(values, weights) if not np.isnan(v)]
    return sum(v * w for v, w in defined) / sum(w for _, w in defined) if defined else float("nan")


class RolloutGroup:
    def __init__(self, envs: Sequence, config: PPOConfig, networks, jit: Callable,
                 mesh: Optional[Mesh] = None):
        self.envs = list(envs)
        self.mesh = mesh
        self.devices = self._devices(mesh)
        self._rollouts = [jit(make_rollout(e, config, networks)) for e in self.envs]
        self._resets = [jit(e.reset) for e in self.envs]

    def _devices(self, mesh: Optional[Mesh]) -> list:
        G = len(self.envs)
        if G > 1:
            if mesh is None or mesh.devices.size != G:
                raise ValueError(f"{G} environments need a mesh of {G} devices, got "
                                 f"{None if mesh is None else mesh.devices.size}")
            return list(mesh.devices.flat)
        # a sharded update replicates the train state: keep the single rollout on one device
        return [mesh.devices.flat[0]] if mesh is not None else [None]

    @property
    def metric_prefixes(self) -> tuple[str, ...]:
        """The prefixes under which the rollout's metrics come: ``""`` (pooled) only here."""
        return ("",)

    @property
    def multi(self) -> bool:
        return len(self.envs) > 1

    def _put(self, tree, g):
        return tree if self.devices[g] is None else jax.tree.map(lambda x: _on_device(x, self.devices[g]), tree)

    def reset(self, key):
        """Per-device (env_states, obs) lists; device g resets from ``fold_in(key, g)`` (G > 1)."""
        keys = [key] if not self.multi else [jax.random.fold_in(key, g) for g in range(len(self.envs))]
        out = [reset(self._put(k, g)) for g, (reset, k) in enumerate(zip(self._resets, keys))]
        return [s for s, _ in out], [o for _, o in out]

    def place(self, env_states, obs):
        """Commit restored or fresh carries to their devices (the rollouts then compile once)."""
        if self.devices[0] is None:
            return env_states, obs
        return ([self._put(s, g) for g, s in enumerate(env_states)], [self._put(o, g) for g, o in enumerate(obs)])

    def rollout(self, ts: ppo.TrainState, env_states, obs):
        """-> (train_state, env_states, obs, batch, metrics); ``batch`` spans all W envs. One device's
        metrics stay on it (the caller reads them); several devices' are read and averaged here."""
        if not self.multi:
            ts, s, o, batch, metrics = self._rollouts[0](self._put(ts, 0), env_states[0], obs[0])
            return ts, [s], [o], batch, metrics
        keys = jax.random.split(ts.key, len(self.envs) + 1)
        outs = [roll(self._put(ts.replace(key=keys[g + 1]), g), env_states[g], obs[g])
                for g, roll in enumerate(self._rollouts)]  # dispatched, not awaited
        batch, merged = self._combine([out[3] for out in outs], [jax.device_get(out[4]) for out in outs])
        return ts.replace(key=keys[0]), [out[1] for out in outs], [out[2] for out in outs], batch, merged

    def _combine(self, batches: list, metrics: list[dict]):
        """The G devices' batches as one sharded batch, their metrics averaged."""
        return self._join(batches), {k: _mean_of_defined([m[k] for m in metrics]) for k in metrics[0]}

    def _join(self, parts):
        """[T, W/G, ...] arrays on devices 0..G-1 -> one [T, W, ...] array sharded over the mesh."""
        sharding = NamedSharding(self.mesh, P(None, self.mesh.axis_names[0]))

        def join(*xs):
            shape = (xs[0].shape[0], sum(x.shape[1] for x in xs)) + xs[0].shape[2:]
            return jax.make_array_from_single_device_arrays(shape, sharding, list(xs))

        return jax.tree.map(join, *parts)


class MixedSizeGroup(RolloutGroup):
    """One rollout per team size of a ``MixedTeamEnv`` (``env.envs``: ``{N: TeamCarryEnv}``,
    each on its own simulator of ``MixedTeamSim``), all on one device. ``envs`` is the list of
    the sizes' envs in increasing N (the carries are lists in that order, as for devices)."""

    def __init__(self, env, config: PPOConfig, networks, jit: Callable):
        self.sizes = tuple(env.envs)
        check_team_sizes(config, self.sizes)
        super().__init__(list(env.envs.values()), config, networks, jit, mesh=None)

    def _devices(self, mesh: Optional[Mesh]) -> list:
        if mesh is not None:
            raise ValueError("mixed-size training runs on one device (its MixedTeamSim); pass no mesh")
        return [None] * len(self.envs)

    @property
    def metric_prefixes(self) -> tuple[str, ...]:
        return ("",) + tuple(team_size_prefix(n) for n in self.sizes)

    def _combine(self, batches: list, metrics: list[dict]):
        """``{N: batch}``; each size's metrics under ``n<N>/`` and their means weighted by the
        size's samples (T W_N), NaN skipped (a size where no episode ended)."""
        weights = [e.num_envs for e in self.envs]
        merged = {k: _mean_of_defined([m[k] for m in metrics], weights) for k in metrics[0]}
        for n, m in zip(self.sizes, metrics):
            merged.update({team_size_prefix(n) + k: float(v) for k, v in m.items()})
        return dict(zip(self.sizes, batches)), merged


def _on_device(x, device):
    """``x`` on ``device``. A replicated array gives its local copy: ``device_put`` would keep the
    mesh in its type, and every output it touches (actions, observations) would then differ in
    type from a fresh carry, compiling the rollout a second time."""
    if isinstance(x, jax.Array) and x.sharding.is_fully_replicated and device in x.devices() and len(x.devices()) > 1:
        return next(s.data for s in x.addressable_shards if s.device == device)
    return jax.device_put(x, device)
