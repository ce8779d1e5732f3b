"""The evaluation suite and the figures drawn from its files, on the CPU with the tiny untrained
policy: ``eval.suite --quick`` writes every experiment's JSON and a summary row per grid cell,
a bad policy folder is one line, and ``paper_figs.all`` draws non-empty PNGs from the files."""

from __future__ import annotations

import json
import math

import pytest

import eval.suite as suite

EXPERIMENTS = {
    "tracking": ["condition", "counted_worlds", "survival", "phases", "series"],
    "disturbance": ["condition", "runs"],
    "generalization": ["condition", "factors", "pairs", "nominal", "cells"],
}
PHASE_KEYS = ["xy_vel_rmse", "xy_vel_rmse_motionless", "settling_time_s", "wx_rms", "wy_rms", "max_tilt_deg",
              "max_hinge_error_m"]
PUSH_KEYS = ["peak_force_N", "force_before_push_N", "recovery_time_s", "survival", "max_hinge_error_m", "series"]
CELL_KEYS = ["label", "factors", "survival", "xy_vel_rmse", "xy_vel_rmse_motionless", "max_hinge_error_m",
             "cost_of_transport"]


@pytest.fixture(scope="module")
def quick_suite(tiny_policy_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("suite")
    suite.main(["--policy", tiny_policy_dir, "--out", str(out), "--quick", "--device", "cpu"])
    return out


def numbers(x):
    """Every number in a JSON value (settle summaries may hold null: no world settled)."""
    if isinstance(x, dict):
        for v in x.values():
            yield from numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from numbers(v)
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield x


def test_the_quick_suite_writes_every_experiment_with_finite_metrics(quick_suite):
    results = {name: json.loads((quick_suite / f"{name}.json").read_text()) for name in EXPERIMENTS}
    for name, keys in EXPERIMENTS.items():
        assert set(keys) <= set(results[name]), name
        assert all(math.isfinite(v) for v in numbers(results[name])), name
    phases = results["tracking"]["phases"]
    assert len(phases) == 2 and all(set(PHASE_KEYS) <= set(p) for p in phases)
    assert phases[1]["command"] == [0.3, 0.3, 0.0]
    assert results["tracking"]["counted_worlds"] == 4  # every world starts on the full-height row
    assert all(set(PUSH_KEYS) <= set(r) for r in results["disturbance"]["runs"])
    cells = results["generalization"]["cells"]
    assert cells and all(set(CELL_KEYS) <= set(c) and 0.0 <= c["survival"] <= 1.0 for c in cells)
    series = results["tracking"]["series"]
    assert len(series["t_s"]) == len(series["vx"]) == len(series["force_norm"]) > 1

    table = (quick_suite / "summary.md").read_text().split("## Generalization")[1]
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| cell")]
    assert [r.split(" | ")[0][2:] for r in rows] == [c["label"] for c in cells]


def test_a_bad_policy_folder_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match="^eval.suite: .*no policy folder"):
        suite.main(["--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "out"), "--quick"])


def test_paper_figs_all_draws_every_figure_from_the_suite_files(quick_suite, tmp_path, capsys):
    from paper_figs import all as all_figs

    out = tmp_path / "figs"
    all_figs.main(["--results", str(quick_suite), "--out", str(out)])  # the figures of the policy its files name
    assert "skipped Figs. 4, 6 of" in capsys.readouterr().out  # one line: the tiny policy has no training log
    pngs = sorted(out.rglob("*.png"))  # under OUT/<policy>/<results folder>/
    assert [p.name for p in pngs] == ["fig5_tracking.png", "fig7_8_push_horizontal_2.8_45deg.png",
                                      "heatmap_payload_mass_kg_x_friction.png"]
    assert all(p.stat().st_size > 1000 for p in pngs)


def test_settling_counts_only_the_worlds_own_episode():
    # world 1 ends its episode at step 100 and its next episode tracks from step 120: not a recovery
    import numpy as np

    from eval.trace import time_to_track

    err, live = np.ones((200, 2)), np.ones((200, 2), bool)
    err[120:] = 0.0
    live[100:, 1] = False
    # the 0.2 s (10-step) trailing mean is within 0.1 m/s once 9 of its steps are 0: from step 128
    assert time_to_track(err, 0, 200, 0.02, live) == [pytest.approx(2.56), None]
    assert time_to_track(err, 0, 200, 0.02) == [pytest.approx(2.56), pytest.approx(2.56)]


def test_a_gait_oscillation_inside_the_band_on_average_counts_as_tracking():
    import numpy as np

    from eval.trace import time_to_track

    # 0.07 m/s off the command with +-0.05 m/s every other step: half the steps leave the band
    err = np.where(np.arange(200) % 2 == 0, 0.02, 0.12)[:, None]
    err[:50] = 0.5
    assert time_to_track(err, 0, 200, 0.02) == [pytest.approx(1.16, abs=0.03)]  # 0.5 m/s leaves the mean by 1.2 s
    assert time_to_track(err + 0.05, 0, 200, 0.02) == [None]
    # a 0.3 s excursion at 1 m/s in the middle of tracking is not averaged away
    spike = np.full((200, 1), 0.02)
    spike[100:115] = 1.0
    # from step 90: 0.2 s before the excursion, 0.3 s of it, then 0.18 s until the mean is clear
    assert time_to_track(spike, 90, 200, 0.02) == [pytest.approx(0.68)]


def test_a_heat_map_has_the_nominal_column_where_the_one_factor_cells_ran():
    from eval.figures import pair_table

    grid = {"factors": {"m": [5, 15], "f": [0.3, 1.25]}, "nominal": {"m": 15, "f": 0.8, "t": "flat"},
            "cells": [{"factors": {"m": m, "f": f, "t": "flat"}, "survival": s}
                      for m, f, s in ((15, 0.8, 1.0), (5, 0.8, 0.5), (5, 0.3, 0.25), (15, 1.25, 0.75))]}
    va, vb, table = pair_table(grid, "m", "f", "survival")
    assert va == [5, 15] and vb == [0.3, 0.8, 1.25]
    assert table[0].tolist()[:2] == [0.25, 0.5] and table[1, 1] == 1.0 and table[1, 2] == 0.75


def test_a_phase_with_no_live_step_has_no_rmse():
    # a phase after every counted world's episode ended read 0 m/s (perfect tracking) before
    import numpy as np

    from eval.trace import rms

    assert rms(np.ones((5, 2)), np.zeros((5, 2), bool)) is None
    assert rms(np.full((5, 2), 2.0), np.ones((5, 2), bool)) == pytest.approx(2.0)


def test_the_figures_draw_only_the_worlds_first_episode():
    import math

    from paper_figs.results_file import live_series

    s = live_series({"world": 3, "hz": 10.0, "t_s": [0.1, 0.2, 0.3], "vx": [0.5, 0.4, 3.0],
                     "live": [True, True, False]})
    assert s["t_s"] == [0.1, 0.2, 0.3] and s["world"] == 3 and s["vx"][:2] == [0.5, 0.4] and math.isnan(s["vx"][2])


def test_one_experiment_reruns_alone_and_the_summary_keeps_the_others(quick_suite, tiny_policy_dir, tmp_path):
    import shutil

    out = tmp_path / "suite"
    shutil.copytree(quick_suite, out)
    before = json.loads((out / "generalization.json").read_text())
    ran = suite.main(["--policy", tiny_policy_dir, "--out", str(out), "--quick", "--device", "cpu",
                      "--experiments", "disturbance"])
    assert list(ran) == ["disturbance"]
    assert json.loads((out / "generalization.json").read_text()) == before  # untouched
    summary = (out / "summary.md").read_text()
    assert "## Tracking" in summary and "## Disturbance" in summary and "## Generalization" in summary


def test_the_experiment_terrains_hold_the_tracking_run_and_quick_runs_keep_the_default_tile():
    import eval.conditions as C
    from newtoncarry.config import TerrainConfig

    full = suite.Suite(None, 4, "cpu").overrides(C.TRACKING["overrides"])
    # the farthest the commands carry a team from the tile centre, plus its half-span and edge margin
    reach = sum(math.hypot(*c[:2]) * 20.0 for c in (C.TRACKING["command"], C.TRACKING["then"])) + 2.0 + 1.0
    assert float(full[C.TILE_SIZE]) / 2 + TerrainConfig().flat_border >= reach
    quick = suite.Suite(None, 4, "cpu", time_scale=C.QUICK["seconds"] / C.TRACKING["seconds"])
    assert C.TILE_SIZE not in quick.overrides(C.TRACKING["overrides"])


def test_the_experiment_terrains_fit_a_policy_trained_on_a_weighted_mix_of_tile_types_and_high_rows():
    import eval.conditions as C
    from newtoncarry.config import validate_env_config
    from newtoncarry.scenario import scenario

    # policies/n4_rough's own overrides: a weighted mix of tile types, worlds started on rows 5-9
    trained = {"model.terrain.column_weights": "1,3,1,1", "curriculum.initial_min_level": "5",
               "curriculum.initial_max_level": "9"}
    validate_env_config(scenario(robots=4, terrain="mixed", overrides=trained))
    for condition in (C.NOMINAL, C.ROUGH_10CM, C.terrain("stairs", stair_max_height=0.1)):
        cfg = scenario(robots=4, terrain="mixed", overrides=trained | condition)
        validate_env_config(cfg)  # one column, equal shares, one start row: no error
        assert cfg.model.terrain.column_weights == ()
        assert cfg.curriculum.initial_min_level == cfg.curriculum.initial_max_level
