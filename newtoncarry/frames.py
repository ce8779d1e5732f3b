"""Quaternion frame helpers (x, y, z, w order, as Newton stores them), in JAX."""

from __future__ import annotations

import jax.numpy as jnp

GRAVITY = jnp.array([0.0, 0.0, -1.0])
"""Unit gravity in the world frame."""


def quat_rotate_inverse(q, v):
    """Rotate world vectors ``v`` [..., 3] into the frame of unit quaternions ``q`` [..., 4] (x, y, z, w)."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * jnp.cross(xyz, v)
    return v - w * t + jnp.cross(xyz, t)
