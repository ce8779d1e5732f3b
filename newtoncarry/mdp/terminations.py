"""Terminations and truncations of the team MDP, one small JAX function each.

Each termination maps ``(read-out, finite [W], cfg)`` to ``[W]`` bool; the env ends a world's
episode where any of :data:`TERMINATIONS` holds. :func:`guard_non_finite` runs first, so that no
NaN reaches them; :func:`left_terrain` is a truncation (PPO bootstraps it), not a failure.
"""

from __future__ import annotations

import jax.numpy as jnp

from newtoncarry.config import EnvConfig
from newtoncarry.sim.terrain import SPAWN_PAD


def guard_non_finite(ro: dict) -> tuple[dict, jnp.ndarray]:
    """``(ro, finite)``: every float read-out of a world with a non-finite value is zeroed, so
    nothing downstream sees a NaN; ``finite`` ``[W]`` flags the worlds that were clean."""
    W = ro["payload_pose"].shape[0]
    floats = [k for k, v in ro.items() if jnp.issubdtype(v.dtype, jnp.floating)]
    finite = jnp.ones(W, dtype=bool)
    for k in floats:
        finite &= jnp.all(jnp.isfinite(ro[k].reshape(W, -1)), axis=1)
    return {k: jnp.where(finite.reshape((W,) + (1,) * (v.ndim - 1)), v, 0) if k in floats else v
            for k, v in ro.items()}, finite


# Terminations, one small function each: (read-out, finite [W], cfg) -> [W] bool.
def base_contact(ro, finite, cfg: EnvConfig):
    """A robot's base touches the ground."""
    return jnp.any(ro["base_contact"] > cfg.contact_threshold, axis=1)


def payload_contact(ro, finite, cfg: EnvConfig):
    """The payload touches the ground."""
    return ro["payload_contact"] > cfg.contact_threshold


def hinge_torn(ro, finite, cfg: EnvConfig):
    """An arm's tip is farther than ``hinge_break_distance`` from its payload anchor."""
    return jnp.any(ro["hinge_error"] > cfg.hinge_break_distance, axis=1)


def non_finite(ro, finite, cfg: EnvConfig):
    """The world's state turned non-finite (it is reset and counted)."""
    return ~finite


def constraint_overflow(ro, finite, cfg: EnvConfig):
    """MuJoCo Warp's NEFC overflow bit: the world lost constraint rows, so its physics is wrong."""
    return (ro["overflow"] & 1) != 0


def diverged(ro, finite, cfg: EnvConfig):
    """The payload or a base moves faster than ``divergence_speed``: the solver blew up, often
    before any value turns non-finite. Like a fall it is terminal and penalized: the policy drove
    it there."""
    payload = jnp.linalg.norm(ro["payload_vel"][:, :3], axis=1)
    bases = jnp.max(jnp.linalg.norm(ro["base_vel"][..., :3], axis=-1), axis=1)
    return jnp.maximum(payload, bases) > cfg.divergence_speed


def left_terrain(ro, bounds):
    """``[W]`` The payload or a base is outside ``bounds`` (``[2, 2]`` xy low and high; None: a
    ground plane, no edge). A truncation, not a termination: see ``terrain_edge_margin``."""
    if bounds is None:
        return jnp.zeros(ro["payload_pose"].shape[0], dtype=bool)
    xy = jnp.concatenate([ro["payload_pose"][:, None, :2], ro["base_pose"][..., :2]], axis=1)  # [W, 1 + N, 2]
    return jnp.any((xy < bounds[0]) | (xy > bounds[1]), axis=(1, 2))


def terrain_bounds(grid, margin: float) -> jnp.ndarray:
    """:func:`left_terrain`'s bounds for ``grid``; a margin that leaves a tile's spawn pad
    outside them is a ``ValueError``."""
    edge = grid.inner_bounds(0.0)
    centers = grid.tile_centers.reshape(-1, 2)
    room = min((centers.min(axis=0) - edge[0]).min(), (edge[1] - centers.max(axis=0)).min()) - SPAWN_PAD / 2
    if margin > room:
        raise ValueError(f"terrain_edge_margin {margin} m leaves the outer tiles' spawn pads off the terrain; "
                         f"use at most {room:.2f} m")
    bounds = grid.inner_bounds(margin)
    return jnp.asarray(bounds, jnp.float32)


def contact_capacity_overflow(ro):
    """Contact and broadphase overflow bits (2-5): global buffers shared by all worlds, so they
    are counted and reported, not held against one world."""
    return (ro["overflow"] & 0b111110) != 0


TERMINATIONS = {f.__name__: f for f in (base_contact, payload_contact, hinge_torn, non_finite, constraint_overflow,
                                         diverged)}
SIM_FAILURES = ("non_finite", "constraint_overflow", "diverged")
"""Terminations where the physics, not the policy, failed: the step's read-out is not a state of
the team, so it is left out of the walking metrics (the episode still counts as ended)."""


def sim_failure(ended: dict):
    """[W] bool: the step ended by one of :data:`SIM_FAILURES`."""
    return jnp.any(jnp.stack([ended[name] for name in SIM_FAILURES]), axis=0)
