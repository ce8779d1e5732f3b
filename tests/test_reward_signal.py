"""eval.reward_signal on the real team: noise-free actions keep every step's clipped total
positive, and the exploration noise rsl_rl starts with (std 1.0) saturates the torques, so
the torque-limit penalty appears and far fewer steps keep a signal (why the default std is 0.5)."""

from eval import reward_signal


def test_exploration_noise_costs_the_untrained_team_its_reward_signal(tmp_path):
    out = reward_signal.main(["--robots", "2", "--envs", "4", "--steps", "6", "--stds", "1.0", "0",
                              "--device", "cpu", "--json", str(tmp_path / "r.json")])
    noisy, still = out["results"]
    assert still["positive_total_share"] == 1.0
    assert still["term_means"]["torque_limits"] == 0.0
    assert noisy["term_means"]["torque_limits"] < -0.01
    assert noisy["positive_total_share"] < 0.2
    assert (tmp_path / "r.json").exists()
