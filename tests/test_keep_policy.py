"""Keeping a returned policy folder in the tree: the compact metrics, the scenario of a
mixed-size run, the learning curve and the per-size training tail."""

from __future__ import annotations

import csv
import json

import pytest

from newtoncarry.logging import open_metrics
import scenarios.keep_policy as keep_policy


def test_a_sizes_reward_terms_go_and_its_walking_columns_and_every_pooled_one_stay():
    header = ["step", "episode/action_rate", "walk/xy_vel_rmse", "n2/episode/action_rate", "n2/walk/xy_vel_rmse",
              "n2/episode/length_s@done", "n12/train/entropy", "n4/train/kl", "n4/done"]
    assert keep_policy.kept_columns(header) == ["step", "episode/action_rate", "walk/xy_vel_rmse",
                                                "n2/walk/xy_vel_rmse", "n2/episode/length_s@done",
                                                "n12/train/entropy", "n4/done"]


def test_keeping_the_set_policy_rebuilds_its_committed_folder(tmp_path, capsys):
    dest = tmp_path / "set_mixed"
    out = keep_policy.main(["policies/set_mixed", str(dest)])
    with open_metrics("policies/set_mixed/metrics.csv.gz") as f:
        committed = list(csv.reader(f))
    assert (dest / "metrics.csv.gz").read_bytes() == open("policies/set_mixed/metrics.csv.gz", "rb").read()
    assert len(committed) == 735 and out["columns"] == len(committed[0])  # already compact: nothing more goes
    assert json.loads((dest / "scenario.json").read_text())["robots"] == [2, 4, 6]  # not the policy's default N
    assert (dest / "learning_curve.png").stat().st_size > 10_000
    assert (dest / "policy.msgpack").read_bytes() == open("policies/set_mixed/policy.msgpack", "rb").read()
    # the training table of docs/results/recipe/README.md, "Run 2 of the set policy"
    assert out["tails"]["N = 2"]["n2/walk/xy_vel_rmse"] == pytest.approx(0.163, abs=5e-4)
    assert out["tails"]["N = 6"]["n6/walk/distance_ratio"] == pytest.approx(0.914, abs=5e-4)
    assert "N = 4: walk/xy_vel_rmse 0.130" in capsys.readouterr().out


def test_a_one_size_policy_keeps_its_own_scenario_and_a_missing_log_is_one_line(tmp_path, capsys):
    out = keep_policy.main(["policies/n2_flat", str(tmp_path / "n2")])
    assert list(out["tails"]) == ["all sizes"]
    assert (tmp_path / "n2" / "scenario.json").read_text() == open("policies/n2_flat/scenario.json").read()
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("policy.json", "policy.msgpack"):
        (bare / name).write_bytes(open(f"policies/n2_flat/{name}", "rb").read())
    with pytest.raises(SystemExit):
        keep_policy.main([str(bare), str(tmp_path / "out")])
    assert "has no metrics.csv" in capsys.readouterr().err
