"""Issue 5: the benchmark runs end to end on a tiny CPU setting and reports every field."""

from __future__ import annotations

import json
import os

import eval.perf.bench as bench
from tests.toy_env import TINY_PPO_SET


def test_benchmark_json_has_every_field_positive(tmp_path):
    path = tmp_path / "bench.json"
    bench.main(["--robots", "2", "--worlds", "2", "--device", "cpu", "--repeats", "2",
                "--sections", "physics,mujoco_warp,env,env_bare,ppo,profile,env_xla", "--json", str(path)]
               + [a for s in TINY_PPO_SET for a in ("--ppo-set", s)])
    out = json.loads(path.read_text())
    for key in ("command", "device", "versions", "robots", "worlds"):
        assert out[key]
    assert out["versions"]["newton"] == "1.8.0" and out["versions"]["warp"] == "1.19.0"
    assert out["physics"]["world_steps_per_s"] > 0 and out["physics"]["sec_per_control_step"] > 0
    assert out["physics"]["max_hinge_error_m"] < 0.005 and out["physics"]["overflow_worlds"] == 0
    assert out["physics"]["solver_iterations_max"] >= 1
    assert out["physics_after_env"]["world_steps_per_s"] > 0  # re-timed on the policy's states
    assert out["mujoco_warp"]["world_steps_per_s"] > 0
    assert out["env"]["env_steps_per_s"] > 0 and out["env_bare"]["env_steps_per_s"] > 0
    assert "CUDA" in out["profile"]["skipped"]  # kernel timing is GPU-only
    assert out["ppo"]["rollout_s"] > 0 and out["ppo"]["update_s"] > 0 and 0 < out["ppo"]["update_share"] < 1
    # On the CPU nothing captures: both callables (step, reset) run their Python body each env step.
    assert out["env"]["graph_mode"] == out["env_xla"]["graph_mode"] == "NONE"
    assert out["env"]["python_body_calls_per_env_step"] == out["env_xla"]["python_body_calls_per_env_step"] == 2.0
    ratios = out["ratios"]
    assert ratios["env_xla_over_env"] > 0
    assert ratios["physics_over_mujoco_warp"] > 0 and ratios["env_over_physics_x_substeps"] > 0
    assert ratios["env_over_env_bare"] > 0 and ratios["env_over_physics_after_env_x_substeps"] > 0


def test_solver_load_shows_moving_teams_need_more_solver_iterations(tmp_path):
    import eval.diagnose.solver_load as solver_load

    path = tmp_path / "load.json"
    out = solver_load.main(["--robots", "2", "--worlds", "2", "--device", "cpu", "--caps", "6", "--steps", "4",
                            "--json", str(path)])
    (r,) = json.loads(path.read_text())["results"]
    assert out["command"].startswith("python -m eval.diagnose.solver_load --robots 2")
    assert r["standing"]["max_hinge_error_mm"] < 5.0
    assert r["random_targets"]["solver_iterations_mean"] > r["standing"]["solver_iterations_mean"]
    assert r["random_targets"]["ms_per_control_step"] > 0


def test_a_bad_team_size_is_one_line(capsys):
    import pytest

    with pytest.raises(SystemExit):
        bench.main(["--robots", "9", "--worlds", "2", "--device", "cpu"])
    assert "num_robots must be an integer in 2..6, got 9" in capsys.readouterr().err


def test_naming_the_device_initialises_warp_quietly():
    # a fresh interpreter: Warp prints its banner once, on whichever call initialises it first
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "from eval.provenance import device_name; print(device_name('cpu'))"],
                         capture_output=True, text=True, check=True, env={**os.environ, "NEWTONCARRY_VERBOSE": "0"})
    assert out.stdout.startswith("cpu (")
    assert "initialized" not in out.stdout + out.stderr
