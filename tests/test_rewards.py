"""Issue 3: every Table III term against a hand computation on a constructed state."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import newtoncarry.mdp.rewards as rw
from newtoncarry.config import CommandConfig, CurriculumConfig, RewardConfig
from newtoncarry.frames import quat_rotate_inverse
from newtoncarry.env import EpisodeStats
from newtoncarry.mdp.metrics import walking_increments
from newtoncarry.mdp.curricula import (column_level_weights, curriculum_tracking, terrain_curriculum_distance,
                                       update_command_level, update_terrain_level, world_columns)
from newtoncarry.mdp.rewards import total_reward

W, N = 1, 2
CFG = RewardConfig()
SUM = RewardConfig(per_robot_reduction="sum")  # the hand computations below sum over robots
G = np.array([0.0, 0.0, -1.0])


def quantities(**overrides) -> rw.TeamQuantities:
    """A team standing still, level, tracking a zero command, then the overrides."""
    base = dict(
        command=jnp.zeros((W, 3)), payload_lin_vel=jnp.zeros((W, 3)), payload_ang_vel=jnp.zeros((W, 3)),
        payload_gravity=jnp.tile(G, (W, 1)), base_lin_vel=jnp.zeros((W, N, 3)), base_ang_vel=jnp.zeros((W, N, 3)),
        base_gravity=jnp.tile(G, (W, N, 1)), base_height=jnp.full((W, N), CFG.base_height_target),
        joint_vel=jnp.zeros((W, N, 16)), prev_joint_vel=jnp.zeros((W, N, 16)), joint_tau=jnp.zeros((W, N, 16)),
        effort_limit=jnp.full(16, 80.0), actions=jnp.zeros((W, N, 16)), prev_actions=jnp.zeros((W, N, 16)),
        leg_contact=jnp.zeros((W, N), bool), first_contact=jnp.zeros((W, N, 4), bool),
        air_time=jnp.zeros((W, N, 4)), foot_clearance=jnp.zeros((W, N, 4)), foot_speed=jnp.zeros((W, N, 4)),
        terminated=jnp.zeros(W, bool), dt=0.02,
    )
    base.update({k: jnp.asarray(v) for k, v in overrides.items()})
    return rw.TeamQuantities(**base)


def term(name, cfg=CFG, **overrides) -> float:
    return float(rw.TERMS[name](quantities(**overrides), cfg)[0])


def test_perfect_tracking_gives_one_for_each_exp_term():
    cmd = [[0.7, -0.3, 0.4]]
    q = dict(command=cmd, payload_lin_vel=[[0.7, -0.3, 0.0]], payload_ang_vel=[[0.0, 0.0, 0.4]])
    for name in rw.TRACKING_TERMS:
        assert term(name, **q) == pytest.approx(1.0)
    table3 = RewardConfig(tracking_sigma=1.0)
    assert term("lin_vel_x", table3, command=[[1.0, 0, 0]], payload_lin_vel=[[0.5, 0, 0]]) == pytest.approx(math.exp(-0.25))
    sigma = RewardConfig(tracking_sigma=0.25)
    assert term("ang_vel_z", sigma, command=[[0, 0, 1.0]]) == pytest.approx(math.exp(-4.0))
    # x and y in one term: exp(-(ex^2 + ey^2) / sigma)
    assert term("lin_vel_xy", sigma, command=[[0.3, 0.4, 0]]) == pytest.approx(math.exp(-0.25 / 0.25))


def test_tilted_payload_gives_the_exact_orientation_penalty():
    angle = math.radians(10.0)
    quat = jnp.array([[math.sin(angle / 2), 0.0, 0.0, math.cos(angle / 2)]])  # about x
    gravity = quat_rotate_inverse(quat, jnp.array([G]))
    assert term("payload_orientation", payload_gravity=gravity) == pytest.approx(2 * (1 - math.cos(angle)), rel=1e-5)
    # two robots pitched by 5 deg each, summed
    quat = jnp.tile(jnp.array([0.0, math.sin(math.radians(2.5)), 0.0, math.cos(math.radians(2.5))]), (1, 2, 1))
    gravity = quat_rotate_inverse(quat, jnp.broadcast_to(jnp.array(G), (1, 2, 3)))
    assert term("robot_orientation", SUM, base_gravity=gravity) == pytest.approx(4 * (1 - math.cos(math.radians(5))), rel=1e-4)
    assert term("robot_orientation", base_gravity=gravity) == pytest.approx(2 * (1 - math.cos(math.radians(5))), rel=1e-4)
    assert term("payload_orientation") == 0.0


def test_motion_penalties_payload_and_base_versions():
    assert term("lin_vel_z", payload_lin_vel=[[0.0, 0.0, 0.3]]) == pytest.approx(0.09)
    assert term("ang_vel_xy", payload_ang_vel=[[0.1, 0.2, 0.5]]) == pytest.approx(0.05)
    base = RewardConfig(vertical_motion_of="base", per_robot_reduction="sum")
    v = np.zeros((1, 2, 3))
    v[0, :, 2] = [0.1, 0.2]
    assert term("lin_vel_z", base, base_lin_vel=v, payload_lin_vel=[[0, 0, 9.0]]) == pytest.approx(0.05)
    w = np.zeros((1, 2, 3))
    w[0, 0, :2] = [0.3, 0.4]
    assert term("ang_vel_xy", base, base_ang_vel=w) == pytest.approx(0.25)


def test_height_torque_acceleration_and_action_terms():
    assert term("base_height", SUM, base_height=[[0.45, 0.56]]) == pytest.approx(0.05**2 + 0.06**2)
    assert term("torques", SUM, joint_tau=np.full((1, 2, 16), 2.0)) == pytest.approx(4.0 * 32)
    qd = np.full((1, 2, 16), 0.02)
    assert term("dof_acc", SUM, joint_vel=qd) == pytest.approx(32.0)  # (0.02 / 0.02)^2 per joint
    tau = np.zeros((1, 2, 16))
    tau[0, 0, 3] = 80.0
    tau[0, 1, 15] = -75.0
    assert term("torque_limits", SUM, joint_tau=tau) == pytest.approx((80 - 72) + (75 - 72))
    assert term("action_rate", SUM, actions=np.full((1, 2, 16), 0.1)) == pytest.approx(0.32, rel=1e-5)


@pytest.mark.parametrize("name, value", [
    ("base_height", dict(base_height=[[0.45, 0.56]])), ("torques", dict(joint_tau=np.full((1, 2, 16), 2.0))),
    ("action_rate", dict(actions=np.full((1, 2, 16), 0.1))), ("collision", dict(leg_contact=[[True, False]])),
])
def test_per_robot_terms_are_averaged_over_the_team_by_default(name, value):
    # mean over robots keeps the penalties' balance against the (team) tracking reward for every N
    assert term(name, **value) == pytest.approx(term(name, SUM, **value) / N)


def test_contact_termination_and_air_time_terms():
    assert term("collision", SUM, leg_contact=[[True, False]]) == 1.0
    assert term("termination", terminated=[True]) == 1.0
    first = np.zeros((1, 2, 4), bool)
    first[0, 0, 0] = first[0, 1, 3] = True
    air = np.full((1, 2, 4), 0.7)
    moving = term("feet_air_time", SUM, first_contact=first, air_time=air, command=[[0.5, 0.0, 0.0]])
    assert moving == pytest.approx(2 * (0.7 - CFG.feet_air_time_target))
    assert term("feet_air_time", first_contact=first, air_time=air) == 0.0  # no command, no reward


def test_feet_clearance_charges_moving_feet_away_from_the_target_height():
    cfg = RewardConfig(feet_clearance=-1.0, per_robot_reduction="sum")
    clearance = np.zeros((1, 2, 4))
    speed = np.zeros((1, 2, 4))
    assert term("feet_clearance", cfg, foot_clearance=clearance, foot_speed=speed) == 0.0  # stance: no cost
    clearance[0, 0, 1], speed[0, 0, 1] = 0.04, 0.5  # one low swing
    expected = abs(0.04 - cfg.feet_clearance_target) * math.sqrt(0.5)
    assert term("feet_clearance", cfg, foot_clearance=clearance, foot_speed=speed) == pytest.approx(expected, rel=1e-5)
    clearance[0, 0, 1] = cfg.feet_clearance_target  # at the target height: no cost
    assert term("feet_clearance", cfg, foot_clearance=clearance, foot_speed=speed) == pytest.approx(0.0, abs=1e-9)
    assert "feet_clearance" not in rw.active_terms(CFG)  # not in Table III: off by default


def test_weights_and_dt_are_applied_once():
    q = quantities(payload_lin_vel=[[0.0, 0.0, 0.3]])
    terms = rw.weighted_terms(q, CFG)
    assert float(terms["lin_vel_z"][0]) == pytest.approx(0.09 * CFG.lin_vel_z * 0.02)
    assert float(terms["lin_vel_xy"][0]) == pytest.approx(1.0 * CFG.lin_vel_xy * 0.02)
    assert "lin_vel_x" not in terms  # Table III's per-axis terms are off by default
    assert "torques" not in rw.weighted_terms(q, RewardConfig(torques=0.0))  # zero weight skips


def test_command_curriculum_promotes_and_demotes():
    cfg = CommandConfig(num_levels=5)
    level = jnp.array([0, 2, 2, 4, 0, 3])
    tracking = jnp.array([0.85, 0.85, 0.3, 0.9, 0.1, 0.6])
    done = jnp.array([True, True, True, True, True, False])
    new = update_command_level(level, tracking, done, cfg)
    assert new.tolist() == [1, 3, 1, 4, 0, 3]  # clipped at both ends; not-done keeps its level


def test_a_team_that_falls_early_is_not_promoted():
    # 10 steps of perfect tracking, then a fall, in a 1500-step episode: the mean over the
    # full episode is 10/1500 (demote), not 1.0 (promote) as a mean over the steps run.
    full, run = CommandConfig(), CommandConfig(mean_over_full_episode=False)
    score = curriculum_tracking(jnp.array([10.0, 1500.0]), jnp.array([10, 1500]), 1500, full)
    np.testing.assert_allclose(np.asarray(score), [10 / 1500, 1.0])
    assert update_command_level(jnp.array([2, 2]), score, jnp.array([True, True]), full).tolist() == [1, 3]
    assert float(curriculum_tracking(jnp.array(10.0), jnp.array(10), 1500, run)) == pytest.approx(1.0)


def test_only_positive_total_clips_the_terms_but_keeps_the_termination_penalty():
    terms = {"lin_vel_x": jnp.array([0.02, 0.02]), "torques": jnp.array([-0.05, -0.01]),
             "termination": jnp.array([-0.02, 0.0])}
    np.testing.assert_allclose(np.asarray(total_reward(terms, True)), [-0.02, 0.01], atol=1e-7)
    np.testing.assert_allclose(np.asarray(total_reward(terms, False)), [-0.05, 0.01], atol=1e-7)


def test_terrain_curriculum_promotes_and_demotes():
    cfg = CurriculumConfig()
    level = jnp.array([3, 3, 3, 0, 9, 3])
    travelled = jnp.array([9.0, 6.0, 4.0, 1.0, 10.0, 0.0])
    commanded = jnp.array([10.0, 10.0, 10.0, 10.0, 10.0, 0.1])
    done = jnp.ones(6, bool)
    new = update_terrain_level(level, travelled, commanded, done, cfg, num_levels=10)
    # 90 % -> up, 60 % -> stays, 40 % -> down, floor at 0, ceiling at 9, too short a command keeps
    assert new.tolist() == [4, 3, 2, 0, 9, 3]


def test_a_perfect_tracker_on_a_curved_path_is_promoted_along_the_command_and_demoted_by_displacement():
    # The payload follows the command (0.5 m/s forward, 0.5 rad/s) exactly for 20 s: a circle of
    # radius 1 m, 10 m of path, but the straight line from the spawn point is 2 sin(5) = 1.9 m.
    dt, steps, command = 0.02, 1000, jnp.array([[0.5, 0.0, 0.5]])
    progress, pos, yaw = 0.0, np.zeros(2), 0.0
    for _ in range(steps):
        progress += float(walking_increments(command, command, command, dt)["progress_m"][0])
        pos += dt * 0.5 * np.array([np.cos(yaw), np.sin(yaw)])
        yaw += dt * 0.5
    commanded = 0.5 * steps * dt
    np.testing.assert_allclose(progress, commanded, rtol=1e-4)
    assert np.linalg.norm(pos) < 0.2 * commanded
    episode = EpisodeStats(reward_sums={}, tracking=jnp.zeros(1), command_distance=jnp.array([commanded]),
                           walk_sums={"progress_m": jnp.array([progress])}, travelled=jnp.array([np.linalg.norm(pos)]))
    level, done = jnp.array([3]), jnp.ones(1, bool)
    for distance, expected in (("along_command", 4), ("displacement", 2)):
        cfg = CurriculumConfig(terrain_distance=distance)
        judged = terrain_curriculum_distance(episode, cfg)
        assert update_terrain_level(level, judged, episode.command_distance, done, cfg, 10).tolist() == [expected]


def test_the_curriculum_log_gives_each_tile_type_its_worlds_mean_level():
    mixed = ("flat", "rough", "stairs_up", "stairs_down")
    level = jnp.array([1, 2, 3, 4, 5, 6], jnp.float32)
    column = world_columns(6, 4)  # as the env assigns them
    got = {name: float(w @ level) for name, w in column_level_weights(mixed, column).items()}
    assert got == {"flat": 3.0, "rough": 4.0, "stairs_up": 3.0, "stairs_down": 4.0}
    assert list(column_level_weights(mixed, np.array([0, 1]))) == ["flat", "rough"]  # no world: left out
    assert column_level_weights(("rough",), np.zeros(6, int)) == {}  # one type: the overall mean says it all


def test_motionless_tracking_baseline_matches_sampling():
    # A team that stands still, scored on commands sampled as the env samples them.
    cfg, sigma = CommandConfig(), 1.0
    rng = np.random.default_rng(0)
    for level in (0, 4):
        frac = (level + 1) / cfg.num_levels
        hi = frac * np.array([cfg.max_lin_vel_x, cfg.max_lin_vel_y, cfg.max_ang_vel_z])
        cmd = rng.uniform(-hi, hi, size=(200_000, 3))
        sampled = np.exp(-cmd ** 2 / sigma).mean()
        assert rw.motionless_tracking(level, cfg, sigma) == pytest.approx(sampled, abs=2e-3)
    assert rw.motionless_tracking(4, cfg, sigma) == pytest.approx(0.864, abs=1e-3)  # the widest range


def test_column_weights_set_each_tile_types_share_of_the_worlds():
    for columns in (1, 3, 4):  # no weights: world i on column i % C, as before the weights existed
        assert world_columns(37, columns).tolist() == (np.arange(37) % columns).tolist()
    column = world_columns(400, 4, (1.0, 3.0, 1.0, 1.0))
    assert np.bincount(column, minlength=4).tolist() == [67, 200, 67, 66]
    assert sorted(set(column[:6].tolist())) == [0, 1, 2, 3]  # interleaved: a few worlds still mix the types
    assert np.bincount(world_columns(8, 4, (0.0, 1.0, 1.0, 0.0)), minlength=4).tolist() == [0, 4, 4, 0]
