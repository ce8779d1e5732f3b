"""Data-parallel PPO updates over a 1-D device mesh (``jax.shard_map``).

``shard_update`` runs ``ppo.make_update(..., axis_name=<mesh axis>)`` with the rollout batch
sharded along the env axis and the parameters, optimizer, normalizer and LR replicated. Each
device computes GAE and normalizer statistics for its envs, then all-gathers the samples so that
every device applies the *same* global permutation and takes its 1/G slice of every minibatch.
Gradients, KL and loss metrics are ``pmean``-ed, normalizer statistics ``psum``-combined, and
advantages normalized with global moments, so G devices compute the same update as one device
on the full batch (up to float reduction order); the forward/backward work is split G ways.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def shard_update(update_fn: Callable, mesh: Mesh, compiler_options: Optional[dict] = None) -> Callable:
    """Data-parallel ``update(train_state, batch)`` from ``make_update(..., axis_name=<mesh axis>)``.

    ``train_state`` is replicated, every ``Transition`` leaf ``[T, W, ...]`` is sharded along W
    over the mesh's single axis (W must be divisible by the device count); outputs are
    replicated. Inputs are ``device_put`` to those shardings first, so a batch produced on one
    device (a single simulator) is scattered here. ``compiler_options`` go to ``jax.jit``.
    """
    (axis,) = mesh.axis_names
    by_env = NamedSharding(mesh, P(None, axis))
    # check_vma=False: with replication checking on, autodiff of a device-varying loss w.r.t.
    # replicated params already psums the gradient (so our explicit pmean would see the *sum*
    # over devices). Without it, gradients are per-device and the explicit pmean averages them
    # (the classic pmap semantics, stable across JAX versions). Replication of the outputs is
    # guaranteed by construction: they come from pmean/psum-ed or replicated inputs.
    sharded = jax.jit(
        jax.shard_map(
            update_fn,
            mesh=mesh,
            in_specs=(P(), P(None, axis)),
            out_specs=(P(), P()),
            check_vma=False,
        ),
        compiler_options=compiler_options,
    )

    def update(ts, batch):
        return sharded(replicate(ts, mesh), jax.device_put(batch, by_env))

    return update


def replicate(tree, mesh: Mesh):
    """``tree`` replicated over ``mesh``, typed as the sharded update's outputs are: a train
    state placed otherwise makes every program that takes it compile twice (once for the
    first iteration's placement, once for the update's)."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def make_mesh(devices=None, axis_name: str = "data") -> Mesh:
    """1-D device mesh over ``devices`` (default: all local devices)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (axis_name,))
