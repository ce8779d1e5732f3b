"""Walking metrics in physical units: the per-step increments, their per-episode values, and the
logged RMSEs and distance ratio, against hand computations."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from newtoncarry.env import walking_episode_values, walking_increments
from newtoncarry.metrics import (DISTANCE_RATIO, WALK_SUMS, XY_RMSE, XY_RMSE_MOTIONLESS, YAW_RMSE,
                                 YAW_RMSE_MOTIONLESS, walking_metrics)

DT = 0.02


def test_increments_compare_the_payload_with_the_command_and_with_standing_still():
    command = jnp.array([[1.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])
    lin = jnp.array([[0.5, 0.2, 0.0], [0.1, 0.0, 0.0], [0.6, 0.8, 0.0]])
    ang = jnp.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.1]])
    inc = {k: np.asarray(v) for k, v in walking_increments(command, lin, ang, DT).items()}
    assert set(inc) == set(WALK_SUMS)
    np.testing.assert_allclose(inc["xy_sq_err"], [0.25 + 0.04, 0.01, 0.09 + 0.16], rtol=1e-6)
    np.testing.assert_allclose(inc["yaw_sq_err"], [0.09, 0.0, 0.01], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(inc["xy_sq_motionless"], [1.0, 0.0, 0.25], rtol=1e-6)
    np.testing.assert_allclose(inc["yaw_sq_motionless"], [0.25, 0.0, 0.0], atol=1e-9)
    # along the command only: the sideways 0.2 m/s of world 0 does not count; no command, no progress;
    # twice the commanded speed along its direction counts twice
    np.testing.assert_allclose(inc["progress_m"], [0.5 * DT, 0.0, 1.0 * DT], rtol=1e-6)


def test_episode_values_are_means_over_the_steps_run():
    sums = {k: jnp.array([2.0, 3.0]) for k in WALK_SUMS}
    values = walking_episode_values(sums, jnp.array([4, 0]))
    np.testing.assert_allclose(np.asarray(values["episode/xy_vel_mse"]), [0.5, 3.0])  # 0 steps counts as 1
    np.testing.assert_allclose(np.asarray(values["episode/progress_m"]), [2.0, 3.0])


def test_logged_values_are_root_mean_squares_and_a_ratio_of_distances():
    rollout = {"episode/xy_vel_mse@done": 0.09, "episode/xy_vel_mse_motionless@done": 0.4225,
               "episode/yaw_rate_mse@done": 0.01, "episode/yaw_rate_mse_motionless@done": 0.0833,
               "episode/progress_m@done": 9.0, "episode/command_distance_m@done": 12.0}
    m = walking_metrics(rollout)
    assert m[XY_RMSE] == pytest.approx(0.3) and m[XY_RMSE_MOTIONLESS] == pytest.approx(0.65)
    assert m[YAW_RMSE] == pytest.approx(0.1) and m[YAW_RMSE_MOTIONLESS] == pytest.approx(math.sqrt(0.0833))
    assert m[DISTANCE_RATIO] == pytest.approx(0.75)
    nothing_finished = {k: float("nan") for k in rollout}
    assert all(math.isnan(v) for v in walking_metrics(nothing_finished).values())
    assert walking_metrics({"rollout/reward_mean": 1.0}) == {}  # another env: nothing derived
