"""The evaluation suite and the figures drawn from its files, on the CPU with the tiny untrained
policy: ``eval.suite --quick`` writes every experiment's JSON and a summary row per grid cell,
a bad policy folder is one line, and ``paper_figs.all`` draws non-empty PNGs from the files."""

from __future__ import annotations

import json
import math

import pytest

from eval import suite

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
    all_figs.main(["--results", str(quick_suite), "--metrics", str(tmp_path / "no_metrics.csv"), "--out", str(out)])
    assert "skipped paper_figs.learning_curve" in capsys.readouterr().out  # one line for the missing input
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["fig5_tracking.png", "fig7_8_push_horizontal_2.8_45deg.png",
                    "heatmap_payload_mass_kg_x_friction.png"]
    assert all((out / p).stat().st_size > 1000 for p in pngs)
