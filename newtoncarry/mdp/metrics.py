"""Walking metrics in physical units: how well a team tracks its payload command.

A reward curve cannot tell walking from standing, so training logs and evaluations report the
payload's velocity error against the command [m/s, rad/s] next to what a motionless team
scores on the same commands, and the distance covered along the command against the
commanded distance. This module names the per-episode sums, computes each step's share of
them and the feet's swing timers for the env (:func:`walking_increments`, :func:`feet_air_time`,
:func:`swing_peaks`), and turns rollout means into the logged values.
"""

from __future__ import annotations

import math
from typing import Mapping

import jax.numpy as jnp

# How the env's ``info`` names what it reports, and how the learner logs it.
REWARD = "reward/"
"""Prefix of each weighted reward term [W]."""
TERMINATION = "termination/"
"""Prefix of each termination term [W] (1 where it ended the episode)."""
EPISODE = "episode/"
"""Prefix of per-episode values [W], meaningful where the episode ended this step."""
DONE = "@done"
"""Suffix of an ``episode/`` value's mean over the episodes that finished in a rollout."""
LEFT_TERRAIN = "truncation/left_terrain"
"""``info`` entry [W]: 1 where the episode was truncated at the terrain's edge."""
LOG = "log"
"""``info`` entry of scalars that are logged as given."""
FINAL_OBS = "final_obs"
"""``info`` entry of the observation before an auto-reset (for the time-out bootstrap)."""
ROBOTS = "robots"
"""``info`` entry of per-robot read-outs ``[W, N, ...]`` of the step, before the done worlds'
reset, and the feet's swings that ended in it (for evaluations; training never reads it, so
jit drops it there)."""
ROBOT_READOUTS = ("base_contact", "leg_contact", "base_pose")


def team_size_prefix(n: int) -> str:
    """The prefix of a team size's own metrics in a mixed-size run (``n4/walk/xy_vel_rmse``);
    unprefixed names are pooled over the sizes."""
    return f"n{n}/"


def episode_mean(name: str) -> str:
    """The logged name of ``episode/<name>``'s mean over finished episodes."""
    return f"{EPISODE}{name}{DONE}"


#: Per-episode sums the env accumulates (``EnvState.walk_sums``).
WALK_SUMS = ("xy_sq_err", "yaw_sq_err", "xy_sq_motionless", "yaw_sq_motionless", "progress_m")

XY_RMSE = "walk/xy_vel_rmse"
"""Payload xy velocity RMSE against the command [m/s], over finished episodes."""
XY_RMSE_MOTIONLESS = "walk/xy_vel_rmse_motionless"
"""The same for a team that does not move, on the same commands (its error is the command)."""
YAW_RMSE = "walk/yaw_rate_rmse"
"""Payload yaw-rate RMSE against the command [rad/s]."""
YAW_RMSE_MOTIONLESS = "walk/yaw_rate_rmse_motionless"
DISTANCE_RATIO = "walk/distance_ratio"
"""Distance covered along the commanded direction / commanded distance (1 = on command)."""

WALKING_METRICS = (XY_RMSE, XY_RMSE_MOTIONLESS, YAW_RMSE, YAW_RMSE_MOTIONLESS, DISTANCE_RATIO)

MIN_SWING_S = 0.1
"""Shortest foot lift counted as a swing [s]: a loaded foot's force flickers through zero for
a step or two, which is no swing."""
SWINGS = "swings"
"""``info`` entry [W]: swings (of at least ``MIN_SWING_S``) that ended with a touch-down this step."""
SWING_PEAK_SUM = "swing_peak_sum_m"
"""``info`` entry [W]: the sum of those swings' peak foot clearances above the terrain [m]."""
SWING_LANDED = "swing_landed"
"""``info[ROBOTS]`` entry [W, N, 4] bool: the feet whose swing ended this step (as ``SWINGS`` counts)."""
SWING_PEAK = "swing_peak_m"
"""``info[ROBOTS]`` entry [W, N, 4]: that swing's peak clearance [m], 0 for the other feet."""
SWING_HEIGHT = "walk/swing_height_m"
"""Mean peak clearance of a swing, the foot sphere's lowest point above the terrain under it [m]."""


def _sqrt(x: float) -> float:
    return math.sqrt(x) if x >= 0.0 else float("nan")


