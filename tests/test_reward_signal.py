"""eval.diagnose.reward_signal on the real team: noise-free actions keep every step's clipped total
positive, and the exploration noise rsl_rl starts with (std 1.0) saturates the torques, so
the torque-limit penalty appears and far fewer steps keep a signal (why the default std is 0.5)."""

import eval.diagnose.reward_signal as reward_signal


def test_exploration_noise_costs_the_untrained_team_its_reward_signal(tmp_path):
    out = reward_signal.main(["--robots", "2", "--envs", "4", "--steps", "6", "--stds", "1.0", "0",
                              "--device", "cpu", "--json", str(tmp_path / "r.json")])
    noisy, still = out["results"]
    assert still["positive_total_share"] == 1.0
    assert still["term_means"]["torque_limits"] == 0.0
    assert noisy["term_means"]["torque_limits"] < -0.01
    assert noisy["positive_total_share"] < 0.2
    assert (tmp_path / "r.json").exists()


def test_a_policy_is_measured_under_its_own_sampled_and_mean_actions(tmp_path):
    from tests.conftest import write_tiny_policy

    # a near-zero mean and std 1: its samples saturate the torques as the untrained std 1.0 does
    policy = write_tiny_policy(tmp_path / "p", action_gain=1.0, init_log_std=0.0)
    out = reward_signal.main(["--policy", policy, "--envs", "4", "--steps", "6", "--device", "cpu"])
    sampled, mean = out["results"]
    assert (sampled["actions"], mean["actions"]) == ("sampled", "mean") and out["robots"] == 2
    assert mean["positive_total_share"] == 1.0 and mean["negative_part"] == 0.0
    assert mean["term_means"]["torque_limits"] == 0.0
    assert sampled["term_means"]["torque_limits"] < -0.01 and sampled["negative_part"] > 0.0


def test_set_without_a_policy_is_one_line():
    import pytest

    with pytest.raises(SystemExit, match="--set needs --policy"):
        reward_signal.main(["--set", "model.team.payload_mass=30"])
