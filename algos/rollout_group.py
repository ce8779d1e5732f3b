"""Rollouts of one or several environments, one per device, as one PPO batch.

With G devices each holds its own simulator of W/G worlds (built on that GPU, see
``newtoncarry.env.make_device_envs``) and a replica of the policy. ``RolloutGroup.rollout``
dispatches the G jitted rollouts without waiting (JAX runs them concurrently, one per
device) and joins their batches into global arrays sharded along the env axis of the mesh,
without a copy: exactly the layout ``ppo.shard_update`` consumes, so gradients and
normalizer statistics are averaged by JAX collectives inside the update.

G = 1 is the plain single-device case (the rollout uses the train state's key as it is,
so single-device runs are unchanged). With G > 1 the iteration's key is split once more,
so that the devices sample different action noise.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from algos import ppo


def _mean_of_defined(values) -> float:
    """Mean over devices (equal env counts), skipping NaN: a device's "@done" means are NaN
    when none of its episodes ended in the rollout."""
    defined = [float(v) for v in values if not np.isnan(v)]
    return sum(defined) / len(defined) if defined else float("nan")


class RolloutGroup:
    def __init__(self, envs: Sequence, config: ppo.PPOConfig, networks, jit: Callable,
                 mesh: Optional[Mesh] = None):
        self.envs = list(envs)
        G = len(self.envs)
        if G > 1:
            if mesh is None or mesh.devices.size != G:
                raise ValueError(f"{G} environments need a mesh of {G} devices, got "
                                 f"{None if mesh is None else mesh.devices.size}")
            self.devices = list(mesh.devices.flat)
        else:
            # a sharded update replicates the train state: keep the single rollout on one device
            self.devices = [mesh.devices.flat[0]] if mesh is not None else [None]
        self.mesh = mesh
        self._rollouts = [jit(ppo.make_rollout(e, config, networks)) for e in self.envs]
        self._resets = [jit(e.reset) for e in self.envs]

    @property
    def multi(self) -> bool:
        return len(self.envs) > 1

    def _put(self, tree, g):
        return tree if self.devices[g] is None else jax.device_put(tree, self.devices[g])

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
        """-> (train_state, env_states, obs, batch, metrics); ``batch`` spans all W envs."""
        if not self.multi:
            ts, s, o, batch, metrics = self._rollouts[0](self._put(ts, 0), env_states[0], obs[0])
            return ts, [s], [o], batch, jax.device_get(metrics)
        keys = jax.random.split(ts.key, len(self.envs) + 1)
        outs = [roll(self._put(ts.replace(key=keys[g + 1]), g), env_states[g], obs[g])
                for g, roll in enumerate(self._rollouts)]  # dispatched, not awaited
        batch = self._join([out[3] for out in outs])
        metrics = [jax.device_get(out[4]) for out in outs]
        merged = {k: _mean_of_defined([m[k] for m in metrics]) for k in metrics[0]}
        return ts.replace(key=keys[0]), [out[1] for out in outs], [out[2] for out in outs], batch, merged

    def _join(self, parts):
        """[T, W/G, ...] arrays on devices 0..G-1 -> one [T, W, ...] array sharded over the mesh."""
        sharding = NamedSharding(self.mesh, P(None, self.mesh.axis_names[0]))

        def join(*xs):
            shape = (xs[0].shape[0], sum(x.shape[1] for x in xs)) + xs[0].shape[2:]
            return jax.make_array_from_single_device_arrays(shape, sharding, list(xs))

        return jax.tree.map(join, *parts)
