"""Config overrides from the command line: dotted paths, typed values, clear errors, and
the overrides travel with the run (scenario.json) so that play rebuilds the same env."""

import gzip

import pytest

from newtoncarry.config import EnvConfig
from newtoncarry.scenario import load_scenario, save_scenario, scenario
from algos.ppo_config import resolve_ppo_config as ppo_config
from newtoncarry.overrides import override, parse_overrides


def test_dotted_overrides_convert_to_the_field_type():
    cfg = scenario(robots=3, overrides={"rewards.tracking_sigma": "0.5", "model.sim.iterations": "10",
                                         "commands.mean_over_full_episode": "false",
                                         "randomization.payload_mass_range": "10, 20"})
    assert cfg.rewards.tracking_sigma == 0.5 and cfg.model.sim.mujoco.iterations == 10
    assert cfg.commands.mean_over_full_episode is False
    assert cfg.randomization.payload_mass_range == (10.0, 20.0)
    assert cfg.model.team.num_robots == 3  # the scenario's own arguments are kept
    assert EnvConfig().rewards.tracking_sigma == 0.25  # frozen defaults untouched


# SimConfig's 26 fields before its split into sections, with their defaults and a value to set
# (the keys that saved scenario.json / policy.json files and the docs use).
OLD_SIM_FIELDS = {
    "dt": (0.005, "0.0025"), "substeps": (4, "2"), "iterations": (20, "6"), "ls_iterations": (10, "6"),
    "solver": ("newton", "cg"), "integrator": ("implicitfast", "euler"), "cone": ("pyramidal", "elliptic"),
    "impratio": (10.0, "1"), "tolerance": (None, "1e-3"), "ls_tolerance": (None, "0.1"),
    "warmstart": (False, "true"), "hinge_solref": ((0.01, 1.0), "0.02,1"),
    "hinge_solimp": ((0.9, 0.95, 0.001, 0.5, 2.0), "0.95,0.99,0.001,0.5,2"),
    "njmax_per_robot": (60, "70"), "njmax_base": (40, "50"), "nconmax_per_robot": (16, "20"),
    "nconmax_base": (16, "20"), "contact_gap": (0.01, "0.02"), "terrain_collider": ("cells", "mujoco"),
    "terrain_contacts_per_robot": (32, "40"), "terrain_contacts_base": (16, "20"), "proxy_spacing": (0.1, "0.05"),
    "settle_time": (1.0, "0"), "use_graph": (True, "false"), "graph_mode": ("warp", "xla"), "device": (None, "cpu"),
}


def test_every_old_sim_key_reads_and_sets_its_field_in_the_sections():
    from newtoncarry.config import SimConfig
    from newtoncarry.overrides import MOVED, lookup

    assert len(OLD_SIM_FIELDS) == 26
    assert set(MOVED[SimConfig]) | {"dt", "substeps", "settle_time", "device"} == set(OLD_SIM_FIELDS)
    for name, (default, value) in OLD_SIM_FIELDS.items():
        old, new = f"model.sim.{name}", f"model.sim.{MOVED[SimConfig].get(name, name)}"
        assert lookup(EnvConfig(), old) == default, old
        changed = override(EnvConfig(), old, value)
        assert changed == override(EnvConfig(), new, value) != EnvConfig(), old
        assert lookup(changed, old) == lookup(changed, new) != default, old
        # relative to a ModelConfig, as tests and tools write them
        assert override(changed.model, f"sim.{name}", str(default)) == EnvConfig().model, old


def test_the_shipped_policies_scenarios_load_with_their_old_keys():
    from newtoncarry.scenario import scenario

    cfg = scenario(overrides={"model.sim.hinge_solref": "0.02,1", "model.sim.warmstart": "true",
                              "model.sim.iterations": 10, "model.sim.terrain_collider": "mujoco"})
    mj = cfg.model.sim.mujoco
    assert (mj.hinge_solref, mj.warmstart, mj.iterations) == ((0.02, 1.0), True, 10)
    assert cfg.model.sim.contacts.terrain_collider == "mujoco"
    loaded, cfg = load_scenario("policies/n2_flat")  # saved before the split
    assert loaded["overrides"] == {"model.sim.warmstart": "true"} and cfg.model.sim.mujoco.warmstart is True


@pytest.mark.parametrize("path, value, message", [
    ("rewards.tracking_sigmaa", "1", "has no field 'tracking_sigmaa'"),
    ("rewards", "1", "is a section"),
    ("episode_length.x", "1", "is a value, not a section"),
    ("model.sim.iterations", "ten", "expected int"),
    ("random_initial_time", "maybe", "expected bool"),
])
def test_bad_overrides_name_the_problem(path, value, message):
    with pytest.raises(ValueError, match=message):
        override(EnvConfig(), path, value)