def walking_metrics(metrics: Mapping[str, float]) -> dict[str, float]:
    """The ``walk/*`` values from a rollout's ``episode/<name>@done`` means (NaN when no episode
    finished); ``{}`` when the rollout did not log them (another env)."""
    get = lambda name: float(metrics.get(episode_mean(name), float("nan")))  # noqa: E731
    if episode_mean("xy_vel_mse") not in metrics:
        return {}
    distance = get("command_distance_m")
    swings = float(metrics.get(SWINGS, 0.0))
    return {
        XY_RMSE: _sqrt(get("xy_vel_mse")),
        XY_RMSE_MOTIONLESS: _sqrt(get("xy_vel_mse_motionless")),
        YAW_RMSE: _sqrt(get("yaw_rate_mse")),
        YAW_RMSE_MOTIONLESS: _sqrt(get("yaw_rate_mse_motionless")),
        DISTANCE_RATIO: get("progress_m") / distance if distance > 0.0 else float("nan"),
        # both are rollout means over the same world-steps, so their ratio pools every swing
        SWING_HEIGHT: float(metrics.get(SWING_PEAK_SUM, 0.0)) / swings if swings > 0.0 else float("nan"),
    }


# ---------------------------------------------------------------------------- per-step accumulators
def swing_peaks(swing_peak, clearance, first_contact, air_time, on_ground):
    """Each foot's highest clearance over its swing: ``(landed, landed_peak, swing_peak)``
    ([W, N, 4] each): the feet whose swing of at least ``MIN_SWING_S`` ends in this
    step's touch-down (``air_time`` includes the step, as :func:`feet_air_time` returns it), that
    swing's peak clearance (0 for other feet), and the peaks carried on (feet ``on_ground`` start
    a new swing)."""
    peak = jnp.maximum(swing_peak, clearance)
    landed = first_contact & (air_time >= MIN_SWING_S)
    return landed, jnp.where(landed, peak, 0.0), jnp.where(on_ground, 0.0, peak)


def feet_air_time(air_time, last_contact, foot_force, threshold: float, dt: float):
    """Rudin et al.'s feet air time: ``(contact, first_contact, air_time)`` with the air time of
    each foot including this step (what a touch-down is rewarded for). A contact counts if seen
    this step or the last, which filters MuJoCo's contact flicker."""
    contact = foot_force > threshold
    first_contact = (air_time > 0.0) & (contact | last_contact)
    return contact, first_contact, air_time + dt


def speed_and_along(command, payload_lin_vel):
    """The commanded xy speed and the payload's xy velocity along the commanded direction ([W] each)."""
    cmd_xy = command[:, :2]
    speed = jnp.linalg.norm(cmd_xy, axis=1)
    return speed, jnp.sum(payload_lin_vel[:, :2] * cmd_xy, axis=1) / jnp.maximum(speed, 1e-6)


def walking_increments(command, payload_lin_vel, payload_ang_vel, dt: float) -> dict:
    """This step's contribution to each of ``WALK_SUMS`` ([W] each) from the command and
    the payload's velocity (payload frame): squared errors, the same for a motionless team (the
    command itself), and the distance covered along the commanded direction [m] (in the payload
    frame, so that turning does not shorten it)."""
    cmd_xy, vel_xy = command[:, :2], payload_lin_vel[:, :2]
    speed, along = speed_and_along(command, payload_lin_vel)
    return {
        "xy_sq_err": jnp.sum(jnp.square(cmd_xy - vel_xy), axis=1),
        "yaw_sq_err": jnp.square(command[:, 2] - payload_ang_vel[:, 2]),
        "xy_sq_motionless": jnp.sum(jnp.square(cmd_xy), axis=1),
        "yaw_sq_motionless": jnp.square(command[:, 2]),
        "progress_m": jnp.where(speed > 0.0, along, 0.0) * dt,
    }


def along_command_sq_err(command, payload_lin_vel):
    """The part of this step's ``xy_sq_err`` ([W]) along the command's direction, (|v*| - v . v*/|v*|)^2:
    walking too slow (or too fast) on the commanded line; the rest is sideways drift (all of it
    for a zero command)."""
    speed, along = speed_and_along(command, payload_lin_vel)
    return jnp.where(speed > 0.0, jnp.square(speed - along), 0.0)


def walking_episode_values(walk_sums: dict, steps) -> dict:
    """Per-episode walking values logged as ``episode/<name>`` (mean squared errors over the
    steps run, and the distance covered along the command)."""
    n = jnp.maximum(steps, 1).astype(jnp.float32)
    return {
        EPISODE + "xy_vel_mse": walk_sums["xy_sq_err"] / n,
        EPISODE + "yaw_rate_mse": walk_sums["yaw_sq_err"] / n,
        EPISODE + "xy_vel_mse_motionless": walk_sums["xy_sq_motionless"] / n,
        EPISODE + "yaw_rate_mse_motionless": walk_sums["yaw_sq_motionless"] / n,
        EPISODE + "progress_m": walk_sums["progress_m"],
    }
