"""Quaternion frame helpers (x, y, z, w order, as Newton stores them), in JAX or any array
module with numpy's API (``xp``: ``numpy`` for the plain-MuJoCo loop, ``eval.sim2sim``)."""

from __future__ import annotations

import jax.numpy as jnp

GRAVITY_XYZ = (0.0, 0.0, -1.0)
GRAVITY = jnp.array(GRAVITY_XYZ)
"""Unit gravity in the world frame."""


def quat_rotate_inverse(q, v, xp=jnp):
    """Rotate world vectors ``v`` [..., 3] into the frame of unit quaternions ``q`` [..., 4] (x, y, z, w)."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * xp.cross(xyz, v)
    return v - w * t + xp.cross(xyz, t)