@pytest.mark.parametrize("overrides, message", [
    ({"curriculum.initial_min_level": "2", "curriculum.initial_max_level": "1"}, "initial_min_level <= initial_max"),
    ({"curriculum.terrain_distance": "path"}, "terrain_distance must be one of"),
    ({"curriculum.terrain_demote": "0.9"}, "terrain_demote <= terrain_promote"),
    ({"terrain_edge_margin": "-1"}, "terrain_edge_margin must be >= 0"),
    ({"rewards.tracking_sigma": "-1"}, "tracking_sigma must be > 0"),
    ({"rewards.soft_torque_limit": "1.5"}, r"soft_torque_limit must be in \(0, 1\]"),
    ({"rewards.feet_air_time_target": "-0.1"}, "feet_air_time_target must be >= 0"),
])
def test_bad_environment_values_are_one_error(overrides, message):
    from newtoncarry.config import validate_env_config

    with pytest.raises(ValueError, match=message):
        validate_env_config(scenario(overrides=overrides))


def test_overrides_are_saved_with_the_run(tmp_path):
    kwargs = dict(robots=2, envs=4, overrides=parse_overrides(["rewards.tracking_sigma=0.25"]))
    save_scenario(str(tmp_path), **kwargs)
    loaded, cfg = load_scenario(str(tmp_path), envs=1)
    assert loaded["overrides"] == {"rewards.tracking_sigma": "0.25"}
    assert cfg.rewards.tracking_sigma == 0.25 and cfg.model.num_worlds == 1
    with pytest.raises(SystemExit):
        parse_overrides(["no_equals_sign"])


def test_ppo_overrides_reach_the_learner_config():
    config = ppo_config(64, "shared", parse_overrides(["init_log_std=0", "learning_rate=3e-4"]))
    assert config.network.init_log_std == 0.0 and config.learning_rate == 3e-4  # flat network names still work
    assert config.num_envs == 64 and config.network.encoder_mode == "shared"
    assert ppo_config(64, "shared", {"network.hidden_sizes": "64,32"}).network.hidden_sizes == (64, 32)
    assert ppo_config(64, "shared", {"desired_kl": "none"}).desired_kl is None  # Optional: fixed LR
    with pytest.raises(ValueError, match="expected float"):
        ppo_config(64, "shared", {"learning_rate": "none"})  # not Optional
    with pytest.raises(ValueError, match="has no field 'init_std'"):
        ppo_config(64, "shared", {"init_std": "1"})


def test_learning_curve_baseline_uses_the_runs_own_sigma(tmp_path):
    from paper_figs.learning_curve import run_env_config

    metrics = tmp_path / "metrics.csv"
    assert run_env_config(str(metrics)).rewards.tracking_sigma == 0.25  # no scenario.json: defaults
    save_scenario(str(tmp_path), robots=2, envs=4, overrides={"rewards.tracking_sigma": "1"})
    assert run_env_config(str(metrics)).rewards.tracking_sigma == 1.0


def test_learning_curve_plots_the_terrain_level_per_tile_type_and_skips_flat_runs(tmp_path):
    from paper_figs import learning_curve

    mixed = tmp_path / "mixed.csv"
    mixed.write_text("step,curriculum/terrain_level,curriculum/terrain_level/flat,curriculum/terrain_level/rough\n"
                     "1,0.0,0.0,0.0\n2,1.5,2.0,1.0\n")
    assert learning_curve.terrain_level_series(str(mixed)) == {
        "all tiles": [0.0, 1.5], "flat": [0.0, 2.0], "rough": [0.0, 1.0]}
    flat = tmp_path / "flat.csv"
    flat.write_text("step,curriculum/terrain_level\n1,0.0\n2,0.0\n")
    assert learning_curve.terrain_level_series(str(flat)) == {}  # a line at zero says nothing
    out = tmp_path / "curve.png"  # a real run with a terrain curriculum draws the panel
    learning_curve.main(["policies/training/n4_rough/metrics.csv.gz", "--out", str(out)])
    assert out.stat().st_size > 10_000


def test_learning_curve_draws_each_team_size_of_a_mixed_run(tmp_path):
    from paper_figs import learning_curve

    mixed = tmp_path / "metrics.csv"  # n2/walk/xy_vel_rmse_motionless must not count as a size's rmse
    mixed.write_text("step,walk/xy_vel_rmse,n2/walk/xy_vel_rmse,n2/walk/xy_vel_rmse_motionless,n6/walk/xy_vel_rmse\n"
                     "1,0.4,0.5,0.6,0.3\n2,0.2,0.25,0.6,\n")
    series = learning_curve.team_size_series(str(mixed), "walk/xy_vel_rmse")
    assert list(series) == [2, 6] and series[2] == [0.5, 0.25]
    assert series[6][0] == 0.3 and series[6][1] != series[6][1]  # an iteration without episodes: NaN
    one_size = tmp_path / "one.csv"
    one_size.write_text("step,walk/xy_vel_rmse\n1,0.4\n")
    assert learning_curve.team_size_series(str(one_size), "walk/xy_vel_rmse") == {}
    # a log committed gzipped beside its results (metrics.csv.gz) reads the same
    gzipped = tmp_path / "metrics.csv.gz"
    with gzip.open(gzipped, "wt") as f:
        f.write(mixed.read_text())
    assert learning_curve.team_size_series(str(gzipped), "walk/xy_vel_rmse").keys() == series.keys()
    assert learning_curve.terrain_level_series(str(gzipped)) == {}
    out = tmp_path / "curve.png"
    learning_curve.main(["docs/results/recipe/ab_run14/w2048_metrics.csv.gz", "--out", str(out)])
    assert out.stat().st_size > 10_000


