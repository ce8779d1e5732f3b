"""Table III reward terms, one small pure function each (JAX).

Every term maps :class:`TeamQuantities` (everything already in the right frame) to a
``[W]`` array of *unweighted* values; ``env.py`` multiplies each by its weight in
``RewardConfig`` and by the control dt, in one place (``weighted_terms``).

Readings of the table that the paper leaves open (all documented in the README):

- Tracking terms are exp(-err^2 / sigma) of the payload's velocity in its own frame. By
  default x and y share one term (``lin_vel_xy``) and sigma is 0.25 (legged_gym); Table III's
  per-axis terms with sigma = 1 stay available (``docs/design.md`` says why they are off).
- ``lin_vel_z`` and ``ang_vel_xy`` penalize the *payload's* motion by default, as the
  text says ("vertical velocities and angular velocities along the payload's x and y
  axes incur penalties"); ``vertical_motion_of='base'`` gives Table III's base version,
  summed over robots. ``ang_vel_xy`` is w_x^2 + w_y^2 (legged_gym), not (w_x + w_y)^2.
- Orientation terms are |g - R^T g|^2 with unit gravity g = (0, 0, -1): 2 (1 - cos tilt).
- ``torques`` is the sum of squared torques (legged_gym; the table's scale -2e-5 only
  makes sense for squares); ``torque_limits`` sums max(|tau| - soft x limit, 0).
- Per-robot terms are summed over a robot's joints and averaged over robots
  (``per_robot_reduction``; ``'sum'`` sums over robots too).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from newtoncarry.config import RewardConfig


class TeamQuantities(NamedTuple):
    """What the reward terms read, for W worlds of N robots."""

    command: jnp.ndarray  # [W, 3] V*lx, V*ly, w*lz (payload frame)
    payload_lin_vel: jnp.ndarray  # [W, 3] payload frame
    payload_ang_vel: jnp.ndarray  # [W, 3] payload frame
    payload_gravity: jnp.ndarray  # [W, 3] unit gravity in the payload frame
    base_lin_vel: jnp.ndarray  # [W, N, 3] base frame
    base_ang_vel: jnp.ndarray  # [W, N, 3] base frame
    base_gravity: jnp.ndarray  # [W, N, 3]
    base_height: jnp.ndarray  # [W, N] above the terrain under the base
    joint_vel: jnp.ndarray  # [W, N, 16]
    prev_joint_vel: jnp.ndarray  # [W, N, 16]
    joint_tau: jnp.ndarray  # [W, N, 16]
    effort_limit: jnp.ndarray  # [16]
    actions: jnp.ndarray  # [W, N, 16]
    prev_actions: jnp.ndarray  # [W, N, 16]
    leg_contact: jnp.ndarray  # [W, N] bool: thigh/shank on the ground
    first_contact: jnp.ndarray  # [W, N, 4] bool: foot touched down this step
    air_time: jnp.ndarray  # [W, N, 4] seconds in the air before this touch-down
    foot_clearance: jnp.ndarray  # [W, N, 4] lowest point of each foot above the terrain under it [m]
    foot_speed: jnp.ndarray  # [W, N, 4] horizontal speed of each foot [m/s]
    terminated: jnp.ndarray  # [W] bool
    dt: float


GRAVITY_DIR = jnp.array([0.0, 0.0, -1.0])


def _exp_tracking(err, cfg):
    return jnp.exp(-jnp.square(err) / cfg.tracking_sigma)


def _over_robots(x, cfg):
    """Combine a per-robot value ``[W, N]`` over the team (``cfg.per_robot_reduction``)."""
    return jnp.mean(x, axis=1) if cfg.per_robot_reduction == "mean" else jnp.sum(x, axis=1)


def lin_vel_xy(q: TeamQuantities, cfg: RewardConfig):
    err = jnp.sum(jnp.square(q.command[:, :2] - q.payload_lin_vel[:, :2]), axis=1)
    return jnp.exp(-err / cfg.tracking_sigma)


def lin_vel_x(q: TeamQuantities, cfg: RewardConfig):
    return _exp_tracking(q.command[:, 0] - q.payload_lin_vel[:, 0], cfg)


def lin_vel_y(q: TeamQuantities, cfg: RewardConfig):
    return _exp_tracking(q.command[:, 1] - q.payload_lin_vel[:, 1], cfg)


def ang_vel_z(q: TeamQuantities, cfg: RewardConfig):
    return _exp_tracking(q.command[:, 2] - q.payload_ang_vel[:, 2], cfg)


def lin_vel_z(q: TeamQuantities, cfg: RewardConfig):
    if cfg.vertical_motion_of == "base":
        return _over_robots(jnp.square(q.base_lin_vel[..., 2]), cfg)
    return jnp.square(q.payload_lin_vel[:, 2])


def ang_vel_xy(q: TeamQuantities, cfg: RewardConfig):
    if cfg.vertical_motion_of == "base":
        return _over_robots(jnp.sum(jnp.square(q.base_ang_vel[..., :2]), axis=2), cfg)
    return jnp.sum(jnp.square(q.payload_ang_vel[:, :2]), axis=1)


def payload_orientation(q: TeamQuantities, cfg: RewardConfig):
    return jnp.sum(jnp.square(GRAVITY_DIR - q.payload_gravity), axis=1)


def robot_orientation(q: TeamQuantities, cfg: RewardConfig):
    return _over_robots(jnp.sum(jnp.square(GRAVITY_DIR - q.base_gravity), axis=2), cfg)


def base_height(q: TeamQuantities, cfg: RewardConfig):
    return _over_robots(jnp.square(cfg.base_height_target - q.base_height), cfg)


def torques(q: TeamQuantities, cfg: RewardConfig):
    return _over_robots(jnp.sum(jnp.square(q.joint_tau), axis=2), cfg)


def dof_acc(q: TeamQuantities, cfg: RewardConfig):
    return _over_robots(jnp.sum(jnp.square((q.joint_vel - q.prev_joint_vel) / q.dt), axis=2), cfg)


def torque_limits(q: TeamQuantities, cfg: RewardConfig):
    excess = jnp.abs(q.joint_tau) - cfg.soft_torque_limit * q.effort_limit
    return _over_robots(jnp.sum(jnp.maximum(excess, 0.0), axis=2), cfg)


def action_rate(q: TeamQuantities, cfg: RewardConfig):
    return _over_robots(jnp.sum(jnp.square(q.prev_actions - q.actions), axis=2), cfg)


def collision(q: TeamQuantities, cfg: RewardConfig):
    """Robots whose thighs or shanks touch the ground (a count, or a share with 'mean')."""
    return _over_robots(q.leg_contact.astype(jnp.float32), cfg)


def termination(q: TeamQuantities, cfg: RewardConfig):
    return q.terminated.astype(jnp.float32)


def feet_air_time(q: TeamQuantities, cfg: RewardConfig):
    """Rudin et al.: reward steps longer than the target air time, at touch-down, only
    while the team is commanded to move."""
    steps = _over_robots(jnp.sum((q.air_time - cfg.feet_air_time_target) * q.first_contact, axis=2), cfg)
    moving = jnp.linalg.norm(q.command[:, :2], axis=1) > 0.1
    return steps * moving


def feet_clearance(q: TeamQuantities, cfg: RewardConfig):
    """|clearance - target| x sqrt(|v_xy|) per foot (Playground's Go1 ``_cost_feet_clearance``,
    clearance over the terrain instead of world z): feet in stance cost nothing."""
    miss = jnp.abs(q.foot_clearance - cfg.feet_clearance_target) * jnp.sqrt(q.foot_speed)
    return _over_robots(jnp.sum(miss, axis=2), cfg)


TERMS = {
    f.__name__: f
    for f in (lin_vel_xy, lin_vel_x, lin_vel_y, ang_vel_z, lin_vel_z, ang_vel_xy, payload_orientation, robot_orientation,
              base_height, torques, dof_acc, torque_limits, action_rate, collision, termination, feet_air_time,
              feet_clearance)
}
TRACKING_TERMS = ("lin_vel_xy", "lin_vel_x", "lin_vel_y", "ang_vel_z")


def active_terms(cfg: RewardConfig) -> dict:
    """Terms with a non-zero weight, in table order."""
    return {name: f for name, f in TERMS.items() if getattr(cfg, name) != 0.0}


def weighted_terms(q: TeamQuantities, cfg: RewardConfig) -> dict[str, jnp.ndarray]:
    """Each active term x its weight x dt (the only place where dt scaling happens)."""
    return {name: f(q, cfg) * (getattr(cfg, name) * q.dt) for name, f in active_terms(cfg).items()}


def tracking_score(q: TeamQuantities, cfg: RewardConfig) -> jnp.ndarray:
    """Mean of the three unweighted tracking terms, in [0, 1] (paper Fig. 4)."""
    return (lin_vel_x(q, cfg) + lin_vel_y(q, cfg) + ang_vel_z(q, cfg)) / 3.0


def total_reward(terms: dict, only_positive: bool):
    """Sum of the weighted terms; with ``only_positive`` the sum without ``termination`` is
    clipped at zero first and the termination penalty added after (legged_gym's order, so
    that the clip cannot hide the penalty for falling)."""
    if not only_positive:
        return sum(terms.values())
    rest = sum(v for k, v in terms.items() if k != "termination")
    return jnp.maximum(rest, 0.0) + terms.get("termination", 0.0)


def motionless_tracking(command_level, commands, sigma: float) -> float:
    """Expected ``tracking_score`` of a team that does not move, for commands drawn
    uniformly from the ranges of ``command_level`` (``CommandConfig`` semantics): the
    baseline a learned policy has to beat. For u ~ U[-a, a],
    E[exp(-u^2 / sigma)] = sqrt(pi sigma) erf(a / sqrt(sigma)) / (2 a)."""
    frac = commands.range_fraction(command_level)

    def expected(a):
        return 1.0 if a <= 0 else math.sqrt(math.pi * sigma) * math.erf(a / math.sqrt(sigma)) / (2.0 * a)

    return sum(expected(frac * m) for m in commands.maxima) / 3.0
