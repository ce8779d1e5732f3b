"""The observation spec (paper Table II): named terms, their sizes, and how each is computed.

One spec serves the environment (which builds the observations from the simulator's read-out)
and the networks (which size their inputs from it). Every term is a small pure function of
:class:`ObsInputs`; the payload block is shared by the team, the robot block is per robot:

- payload ``[W, 6]``: command (V*lx, V*ly, w*lz) x (``lin_vel_scale``, ``lin_vel_scale``,
  ``ang_vel_scale``), unit gravity in the payload frame;
- robots ``[W, N, 58]``: unit gravity in the base frame (3), base linear velocity x
  ``lin_vel_scale`` (3) and angular velocity x ``ang_vel_scale`` (3) in the base frame, base
  height above the terrain (1), joint positions minus the default pose (16), joint velocities
  x ``dof_vel_scale`` (16), previous actions (16);
- ``proprio`` ``[W, 6 + 58 N]``: the payload block, then each robot's block;
- ``height_scan`` ``[W, N, 24, 12]``: (terrain - base + ``height_scan_offset``) clipped to
  +-``height_scan_clip`` [m], x ``height_scan_scale`` (legged_gym's measured heights);
- ``robot_anchor`` ``[W, N, 3]``: each robot's hinge anchor in the payload frame [m] (constant),
  for the team-size-agnostic policies.

The terms are written against an array module ``ObsInputs.xp`` (``jax.numpy`` in the env,
``numpy`` in ``eval.sim2sim``, which fills the same read-out from plain MuJoCo), so both
simulators observe through this one spec.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from newtoncarry.config import EnvConfig
from newtoncarry.frames import GRAVITY_XYZ, quat_rotate_inverse
from newtoncarry.sim.heightscan import SCAN_X, SCAN_Y
from newtoncarry.joints import NUM_JOINTS


class ObsInputs(NamedTuple):
    """What the observation terms read."""

    readout: dict  # the simulator's read-out (``bridge.SimFunctions``), JAX arrays
    command: jnp.ndarray  # [W, 3] payload frame
    actions: jnp.ndarray  # [W, N, 16] the actions just applied
    default_q: jnp.ndarray  # [16] default joint positions
    anchors: jnp.ndarray  # [N, 3] each robot's hinge anchor in the payload frame [m]
    cfg: EnvConfig
    xp: object = jnp  # the array module the terms compute with (numpy has the same API)


def command(o: ObsInputs):
    c = o.cfg
    return o.command * o.xp.asarray([c.lin_vel_scale, c.lin_vel_scale, c.ang_vel_scale], dtype=o.xp.float32)


def _gravity(o: ObsInputs, q):
    g = o.xp.asarray(GRAVITY_XYZ, dtype=q.dtype)
    return quat_rotate_inverse(q, o.xp.broadcast_to(g, q.shape[:-1] + (3,)), o.xp)


def payload_gravity(o: ObsInputs):
    return _gravity(o, o.readout["payload_pose"][:, 3:])


def base_gravity(o: ObsInputs):
    return _gravity(o, o.readout["base_pose"][..., 3:])


def base_lin_vel(o: ObsInputs):
    return quat_rotate_inverse(o.readout["base_pose"][..., 3:], o.readout["base_vel"][..., :3], o.xp) \
        * o.cfg.lin_vel_scale


def base_ang_vel(o: ObsInputs):
    return quat_rotate_inverse(o.readout["base_pose"][..., 3:], o.readout["base_vel"][..., 3:], o.xp) \
        * o.cfg.ang_vel_scale


def base_height(o: ObsInputs):
    return height_above_terrain(o.readout["height_scan"], o.xp)[..., None]


def joint_pos(o: ObsInputs):
    return o.readout["joint_q"] - o.default_q


def joint_vel(o: ObsInputs):
    return o.readout["joint_qd"] * o.cfg.dof_vel_scale


def prev_actions(o: ObsInputs):
    return o.actions


PAYLOAD_TERMS: tuple[tuple[str, int, Callable], ...] = (
    ("command", 3, command), ("payload_gravity", 3, payload_gravity))
ROBOT_TERMS: tuple[tuple[str, int, Callable], ...] = (
    ("base_gravity", 3, base_gravity), ("base_lin_vel", 3, base_lin_vel), ("base_ang_vel", 3, base_ang_vel),
    ("base_height", 1, base_height), ("joint_pos", NUM_JOINTS, joint_pos), ("joint_vel", NUM_JOINTS, joint_vel),
    ("prev_actions", NUM_JOINTS, prev_actions))

PAYLOAD_OBS = sum(size for _, size, _ in PAYLOAD_TERMS)
ROBOT_OBS = sum(size for _, size, _ in ROBOT_TERMS)


def proprio_size(num_robots: int) -> int:
    """Table II without the height scans: 6 + 58 N."""
    return PAYLOAD_OBS + ROBOT_OBS * num_robots


def observation_shapes(num_robots: int) -> dict[str, tuple[int, ...]]:
    """Per-world shapes of the observations a policy may read: the paper's network reads
    ``proprio`` and ``height_scan``, the team-size-agnostic ones (``algos/set_networks.py``) the
    per-robot views ``payload``, ``robots``, ``robot_anchor`` and ``height_scan``."""
    return {"proprio": (proprio_size(num_robots),), "height_scan": (num_robots, SCAN_X, SCAN_Y),
            "payload": (PAYLOAD_OBS,), "robots": (num_robots, ROBOT_OBS), "robot_anchor": (num_robots, 3)}


def height_above_terrain(scan, xp=jnp):
    """Base height above the terrain [m] from a raw scan (terrain - base): its four central
    points sit around the base origin."""
    return -xp.mean(scan[..., SCAN_X // 2 - 1:SCAN_X // 2 + 1, SCAN_Y // 2 - 1:SCAN_Y // 2 + 1], axis=(-2, -1))


def height_scan(o: ObsInputs):
    c = o.cfg
    return o.xp.clip(o.readout["height_scan"] + c.height_scan_offset, -c.height_scan_clip, c.height_scan_clip) \
        * c.height_scan_scale


def observe(o: ObsInputs) -> dict:
    """Every observation (module docstring) from ``o``."""
    xp = o.xp
    payload = xp.concatenate([f(o) for _, _, f in PAYLOAD_TERMS], axis=-1)
    robots = xp.concatenate([f(o) for _, _, f in ROBOT_TERMS], axis=-1)
    W, N = robots.shape[:2]
    return {
        "proprio": xp.concatenate([payload, robots.reshape(W, N * ROBOT_OBS)], axis=1),
        "height_scan": height_scan(o),
        "payload": payload,
        "robots": robots,
        "robot_anchor": xp.broadcast_to(o.anchors, (W, N, 3)),  # where each robot holds the payload
    }
