"""The A/B table reads each arm's last training iterations from its metrics file."""

import csv

import pytest

from eval.studies.recipe_ab import ARMS, markdown_table, train_command
from eval.training_log import training_tail


def test_training_tail_takes_medians_of_the_last_iterations_and_skips_gaps(tmp_path):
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
    evaluated = markdown_table([{"arm": "x", "eval": {"xy_vel_rmse": 0.23, "xy_vel_rmse_along": 0.18,
                                                      "xy_vel_rmse_motionless": 0.64, "yaw_rate_rmse": 0.14,
                                                      "survival": 0.92}}])
    assert evaluated.endswith("| 0.230 | 0.180 | 0.640 | 0.140 | 0.920 |\n")
    assert len(evaluated.splitlines()[0].split("|")) == len(evaluated.splitlines()[2].split("|"))
    # one world's solver blow-up in one iteration does not move the row
    with open(path, "a", newline="") as f:
        csv.writer(f).writerows([[5, 500, 2.0e4, 0.6], [6, 600, 0.35, 0.6]])
    assert training_tail(str(path), 5)["walk/xy_vel_rmse"] == pytest.approx(0.425)  # of 0.3, 0.5, 2e4, 0.35


def test_the_table_of_earlier_runs_needs_no_training(tmp_path):
    from eval.studies.recipe_ab import main

    for arm, rmse in (("recipe", 0.2), ("table3", 0.7)):
        (tmp_path / "runs" / arm).mkdir(parents=True)
        with open(tmp_path / "runs" / arm / "metrics.csv", "w", newline="") as f:
            csv.writer(f).writerows([["step", "perf/total_samples", "walk/xy_vel_rmse"], [9, 900, rmse]])
    result = main(["--from-runs", str(tmp_path / "runs"), "--eval-worlds", "0", "--export", str(tmp_path / "x"),
                   "--training-device", "NVIDIA H100"])
    assert [r["train"]["walk/xy_vel_rmse"] for r in result["arms"]] == [0.2, 0.7]
    assert result["training_device"] == "NVIDIA H100" and (tmp_path / "x" / "ab.md").exists()


class Args:
    robots, terrain, envs, budget, seed, checkpoint_every, device, init_from_of = 2, "flat", 64, 60, 0, 50, None, {}
    overrides, ppo_overrides, resume, init_actor_only = [], [], False, False


def test_each_arm_is_one_train_command_with_its_overrides():
    cmd = train_command("table3", Args, "runs/x")
    assert cmd[1:3] == ["-m", "scenarios.train"] and "rewards.tracking_sigma=1" in cmd
    assert any(c.startswith("init_log_std=") for c in cmd) and train_command("recipe", Args, "r").count("--set") == 0
    assert set(ARMS) >= {"recipe", "table3", "ratio_per_robot", "feet_clearance"}
    assert train_command("bf16_cnn", Args, "r")[-4:] == ["--ppo-set", "matmul_dtype=bfloat16",
                                                         "--ppo-set", "cnn_dtype=bfloat16"]


def test_every_arm_names_real_config_fields_with_values_they_take(monkeypatch):
    from eval.studies.recipe_ab import check_arms

    check_arms(type("Every", (Args,), {"arms": list(ARMS), "eval_conditions": {}}))  # no SystemExit
    for change, message in (({"matmul_dtyp": "bfloat16"}, "matmul_dtyp"), ({"matmul_dtype": "bfloat61"}, "bfloat61")):
        monkeypatch.setitem(ARMS, "typo", ({}, change))
        with pytest.raises(SystemExit, match=message):
            check_arms(type("Typo", (Args,), {"arms": ["typo"], "eval_conditions": {}}))


def test_a_resumed_ab_continues_each_arm_in_its_own_folder():
    class Resumed(Args):
        init_from_of, resume = {"ent_coef0.0025": "policies/n2_flat"}, True

    cmd = train_command("ent_coef0.0025", Resumed, "runs/ab/ent_coef0.0025")
    # train resumes from the arm's checkpoint and falls back to --init-from where it has none
    assert "--resume" in cmd and cmd[cmd.index("--init-from") + 1] == "policies/n2_flat"
    assert cmd[cmd.index("--out") + 1] == "runs/ab/ent_coef0.0025" and "ent_coef=0.0025" in cmd
    assert "--resume" not in train_command("recipe", Args, "r")


def test_an_arm_can_continue_its_own_line_while_the_others_start_from_the_common_policy(tmp_path):
    from eval.studies.recipe_ab import init_from_of

    for name in ("common", "own"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "policy.json").write_text("{}")
    common, own = str(tmp_path / "common"), str(tmp_path / "own")
    starts = init_from_of([common, f"sigma0.1={own}"], ["recipe", "sigma0.1", "sigma0.1_termination100"])
    assert starts == {"recipe": common, "sigma0.1": own, "sigma0.1_termination100": common}
    assert init_from_of([f"sigma0.1={own}"], ["recipe", "sigma0.1"]) == {"recipe": None, "sigma0.1": own}

    class Own(Args):
        init_from_of = starts

    cmd = train_command("sigma0.1", Own, "r")
    assert cmd[cmd.index("--init-from") + 1] == own and "rewards.tracking_sigma=0.1" in cmd
    assert "--init-actor-only" not in cmd
    assert "--init-actor-only" in train_command("sigma0.1", type("ActorOnly", (Own,), {"init_actor_only": True}), "r")
    with pytest.raises(SystemExit, match="table3 is not one of --arms"):
        init_from_of([f"table3={own}"], ["recipe"])
    with pytest.raises(SystemExit, match="a second policy for every arm"):
        init_from_of([common, own], ["recipe"])


