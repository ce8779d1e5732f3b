"""The scaling study on the CPU: a policy over team sizes x payload masses, a one-N policy only
at its own N, held-out sizes marked, and samples-to-bar read from a training log."""

from __future__ import annotations

import csv
import json

import pytest

import eval.studies.scaling as scaling
import scenarios.scaling as cli


def test_a_one_team_size_policy_runs_at_its_n_and_declines_the_others(tiny_policy_dir, tmp_path):
    result = cli.main(["--policies", tiny_policy_dir, "--out", str(tmp_path), "--robots", "2", "3",
                           "--masses", "15", "--worlds", "2", "--seconds", "0.2"])
    assert result["command"].startswith("python -m scenarios.scaling --policies ")
    (entry,) = result["policies"]
    assert entry["arch"] == "per_robot" and entry["trained_sizes"] == [2] and entry["samples_to_bar"] is None
    n2, n3 = entry["grids"]["flat"]["cells"]
    assert n2["factors"] == {"robots": 2, "payload_mass_kg": 15.0, "terrain": "flat"} and not n2["held_out"]
    assert n2["counted_worlds"] == 2 and 0.0 <= n2["survival"] <= 1.0
    # a motionless team's error at the fixed 0.5 m/s command is the command itself
    assert n2["xy_vel_rmse_motionless"] == pytest.approx(0.5, rel=1e-3)
    assert n2["applied_overrides"]["model.team.num_robots"] == "2"
    assert n3["held_out"] and "N = 2" in n3["unsupported"] and "survival" not in n3
    assert json.loads((tmp_path / "scaling.json").read_text())["robots"] == [2, 3]
    assert "not for this N" in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "tiny_flat" / "heatmap_robots_x_payload_mass_kg.png").stat().st_size > 1000


def test_bad_team_sizes_are_one_line(tiny_policy_dir, tmp_path):
    with pytest.raises(SystemExit, match="--robots in 2..6"):
        cli.main(["--policies", tiny_policy_dir, "--out", str(tmp_path), "--robots", "7"])


def test_samples_to_bar_is_the_first_window_whose_medians_clear_it(tmp_path):
    path = tmp_path / "metrics.csv"
    rows = [[i, 1000 * i, 0.6, 0.65, 0.1] for i in range(1, 21)]  # standing
    rows += [[i, 1000 * i, 0.2, 0.65, 0.9] for i in range(21, 51)]  # walking from iteration 21
    rows[0][2:] = [0.02, 0.65, 0.9]  # the first iteration's few short episodes: no full window yet
    rows[30][2] = 1.0e4  # one blow-up does not hold the bar back
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "perf/total_samples", "walk/xy_vel_rmse", "walk/xy_vel_rmse_motionless",
                    "walk/distance_ratio"])
        w.writerows(rows)
    # the median of 15 iterations clears the bar once 8 of them walk: iteration 28
    assert scaling.samples_to_bar(str(path), 1000) == 28000.0
    # a policy initialised from another: the 30000 samples before this log's 50 iterations count
    assert scaling.samples_to_bar(str(path), 1000, samples_total=80000) == 58000.0
    assert scaling.samples_to_bar(str(tmp_path / "none.csv"), 1000) is None


def test_the_figure_script_redraws_every_policys_heat_maps_with_cost_of_transport(tmp_path):
    """``paper_figs.scaling`` reads only ``scaling.json``: one figure per policy and terrain, with a
    third panel (cost of transport) next to the suite's survival and xy RMSE."""
    import struct
    from pathlib import Path

    from paper_figs import scaling as figures

    paths = figures.main(["docs/results/scaling_set_mixed_cpu_w8/scaling.json", "--out", str(tmp_path)])
    assert sorted(Path(p).relative_to(tmp_path).parts[0] for p in paths) == [
        "n2_flat_flat", "n4_rough_flat", "set_mixed_flat"]

    def png_width(path):
        with open(path, "rb") as f:
            return struct.unpack(">I", f.read(24)[16:20])[0]

    from eval.figures import plot_heatmaps

    result = json.loads(open("docs/results/scaling_set_mixed_cpu_w8/scaling.json").read())
    (two_panels,) = plot_heatmaps(result["policies"][0]["grids"]["flat"], str(tmp_path / "suite_style"))
    assert png_width(paths[0]) > 1.4 * png_width(two_panels)  # three panels of the same width against two


def test_the_cost_of_decentralization_is_against_the_best_centralized_policy_per_cell():
    def cell(n, kg, rmse, survival):
        return {"factors": {"robots": n, "payload_mass_kg": kg, "terrain": "flat"}, "xy_vel_rmse": rmse,
                "survival": survival, "held_out": n != 4, "xy_vel_rmse_motionless": 0.5, "cost_of_transport": 1.0}

    def policy(name, arch, cells):
        return {"policy": name, "arch": arch, "trained_sizes": [4], "samples_to_bar": None, "samples_trained": None,
                "grids": {"flat": {"cells": cells}}}

    unsupported = {"factors": {"robots": 3, "payload_mass_kg": 5.0, "terrain": "flat"}, "unsupported": "N = 4 only",
                   "held_out": True}
    result = {"policies": [
        policy("set", "set", [cell(4, 5.0, 0.15, 0.9), cell(3, 5.0, 0.20, 0.8)]),
        policy("per_n", "per_robot", [cell(4, 5.0, 0.12, 1.0), unsupported]),
        policy("dec", "decentralized", [cell(4, 5.0, 0.18, 0.75), cell(3, 5.0, 0.17, 0.85),
                                        cell(6, 5.0, 0.3, 0.5)]),  # N = 6: no centralized cell, no row
    ]}
    rows = {r["robots"]: r for r in scaling.decentralization_cost(result)}
    assert sorted(rows) == [3, 4]
    assert rows[4]["against"] == "per_n" and rows[4]["xy_rmse_cost"] == pytest.approx(0.06)
    assert rows[4]["survival_cost"] == pytest.approx(-0.25)
    # at N = 3 the one-N policy declined, so the set policy is the centralized reference
    assert rows[3]["against"] == "set" and rows[3]["xy_rmse_cost"] == pytest.approx(-0.03)
    result["decentralization_cost"] = list(rows.values())
    assert "| dec | per_n | flat | 4 | 5 | 0.18 | 0.12 | +0.060 | 0.75 | 1 | -0.25 |" in scaling.summary_markdown(
        result)
