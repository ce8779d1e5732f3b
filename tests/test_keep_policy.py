"""Keeping a returned policy folder in the tree: the compact metrics, the scenario of a
mixed-size run, the learning curve and the per-size training tail."""

from __future__ import annotations

import csv
import json
import re
import shutil

import numpy as np
import pytest

from algos.policy_file import load_policy
from newtoncarry.logging import open_metrics
import scenarios.keep_policy as keep_policy


def test_a_sizes_reward_terms_go_and_its_walking_columns_and_every_pooled_one_stay():
    header = ["step", "episode/action_rate", "walk/xy_vel_rmse", "n2/episode/action_rate", "n2/walk/xy_vel_rmse",
              "n2/episode/length_s@done", "n12/train/entropy", "n4/train/kl", "n4/done"]
    assert keep_policy.kept_columns(header) == ["step", "episode/action_rate", "walk/xy_vel_rmse",
                                                "n2/walk/xy_vel_rmse", "n2/episode/length_s@done",
                                                "n12/train/entropy", "n4/done"]


def tail_median(rows: list[dict], key: str, tail: int = 20) -> float:
    """The median of a column's last ``tail`` rows, blanks skipped (what the kept tails report)."""
    return float(np.nanmedian([float(r[key]) if r[key] else np.nan for r in rows[-tail:]]))


def test_keeping_the_set_policy_rebuilds_its_committed_folder(tmp_path):
    dest = tmp_path / "set_mixed"
    out = keep_policy.main(["policies/set_mixed", str(dest)])
    assert (dest / "metrics.csv.gz").read_bytes() == open("policies/set_mixed/metrics.csv.gz", "rb").read()
    with open_metrics("policies/set_mixed/metrics.csv.gz") as f:
        assert out["columns"] == len(next(csv.reader(f)))  # already compact: nothing more goes
    sizes = load_policy("policies/set_mixed").team_sizes
    assert len(sizes) > 1 and json.loads((dest / "scenario.json").read_text())["robots"] == sizes  # not one N
    assert (dest / "learning_curve.png").stat().st_size > 10_000
    assert (dest / "policy.msgpack").read_bytes() == open("policies/set_mixed/policy.msgpack", "rb").read()


def test_a_mixed_runs_log_loses_each_sizes_other_terms_and_keeps_every_row_and_value(tmp_path, capsys):
    """A log as a GPU call returns it (plain, with every size's copy of every term): the kept one
    has the same rows, the pooled columns and each size's kept ones with the source's values, and
    the printed tails are the source's medians."""
    source = tmp_path / "returned"
    source.mkdir()
    for name in ("policy.json", "policy.msgpack"):
        shutil.copyfile(f"policies/set_mixed/{name}", source / name)
    with open_metrics("policies/set_mixed/metrics.csv.gz") as f:
        rows = list(csv.DictReader(f))
    columns = list(rows[0])
    sizes = load_policy("policies/set_mixed").team_sizes
    dropped = [f"n{n}/{term}" for n in sizes for term in ("episode/action_rate", "reward/torques", "train/kl")]
    for i, row in enumerate(rows):
        row.update({name: f"{i}.5" for name in dropped})
    with open(source / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, [*columns, *dropped])
        writer.writeheader()
        writer.writerows(rows)

    out = keep_policy.main([str(source), str(tmp_path / "kept")])
    with open_metrics(str(tmp_path / "kept" / "metrics.csv.gz")) as f:
        reader = csv.DictReader(f)
        kept = list(reader)
    assert reader.fieldnames == columns and out["columns"] == len(columns)
    # the rule: a size's own column stays only under one of the kept prefixes
    for name in columns:
        own = re.fullmatch(r"n\d+/(.*)", name)
        assert own is None or own.group(1).startswith(keep_policy.PER_SIZE_KEPT), name
    assert len(kept) == len(rows) and all(k == {c: r[c] for c in columns} for k, r in zip(kept, rows))
    assert json.loads((tmp_path / "kept" / "scenario.json").read_text())["robots"] == sizes
    printed = capsys.readouterr().out
    for n in sizes:
        key = f"n{n}/walk/xy_vel_rmse"
        assert out["tails"][f"N = {n}"][key] == pytest.approx(tail_median(rows, key), rel=1e-12)
        assert f"N = {n}: walk/xy_vel_rmse {tail_median(rows, key):.3f}" in printed
    assert out["tails"]["all sizes"]["walk/distance_ratio"] == pytest.approx(tail_median(rows, "walk/distance_ratio"),
                                                                            rel=1e-12)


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
