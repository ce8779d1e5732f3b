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


def quat_rotate(q, v, xp=jnp):
    """Rotate vectors ``v`` [..., 3] out of the frame of unit quaternions ``q`` [..., 4] (x, y, z, w)
    into the world."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * xp.cross(xyz, v)
    return v + w * t + xp.cross(xyz, t)


def quat_multiply(a, b, xp=jnp):
    """Hamilton products ``a b`` of quaternions [..., 4] (x, y, z, w)."""
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return xp.concatenate([aw * bv + bw * av + xp.cross(av, bv), aw * bw - xp.sum(av * bv, -1, keepdims=True)], -1)
