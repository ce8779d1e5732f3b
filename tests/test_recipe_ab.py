"""The A/B table reads each arm's last training iterations from its metrics file."""

import csv

import pytest

from eval.recipe_ab import ARMS, markdown_table, train_command, training_tail


def test_training_tail_averages_the_last_iterations_and_skips_gaps(tmp_path):
    path = tmp_path / "metrics.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "perf/total_samples", "walk/xy_vel_rmse", "walk/xy_vel_rmse_motionless"])
        w.writerows([[1, 100, 0.9, 0.65], [2, 200, "", 0.65], [3, 300, 0.3, ""], [4, 400, 0.5, 0.6]])
    tail = training_tail(str(path), 3)
    assert tail["iterations"] == 4 and tail["samples"] == 400
    assert tail["walk/xy_vel_rmse"] == pytest.approx(0.4)  # (0.3 + 0.5) / 2: the empty cell is skipped
    assert tail["walk/xy_vel_rmse_motionless"] == pytest.approx(0.625)
    table = markdown_table([{"arm": "recipe", "train": tail}])
    assert "| recipe | 4 | 0.0 M | 0.400 | 0.625 |" in table


def test_each_arm_is_one_train_command_with_its_overrides():
    class Args:
        robots, terrain, envs, budget, seed, checkpoint_every, device, init_from = 2, "flat", 64, 60, 0, 50, None, None

    cmd = train_command("table3", Args, "runs/x")
    assert cmd[1:3] == ["-m", "scenarios.train"] and "rewards.tracking_sigma=1" in cmd
    assert any(c.startswith("init_log_std=") for c in cmd) and train_command("recipe", Args, "r").count("--set") == 0
    assert set(ARMS) >= {"recipe", "table3"}
