"""``eval.diagnose.solver_load --policy``: solver load on the states a policy visits, per solver cap."""

from __future__ import annotations

import json
import math

import pytest

import eval.diagnose.solver_load as solver_load


def test_policy_mode_reports_each_cap_within_its_limits(tiny_policy_dir, tmp_path):
    path = tmp_path / "load.json"
    out = solver_load.main(["--policy", tiny_policy_dir, "--worlds", "2", "--seconds", "0.2", "--caps", "3", "1",
                            "--json", str(path)])
    assert json.loads(path.read_text())["results"] == out["results"]
    assert [(r["iterations"], r["ls_iterations"]) for r in out["results"]] == [(3, 3), (1, 1)]
    for r in out["results"]:
        iters, cap = r["solver_iterations"], r["iterations"]
        assert r["counted_world_steps"] > 0
        assert 0 <= iters["p50"] <= iters["p99"] <= iters["max"] <= cap
        assert iters["p50"] <= r["solver_iterations_slowest_world_mean"] <= cap
        assert 0.0 <= r["share_at_iteration_cap"] <= 1.0 and 0.0 <= r["share_at_ls_iteration_cap"] <= 1.0
        assert math.isfinite(r["hinge_error_mm"]["max"]) and 0.0 <= r["hinge_error_mm"]["p99"] <= r["hinge_error_mm"]["max"]
        assert 0.0 <= r["walking"]["survival"] <= 1.0 and math.isfinite(r["walking"]["xy_vel_rmse"])
        assert r["ms_per_control_step"] > 0
    # one iteration cannot converge every world of a moving team: some steps hit the cap
    assert out["results"][1]["share_at_iteration_cap"] > 0


@pytest.mark.parametrize("args, message", [
    (["--caps", "4", "0"], "at least 1"),
    (["--ls-caps", "0"], "at least 1"),
    (["--set", "model.sim.nope=1"], "nope"),
])
def test_bad_input_is_one_line(tiny_policy_dir, args, message):
    with pytest.raises(SystemExit, match=message) as e:
        solver_load.main(["--policy", tiny_policy_dir, "--worlds", "1", "--seconds", "0.1", *args])
    assert "\n" not in str(e.value)


def test_a_missing_policy_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match="no policy folder") as e:
        solver_load.main(["--policy", str(tmp_path / "none"), "--caps", "4"])
    assert "\n" not in str(e.value)
