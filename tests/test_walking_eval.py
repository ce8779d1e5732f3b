"""The walking evaluation on the real environment (CPU): fixed commands drive the team, and an
untrained policy fails the bar that the shipped policies must pass (``tests/test_shipped_policies.py``
uses the same check)."""

from __future__ import annotations

import pytest

from algos.policy_file import load_policy
from eval.walking import eval_overrides, evaluate, schedule, walks
from eval.rollout import policy_env
from tests.conftest import write_tiny_policy


@pytest.fixture(scope="module")
def untrained_policy(tmp_path_factory):
    """A small, freshly initialized policy for N = 2 on flat ground (its actions stay near zero)."""
    return load_policy(write_tiny_policy(tmp_path_factory.mktemp("policy") / "untrained", action_gain=1.0))


def test_an_untrained_team_does_not_walk_the_commanded_distance(untrained_policy):
    env = policy_env(untrained_policy, 2, overrides=eval_overrides({}))
    result = evaluate(untrained_policy, env, 2.0, schedule([0.5, 0.0, 0.0], [0.0, 0.3, 0.0], 1.0, env.dt))
    # the motionless reference is the RMS of the commands: 0.5 m/s for 1 s, then 0.3 m/s for 1 s
    assert result["xy_vel_rmse_motionless"] == pytest.approx(((0.25 + 0.09) / 2) ** 0.5, rel=0.02)
    assert result["commanded_distance_m"] == pytest.approx(0.8, rel=0.03)
    assert result["distance_ratio"] < 0.3 and result["survival"] == 1.0
    # a team that barely moves is short of the command along its direction, not beside it
    assert result["xy_vel_rmse_along"] ** 2 + result["xy_vel_rmse_across"] ** 2 == pytest.approx(
        result["xy_vel_rmse"] ** 2, rel=1e-4)
    assert result["xy_vel_rmse_along"] > 2 * result["xy_vel_rmse_across"]
    from newtoncarry.mdp.terminations import TERMINATIONS

    assert result["ended_by"] == {name: 0.0 for name in TERMINATIONS}  # every cause reported, none hit
    assert not walks(result)


def test_evaluation_refuses_staggered_episodes(untrained_policy):
    env = policy_env(untrained_policy, 1, overrides={"random_initial_time": "true"})
    with pytest.raises(ValueError, match="random_initial_time off"):
        evaluate(untrained_policy, env, 0.1)


