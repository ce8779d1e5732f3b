"""Walking metrics in physical units: the per-step increments, their per-episode values, and the
logged RMSEs and distance ratio, against hand computations."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from newtoncarry.mdp.metrics import (DISTANCE_RATIO, SWING_HEIGHT, SWING_PEAK_SUM, SWINGS, WALK_SUMS, XY_RMSE,
                                     XY_RMSE_MOTIONLESS, YAW_RMSE, YAW_RMSE_MOTIONLESS, along_command_sq_err,
                                     feet_air_time, swing_peaks, walking_episode_values, walking_increments,
                                     walking_metrics)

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


def test_the_error_along_the_command_is_the_speed_lag_and_the_rest_is_sideways():
    command = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.3, 0.4, 0.0], [0.0, -0.5, 0.0]])
    lin = jnp.array([[0.7, 0.2, 0.0], [0.1, 0.0, 0.0], [0.6, 0.8, 0.0], [0.3, -0.5, 0.0]])
    along = np.asarray(along_command_sq_err(command, lin))
    # 0.3 m/s short of 1 m/s (the sideways 0.2 is not along); no command: all of it sideways;
    # twice the commanded speed: 0.5 m/s too fast; on speed but drifting 0.3 m/s: nothing along
    np.testing.assert_allclose(along, [0.09, 0.0, 0.25, 0.0], atol=1e-7)
    total = np.asarray(walking_increments(command, lin, lin, DT)["xy_sq_err"])
    np.testing.assert_allclose(total - along, [0.04, 0.01, 0.0, 0.09], atol=1e-7)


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
    assert math.isnan(m[SWING_HEIGHT])  # no swing logged
    # swing height: the two per-step means over the same world-steps give the pooled mean peak
    assert walking_metrics(rollout | {SWINGS: 0.5, SWING_PEAK_SUM: 0.04})[SWING_HEIGHT] == pytest.approx(0.08)
    nothing_finished = {k: float("nan") for k in rollout}
    assert all(math.isnan(v) for v in walking_metrics(nothing_finished).values())
    assert walking_metrics({"rollout/reward_mean": 1.0}) == {}  # another env: nothing derived


def test_swings_count_their_peak_clearance_at_touch_down_and_skip_force_flicker():
    # one world, one robot; foot 0 lifts for 6 steps peaking at 8 cm, foot 1 for 3 steps (its
    # force flickering through zero under load), feet 2 and 3 stand
    lifted = {0: [0, 1, 1, 1, 1, 1, 1, 0, 0], 1: [0, 0, 0, 1, 1, 1, 0, 0, 0]}
    height = [0.0, 0.02, 0.05, 0.08, 0.06, 0.03, 0.01, 0.0, 0.0]
    air, last, peak = jnp.zeros((1, 1, 4)), jnp.zeros((1, 1, 4), bool), jnp.zeros((1, 1, 4))
    swings, peaks = 0.0, 0.0
    for t in range(len(height)):
        force = np.full((1, 1, 4), 200.0)
        clearance = np.zeros((1, 1, 4))
        for k, up in lifted.items():
            if up[t]:
                force[0, 0, k], clearance[0, 0, k] = 0.0, height[t] if k == 0 else 0.004
        contact, first, air = feet_air_time(air, last, jnp.asarray(force), 1.0, DT)
        landed, landed_peak, peak = swing_peaks(peak, jnp.asarray(clearance), first, air, contact | last)
        air, last = air * ~(contact | last), contact
        swings += float(landed.sum())
        peaks += float(landed_peak.sum())
    assert swings == 1.0  # foot 0's swing; foot 1's lift (0.06 s in the air) is under MIN_SWING_S
    assert peaks == pytest.approx(0.08)