@pytest.mark.parametrize("policy, message", [("policies/n4_rough", "is a policy for N = 4 robots"),
                                             ("no/such/policy", "no policy folder")])
def test_an_init_policy_that_cannot_start_an_arm_is_one_line_before_any_training(tmp_path, policy, message):
    from eval.studies.recipe_ab import main

    with pytest.raises(SystemExit, match=message) as e:
        main(["--arms", "recipe", "sigma0.1", "--robots", "2", "--envs", "4", "--out", str(tmp_path / "runs"),
              "--init-from", "policies/n2_flat", "--init-from", f"sigma0.1={policy}"])
    assert str(e.value).startswith("eval.studies.recipe_ab: ") and not (tmp_path / "runs").exists()


def test_changes_for_every_arm_come_before_the_arms_own():
    class Common(Args):
        overrides, ppo_overrides = ["rewards.tracking_sigma=0.5", "model.sim.warmstart=false"], ["clip_eps=0.1"]

    sigma = [c for c in train_command("sigma1", Common, "r") if c.startswith("rewards.tracking_sigma=")]
    assert sigma == ["rewards.tracking_sigma=0.5", "rewards.tracking_sigma=1"]  # train applies the last
    cmd = train_command("ratio_per_robot", Common, "r")
    assert cmd.index("clip_eps=0.1") < cmd.index("ratio_per_robot=true") and "model.sim.warmstart=false" in cmd


@pytest.mark.parametrize("flag, item", [("--set", "rewards.no_such_term=1"), ("--ppo-set", "no_such_field=1"),
                                        ("--eval-set", "model.terrain.no_such=1"), ("--eval-set", "no_equals")])
def test_a_bad_change_is_one_line_before_any_training(tmp_path, flag, item):
    from eval.studies.recipe_ab import main

    with pytest.raises(SystemExit) as e:
        main(["--arms", "recipe", "--envs", "4", "--out", str(tmp_path / "runs"), flag, item])
    assert item.partition("=")[0].split(".")[-1] in str(e.value) and not (tmp_path / "runs" / "recipe").exists()


def test_at_most_parallel_arms_train_at_once_and_a_failed_arm_names_its_error(tmp_path):
    """Four N = 4 arms of 2048 worlds ran out of the H100's memory together, and the table showed
    only their exit codes: ``--parallel`` queues the arms, and a failed row quotes its log."""
    import sys
    import time as _time

    from eval.studies.recipe_ab import failure_line, train_arms

    def command(arm, args, out):  # a stand-in for scenarios.train: logs its start and end times
        fail = "raise RuntimeError('RESOURCE_EXHAUSTED: Out of memory while trying to allocate 8.80GiB')"
        body = (f"import time; open({out!r} + '/span', 'w').write(str(time.time()) + ' '); time.sleep(0.6); "
                f"open({out!r} + '/span', 'a').write(str(time.time()))" + (f"; {fail}" if arm == "b" else ""))
        return [sys.executable, "-c", body]

    class Queued:
        parallel, resume = 2, False

    run_dirs = {arm: str(tmp_path / arm) for arm in ("a", "b", "c")}
    codes = train_arms(Queued, run_dirs, str(tmp_path), command=command)
    assert codes["a"] == 0 and codes["c"] == 0 and codes["b"] == 1
    spans = {arm: [float(t) for t in open(tmp_path / arm / "span").read().split()] for arm in run_dirs}
    assert spans["c"][0] >= min(spans["a"][1], spans["b"][1])  # the third waited for a free slot
    assert spans["b"][0] < spans["a"][1]  # the first two ran together
    assert all((tmp_path / f"{arm}.tgz").exists() for arm in run_dirs)
    line = failure_line(str(tmp_path / "b" / "train.log"))
    assert line.startswith("RuntimeError: RESOURCE_EXHAUSTED") and "--parallel" in line
    table = markdown_table([{"arm": "b", "failed": line}])
    assert "b failed: RuntimeError: RESOURCE_EXHAUSTED" in table
    assert failure_line(str(tmp_path / "none" / "train.log")) == "no train.log"


def test_init_actor_only_without_a_policy_is_one_line(tmp_path):
    from eval.studies.recipe_ab import main

    with pytest.raises(SystemExit, match="--init-actor-only: needs --init-from"):
        main(["--arms", "recipe", "--envs", "4", "--out", str(tmp_path / "runs"), "--init-actor-only"])
    assert not (tmp_path / "runs").exists()


def test_parallel_below_one_is_one_line(capsys):
    from eval.studies.recipe_ab import main

    with pytest.raises(SystemExit, match="--parallel 0: at least 1"):
        main(["--parallel", "0", "--eval-worlds", "0"])