def test_play_writes_one_row_per_world_and_step_at_the_fixed_command(untrained_policy, tmp_path):
    import csv

    import scenarios.play as play

    out = tmp_path / "play.csv"
    play.main(["--policy", untrained_policy.directory, "--command", "0.4", "0", "0.1", "--seconds", "0.1",
               "--envs", "2", "--set", "model.team.payload_mass=20", "--csv", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert list(rows[0]) == play.COLUMNS and len(rows) == 5 * 2  # 5 control steps x 2 worlds
    assert {(r["cmd_vx"], r["cmd_wz"]) for r in rows} == {("0.40000", "0.10000")}
    with pytest.raises(SystemExit, match="play: .*expects .* this env gives"):  # a 3-robot env for a 2-robot policy
        play.main(["--policy", untrained_policy.directory, "--set", "model.team.num_robots=3", "--csv", str(out)])
    with pytest.raises(SystemExit, match="play: no policy folder"):
        play.main(["--policy", str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match=r"^play: -1.0 s is shorter than one control step \(0.02 s\)"):
        play.main(["--policy", untrained_policy.directory, "--seconds", "-1", "--csv", str(tmp_path / "no.csv")])
    assert not (tmp_path / "no.csv").exists()


def test_the_error_splits_by_commanded_speed_and_direction(untrained_policy):
    """A team that barely moves: 1 s of 0.6 m/s forward, then 1 s of 0.3 m/s sideways. Each phase
    lands in its own speed and direction class with its own RMSE (about the command itself), and
    the classes' shares and squared errors add up to the pooled ones."""
    env = policy_env(untrained_policy, 2, overrides=eval_overrides({}))
    result = evaluate(untrained_policy, env, 2.0, schedule([0.6, 0.0, 0.0], [0.0, -0.3, 0.0], 1.0, env.dt))
    by_speed = {tuple(c["speed_m_s"]): c for c in result["by_command"]["speed"]}
    by_direction = {c["direction"]: c for c in result["by_command"]["direction"]}
    assert by_speed[(0.25, 0.5)]["share"] == pytest.approx(0.5, abs=0.02)
    assert by_speed[(0.5, 0.75)]["share"] == pytest.approx(0.5, abs=0.02)
    assert by_speed[(0.0, 0.25)]["share"] == 0.0 and by_speed[(0.0, 0.25)]["xy_vel_rmse"] is None
    assert by_speed[(0.5, 0.75)]["xy_vel_rmse"] == pytest.approx(0.6, rel=0.2)
    assert by_speed[(0.25, 0.5)]["xy_vel_rmse"] == pytest.approx(0.3, rel=0.2)
    assert by_direction["forward"]["xy_vel_rmse"] == by_speed[(0.5, 0.75)]["xy_vel_rmse"]
    assert by_direction["sideways"]["share"] == pytest.approx(0.5, abs=0.02) and by_direction["backward"]["share"] == 0
    assert all(abs(c["speed_ratio"]) < 0.3 for c in (by_direction["forward"], by_direction["sideways"]))
    for classes in result["by_command"].values():
        assert sum(c["share"] for c in classes) == pytest.approx(1.0)
        assert sum(c["share"] * (c["xy_vel_rmse"] or 0) ** 2 for c in classes) == pytest.approx(
            result["xy_vel_rmse"] ** 2, rel=1e-4)
        assert sum(c["share"] * (c["xy_vel_rmse_along"] or 0) ** 2 for c in classes) == pytest.approx(
            result["xy_vel_rmse_along"] ** 2, rel=1e-4)


def test_each_end_is_counted_in_the_class_of_the_command_it_happened_under(untrained_policy):
    """A hinge tolerance of 1 nm tears every team's hinge at once: one counted step and one end
    per world, all under the first command (0.6 m/s forward), none under the second."""
    env = policy_env(untrained_policy, 3, overrides=eval_overrides({"hinge_break_distance": "1e-9"}))
    result = evaluate(untrained_policy, env, 1.0, schedule([0.6, 0.0, 0.0], [0.0, -0.3, 0.0], 0.5, env.dt))
    assert result["survival"] == 0.0 and result["ended_by"]["hinge_torn"] == 1.0
    by_speed = {tuple(c["speed_m_s"]): c for c in result["by_command"]["speed"]}
    by_direction = {c["direction"]: c for c in result["by_command"]["direction"]}
    assert by_speed[(0.5, 0.75)]["ends"] == 3 and by_direction["forward"]["ends"] == 3
    assert by_speed[(0.5, 0.75)]["ends_per_min"] == pytest.approx(60 / env.dt)  # one end per counted step
    assert by_speed[(0.25, 0.5)]["ends"] == 0 and by_speed[(0.25, 0.5)]["ends_per_min"] is None
    assert sum(c["ends"] for c in result["by_command"]["speed"]) == 3


def test_command_classes_follow_speed_edges_and_the_45_degree_sectors():
    import jax.numpy as jnp
    import numpy as np

    from eval.walking import command_classes

    command = jnp.array([[0.0, 0.0, 0.3], [0.2, 0.0, 0], [-0.6, 0.1, 0], [0.3, 0.4, 0], [0.9, -0.3, 0], [0.1, -0.8, 0]])
    by_speed, by_direction = (np.asarray(a) for a in command_classes(command))
    assert by_speed.argmax(axis=1).tolist() == [0, 0, 2, 2, 3, 3]  # |v| 0, 0.2, 0.61, 0.5 (edge: up), 0.95, 0.81
    assert by_direction.tolist() == [[0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 1, 0]]