def test_learning_curve_names_a_missing_or_empty_metrics_file(tmp_path, capsys):
    from paper_figs import learning_curve

    with pytest.raises(SystemExit):
        learning_curve.main([str(tmp_path / "missing.csv"), "--out", str(tmp_path / "c.png")])
    assert "no metrics file" in capsys.readouterr().err
    (tmp_path / "empty.csv").write_text("step,tracking\n")
    with pytest.raises(SystemExit):
        learning_curve.main([str(tmp_path / "empty.csv"), "--out", str(tmp_path / "c.png")])
    assert "has no iterations" in capsys.readouterr().err
    assert not (tmp_path / "c.png").exists()


@pytest.mark.parametrize("overrides, message", [
    ({"num_minibatches": "0"}, "num_minibatches must be >= 1"),
    ({"learning_rate": "0"}, "learning_rate must be > 0"),
    ({"gamma": "1.5"}, "need 0 < gamma <= 1"),
    ({"lr_min": "0.1", "lr_max": "0.01"}, "need 0 < lr_min <= lr_max"),
    ({"desired_kl": "-1"}, "desired_kl must be > 0"),
    ({"conv_impl": "fft"}, "conv_impl must be one of"),
    ({"cnn_dtype": "float16"}, r"cnn_dtype must be one of \('float32', 'bfloat16'\), got 'float16'"),
    ({"num_minibatches": "5"}, r"T\*W = 24\*8 \(team size 2\) must split into 5 minibatches"),
])
def test_bad_ppo_values_are_one_error(overrides, message):
    from algos.ppo_config import validate_ppo_config

    with pytest.raises(ValueError, match=message):
        validate_ppo_config(ppo_config(8, "per_robot", overrides), {2: 8})
    validate_ppo_config(ppo_config(8, "per_robot", {}), {2: 8})  # the defaults pass


@pytest.mark.parametrize("argv, message", [
    (["--robots", "7"], "num_robots must be an integer in 2..6, got 7"),
    (["--set", "rewards.tracking_sigma=-1"], "tracking_sigma must be > 0"),
    (["--set", "rewards.nope=1"], "RewardConfig has no field 'nope'"),
    (["--ppo-set", "num_minibatches=5"], "must split into 5 minibatches"),
    (["--terrain", "mixed", "--set", "model.terrain.column_weights=1,3"], r"column_weights needs 4 non-negative"),
    (["--terrain", "mixed", "--set", "model.terrain.column_weights=1,-1,1,1"], r"column_weights needs 4 non-negative"),
    (["--ppo-set", "learning_rate=-1"], "learning_rate must be > 0"),
    (["--ppo-set", "network.cnn_dtype=float16"], "cnn_dtype must be one of .*'float16'$"),
])
def test_train_names_a_bad_configuration_in_one_line_before_building(argv, message, tmp_path):
    import scenarios.train as train

    with pytest.raises(SystemExit, match=rf"^scenarios.train: .*{message}"):
        train.main([*argv, "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()  # refused before the run folder (or any model) is made


@pytest.mark.parametrize("argv, message", [
    (["--checkpoint-every", "0"], "--checkpoint-every must be >= 1, got 0"),
    (["--iterations", "-1"], "--iterations must be >= 0, got -1"),
    (["--time-budget", "0"], "--time-budget must be > 0 s"),
    (["--gpus", "0"], "--gpus must be >= 1"),
])
def test_train_flags_out_of_range_are_one_line(argv, message, capsys):
    from scenarios.train import parse_args

    with pytest.raises(SystemExit):
        parse_args(argv)
    assert message in capsys.readouterr().err


def test_the_training_cli_shows_a_warning_as_one_line(tmp_path, monkeypatch):
    """``scenarios.train`` installs the one-line format before its first warning can come (a bad
    --init-from stops it right after)."""
    import warnings

    import scenarios.train as train

    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # restored after the test
    with pytest.raises(SystemExit, match="--init-from"):
        train.main(["--init-from", str(tmp_path / "missing"), "--out", str(tmp_path / "run")])
    shown = warnings.formatwarning(UserWarning("the critic starts fresh"), UserWarning, "/x/policy_file.py", 9)
    assert shown == "warning: the critic starts fresh\n"
